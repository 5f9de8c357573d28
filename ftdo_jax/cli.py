"""The ``ftdo`` command.

Subcommands live beside the code they drive: ``simulate`` and ``bounds`` here,
the rest in ``experiments`` and ``tune`` (each module in ``PLUGINS`` exposes
``register(subparsers)``). Bad input prints one line and exits with status 2;
a diverged rollout exits with status 1.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import importlib.util
import os
import sys
import warnings

from ftdo_jax.commands import (  # noqa: F401  (public here too)
    ONE_THREAD_COMMANDS,
    LoopSettings,
    Parser,
    add_loop_options,
    common_parser,
    configure_runtime,
    load_toml_arm,
    plain_help,
    resolve_loop,
    setup_dtype,
)

#: Modules that add subcommands, loaded when present.
PLUGINS = (
    "ftdo_jax.experiments.paper",
    "ftdo_jax.experiments.montecarlo",
    "ftdo_jax.experiments.sweep",
    "ftdo_jax.experiments.bench",
    "ftdo_jax.experiments.planar_example",
    "ftdo_jax.tune.cli",
    "ftdo_jax.tune.worst_case",
    "ftdo_jax.experiments.replot",
)


@functools.cache
def config_tables() -> dict:
    """The config tables the commands add (each plugin's ``CONFIG_TABLES``:
    name -> keys), so that every command accepts one config file written for
    all of them."""
    tables = {}
    for name in PLUGINS:
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:
            spec = None
        if spec is not None:
            tables.update(getattr(importlib.import_module(name), "CONFIG_TABLES", {}))
    return tables


# --------------------------------------------------------------------------- simulate


def _register_simulate(sub, common):
    p = sub.add_parser(
        "simulate", parents=[common], help="simulate one closed loop and print its metrics",
        description="Simulate one closed-loop rollout (RK4, fixed step) and print its metrics.",
    )
    add_loop_options(p)
    p.add_argument("--q0", type=float, nargs="+", metavar="Q", help="initial angles [rad] "
                   "(default 0.2 per joint)")
    p.add_argument("--dq0", type=float, nargs="+", metavar="DQ", help="initial rates [rad/s] "
                   "(default 0)")
    p.add_argument("--save-every", type=int, help="keep every k-th sample (default 1)")
    p.add_argument("--tol", type=float, default=1e-3, help="convergence tolerance on |e1| [rad] "
                   "(default %(default)g)")
    p.add_argument("--out", metavar="FILE.npz", help="write t, q, dq, q_ref, tau, omega, omega_hat "
                   "(default: no file)")
    p.add_argument("--plot", nargs="?", const="", metavar="FILE.png",
                   help="write a PNG of the run (default: beside --out, or simulate.png)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_run_simulate)


def _run_simulate(args) -> int:
    import numpy as np

    from ftdo_jax import validate
    from ftdo_jax.bounds import fixed_time_bounds, metric_windows
    from ftdo_jax.gains import Gains
    from ftdo_jax.held_warnings import ready
    from ftdo_jax.metrics import trajectory_metrics
    from ftdo_jax.simulate import check_initial_state, simulate

    s = resolve_loop(args)
    n = s.arm.n_joints
    q0 = args.q0 if args.q0 is not None else s.sim.get("q0", [0.2] * n)
    dq0 = args.dq0 if args.dq0 is not None else s.sim.get("dq0", [0.0] * n)
    q0, dq0 = validate.vector("q0", q0, n), validate.vector("dq0", dq0, n)
    check_initial_state("q0", q0, n, validate.Q_BOUND)
    save_every = args.save_every if args.save_every is not None else s.sim.get("save_every", 1)
    save_every = validate.integer("save_every", save_every, lo=1)
    if s.n_steps % save_every:
        from ftdo_jax.errors import ConfigError

        raise ConfigError("save_every", save_every,
                          f"must be a positive integer dividing the {s.n_steps} steps")
    tol = validate.tol(args.tol)
    dtype = np.float64 if args.dtype == "float64" else np.float32
    validate.check_resources(n_steps=s.n_steps, n_joints=n, itemsize=np.dtype(dtype).itemsize,
                             stored_samples=s.n_steps // save_every + 1, value=s.t_final)
    plot_path = None
    if args.plot is not None:
        plot_path = args.plot or (os.path.splitext(args.out)[0] + ".png" if args.out
                                  else "simulate.png")
        validate.output_file("plot", plot_path, suffixes=PLOT_SUFFIXES)
    ready()
    with warnings.catch_warnings():  # divergence is reported below
        warnings.simplefilter("ignore", RuntimeWarning)
        traj = simulate(
            s.arm, s.gains, np.asarray(q0, dtype), np.asarray(dq0, dtype), t_final=s.t_final,
            dt=s.dt, controller=s.controller, eps=s.eps, reference=s.reference,
            disturbance=s.disturbance, save_every=save_every, control=s.control,
        )
    bounds = fixed_time_bounds(s.gains) if isinstance(s.gains, Gains) else None
    t_obs, t_ss = metric_windows(s.gains)  # the windows of the study commands
    m = {k: float(v) for k, v in
         trajectory_metrics(traj, tol=tol, t_obs=t_obs, t_ss=t_ss)._asdict().items()}
    report = {"controller": s.controller, "t_final": s.t_final, "dt": s.dt, "eps": s.eps,
              "dtype": args.dtype, "tol": tol, "metrics": m, "diverged": bool(traj.diverged)}
    if s.control is not None:
        report["control"] = s.control.to_dict()
    if bounds is not None:
        report["bounds"] = {k: float(v) for k, v in bounds._asdict().items()}
    if bool(traj.diverged):
        report["t_diverged"] = float(traj.t_diverged)
    if args.out:
        np.savez(args.out, **{k: np.asarray(getattr(traj, k)) for k in
                              ("t", "q", "dq", "q_ref", "tau", "omega", "omega_hat")})
    if plot_path is not None:
        from ftdo_jax.plotting import plot_trajectory

        plot_trajectory(traj, plot_path, title=f"{s.controller}, q0 = {list(q0)}",
                        t5=float(bounds.T5) if bounds is not None else None)
        report["plot"] = plot_path
    if args.json:
        print(validate.dumps(report, indent=2))
    else:
        _print_report(report)
    if bool(traj.diverged):
        print(f"ftdo: rollout diverged at t = {float(traj.t_diverged):.4g} s", file=sys.stderr)
        return 1
    return 0


def _print_report(r: dict) -> None:
    print(f"controller {r['controller']}, t_final {r['t_final']} s, dt {r['dt']} s, "
          f"eps {r['eps']}, {r['dtype']}")
    if "control" in r:
        c = r["control"]
        parts = [f"period {c['period']:g} s", f"delay {c['delay_ticks']} ticks",
                 f"velocity {c['velocity']}"]
        if c["encoder_counts"] is not None:
            parts.append(f"{c['encoder_counts']} counts/rev")
        if c["torque_limit"] is not None:
            parts.append(f"|tau| <= {c['torque_limit']:g} N m")
        print(f"  sampled controller: {', '.join(parts)}")
    from ftdo_jax.metrics import UNITS as units
    for k, v in r["metrics"].items():
        if v != v:  # NaN: a window that holds no sample (the warning above names it)
            print(f"  {k:<17} {'-':>12} (its window holds no sample)")
            continue
        print(f"  {k:<17} {v:12.6g} {units.get(k, '')}")
    if "bounds" in r:
        b = r["bounds"]
        conv = r["metrics"]["convergence_time"]
        verdict = ("converged within T5" if conv <= b["T5"] else
                   "did not converge (|e1| <= tol) by the end" if conv == float("inf")
                   else "converged, but NOT within T5")
        print(f"  bounds: T3 {b['T3']:.4g} s, T4 {b['T4']:.4g} s, T5 {b['T5']:.4g} s "
              f"-> {verdict}")
    if "plot" in r:
        print(f"  plot: {r['plot']}")
    if r.get("diverged"):
        print(f"  DIVERGED at t = {r['t_diverged']:.4g} s (state frozen from then on; "
              "metrics cover the frozen trajectory)")


# --------------------------------------------------------------------------- bounds


def _register_bounds(sub, common):
    p = sub.add_parser("bounds", help="the fixed-time bounds T1..T5 of a set of gains",
                       description="Closed-form settling-time bounds, eqs. (18), (25), (29), (37). "
                                   "They depend on the gains only, not on the arm: the same for "
                                   "the two-link, planar and spatial (URDF/MJCF) arms.")
    p.add_argument("--arm", help="accepted as on the other commands (default: none); the "
                   "bounds do not depend on the arm, so it only prints a note")
    p.add_argument("--config", metavar="FILE.toml", help="read [gains] from a TOML file "
                   "(default: the paper's gains)")
    p.add_argument("--gains", metavar="FILE", help="gains from a JSON (ftdo tune) or TOML file "
                   "(default: the paper's gains)")
    p.add_argument("--theta", type=float, default=1.0, help="θ of eq. (37), in (0, 1] "
                   "(default %(default)g)")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=_run_bounds)


def _run_bounds(args) -> int:
    from ftdo_jax import validate
    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.config import load_gains_file, load_toml
    from ftdo_jax.gains import Gains, gains_from_dict, validate_gains

    theta = validate.number("theta", args.theta, lo=0, hi=1, lo_open=True)
    gains = Gains()
    if args.config:
        table = load_toml(args.config, config_tables()).get("gains")
        if not table:
            validate.warn(f"{args.config} sets no [gains]: the bounds of the paper's gains")
        gains = gains_from_dict(table or {})
    if args.gains:
        gains = load_gains_file(args.gains)
    validate_gains(gains)
    if getattr(args, "arm", None):
        validate.warn(f"the bounds depend on the gains only, not on the arm ({args.arm})")
    b = {k: float(v) for k, v in fixed_time_bounds(gains, theta)._asdict().items()}
    if args.json:
        print(validate.dumps(b, indent=2))
    else:
        eqs = {"T1": "(18)", "T2": "(25)", "T3": "(29)", "T4": "(37)", "T5": "T3 + T4"}
        for k, v in b.items():
            print(f"{k} = {v:.4f} s   eq. {eqs[k]}")
    return 0


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="ftdo",
        description="Fixed-time control of robot arms with a disturbance observer "
                    "(Zhang et al., Processes 12, 93, 2024), in JAX.",
        epilog="Environment: the commands keep the programs they compile in "
               "~/.cache/ftdo_jax/xla ($XDG_CACHE_HOME/ftdo_jax/xla), and later runs load "
               "them instead of compiling; FTDO_COMPILE_CACHE=DIR moves that folder, "
               "FTDO_COMPILE_CACHE=off turns it off, JAX_COMPILATION_CACHE_DIR wins over "
               "both, and ftdo bench always compiles. XLA_FLAGS and NPROC, where set, win "
               "over ftdo's own XLA settings: one host device per CPU core (one, on one "
               f"thread, for {', '.join(sorted(ONE_THREAD_COMMANDS))}), XLA's default CPU "
               "preset, and 512-bit vectors on CPUs with AVX-512.",
    )
    from ftdo_jax import __version__

    parser.add_argument("--version", action="version", version=f"ftdo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    common = common_parser()
    _register_simulate(sub, common)
    _register_bounds(sub, common)
    for name in PLUGINS:
        if importlib.util.find_spec(name.split(".")[0]) is None:
            continue
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:
            spec = None
        if spec is not None:
            importlib.import_module(name).register(sub, common)
    plain_help(parser)  # docstrings serve as help pages: their markup as plain text
    parser.set_defaults(config_tables=config_tables())  # for the commands' config files
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # starts no backend: the settings below still apply
    configure_runtime(getattr(args, "command", None))
    if not getattr(args, "func", None):
        parser.print_help()
        print("ftdo: error: a command is required (see ftdo --help)", file=sys.stderr)
        return 2
    from ftdo_jax import held_warnings
    from ftdo_jax.errors import ConfigError, InputWarning

    def show(message, category, *a, **k):
        if issubclass(category, InputWarning):
            held_warnings.show_warning(message)
        else:
            print(f"ftdo: warning: {' '.join(str(message).split())}", file=sys.stderr)

    from ftdo_jax import interrupt, outdir

    with warnings.catch_warnings(), interrupt.terminate_as_interrupt():
        warnings.simplefilter("default", InputWarning)
        warnings.showwarning = show
        held_warnings.hold_warnings()  # printed once the input is known to be valid
        try:
            check_args(args, _subparser(parser, args.command))
            setup_dtype(getattr(args, "dtype", None) or "float64")
            rc = int(args.func(args) or 0)
            held_warnings.ready()
            return rc
        except ConfigError as exc:
            held_warnings.drop_warnings()
            print(f"ftdo: error: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:  # an output that could not be written
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            print(f"ftdo: error: {where}{exc.strerror or exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as exc:  # SIGINT (130), or SIGTERM (143)
            print("ftdo: interrupted", file=sys.stderr)
            return 143 if isinstance(exc, interrupt.Terminated) else 130
        finally:
            outdir.release_all()  # the output folders' locks (ftdo_jax.outdir)
            interrupt.reset()


def _subparser(parser, command):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(command)
    return None


#: Plot files the figures can be written as.
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def check_args(args, subparser=None) -> None:
    """Check every option of a parsed command line before anything runs.

    Options are recognised by their destination (``t_final``, ``dt``, ``out``
    …), so every subcommand gets the same checks: finite numbers in range,
    integer counts, readable input files and writable outputs (``--out``
    with a metavar ``FILE.ext`` is a file with that suffix, otherwise a
    directory; a command's default folder may have missing parents). Also
    resolves ``--dtype`` from the config's ``[simulation] dtype`` (the option
    wins), keeping the given value in ``args.dtype_given``.
    """
    from ftdo_jax import validate

    v = vars(args)
    actions = {a.dest: a for a in subparser._actions} if subparser is not None else {}
    if v.get("config") is not None:
        validate.input_file("config", v["config"])
    if v.get("gains") is not None:
        from ftdo_jax.commands import gains_sources

        plain, per_controller = gains_sources(v["gains"])
        for path in ([plain] if plain is not None else []) + list(per_controller.values()):
            validate.input_file("gains", path)
    if v.get("arm") is not None and str(v["arm"]).endswith(".toml"):
        validate.input_file("arm", v["arm"])
    if "dtype" in v:
        args.dtype_given = v["dtype"]
        if v["dtype"] is None:
            args.dtype = "float64"
            if v.get("config"):
                from ftdo_jax.config import load_toml

                sim = load_toml(v["config"], config_tables()).get("simulation", {})
                args.dtype = sim.get("dtype", "float64")
    checks = {
        "t_final": dict(lo=0, lo_open=True), "dt": dict(lo=0, lo_open=True),
        "eps": dict(lo=0), "theta": dict(lo=0, hi=1, lo_open=True),
        "model_error": dict(lo=0, hi=100, hi_open=True),
    }
    for name, kw in checks.items():
        if v.get(name) is not None:
            validate.number(name, v[name], **kw)
    if v.get("tol") is not None:
        validate.number("tol", v["tol"], lo=0)  # a warning for 0 comes with the run
    counts = {"n": (1, validate.MAX_SAMPLES), "seed": (0, validate.MAX_SEED),
              "chunk": (1, None), "block": (1, None), "save_every": (1, None),
              "n_starts": (1, 4096), "steps": (1, None), "budget": (1, None)}
    if v.get("budget_seconds") is not None:
        validate.number("budget_seconds", v["budget_seconds"], lo=0, lo_open=True)
    counts.update(pareto=(1, 4096), validate_n=(0, validate.MAX_SAMPLES))
    for name, (lo, hi) in counts.items():
        if v.get(name) is not None:
            validate.integer(name, v[name], lo=lo, hi=hi)
    for name in ("q0", "dq0"):
        if v.get(name) is not None:
            validate.numbers(name, list(v[name]), shapes=[(None,)],
                             what="finite numbers, one per joint")
    if v.get("resume") is not None:
        if not os.path.isdir(v["resume"]):
            from ftdo_jax.errors import ConfigError

            raise ConfigError("resume", v["resume"], "is not a directory (a study's --out)")
        validate.output_dir("resume", v["resume"])
    for name in ("out", "plot"):
        if v.get(name) is None or (name == "plot" and v[name] == ""):
            continue
        action = actions.get(name)
        metavar = str(getattr(action, "metavar", "") or "")
        default = getattr(action, "default", None)
        parents = v[name] == default
        if name == "plot" or metavar.upper().startswith("FILE"):
            ext = os.path.splitext(metavar)[1]
            suffixes = PLOT_SUFFIXES if name == "plot" else (ext,) if ext else None
            validate.output_file(name, v[name], suffixes=suffixes, create_parents=parents)
        elif metavar.upper().startswith("DIR"):
            validate.output_dir(name, v[name], create_parents=parents)
    if "controller" not in v and "gains" in v and v.get("dt") is not None \
            and v.get("eps") is not None:
        # a command that runs B-FTTC + FTDO (ftdo reproduce): RK4 stability of its gains
        from ftdo_jax.config import load_gains_file
        from ftdo_jax.gains import Gains, validate_gains
        from ftdo_jax.stability import check_stable_dt

        gains = validate_gains(load_gains_file(v["gains"]) if v["gains"] else Gains(), 2)
        validate.number("dt", v["dt"], lo=0, lo_open=True)
        check_stable_dt(gains, float(v["dt"]), validate.eps(v["eps"]))
    if v.get("t_final") is not None and v.get("dt") is not None:
        n_steps = validate.steps(v["t_final"], v["dt"])
        if v.get("save_every") is not None and n_steps % v["save_every"]:
            from ftdo_jax.errors import ConfigError

            raise ConfigError("save_every", v["save_every"],
                              f"must be a positive integer dividing the {n_steps} steps")


if __name__ == "__main__":
    sys.exit(main())
