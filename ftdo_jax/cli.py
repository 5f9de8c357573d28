"""The ``ftdo`` command.

Subcommands live beside the code they drive: ``simulate`` and ``bounds`` here,
the rest in ``experiments`` and ``tune`` (each module in ``PLUGINS`` exposes
``register(subparsers)``). Bad input prints one line and exits with status 2;
a diverged rollout exits with status 1.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import warnings

#: Modules that add subcommands, loaded when present.
PLUGINS = (
    "ftdo_jax.experiments.paper",
    "ftdo_jax.experiments.montecarlo",
    "ftdo_jax.experiments.sweep",
    "ftdo_jax.experiments.bench",
    "ftdo_jax.experiments.planar_example",
    "ftdo_jax.tune.cli",
    "ftdo_jax.experiments.replot",
)


def use_all_cpu_cores() -> None:
    """Expose every CPU core as a JAX host device (before the backend starts)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def setup_dtype(dtype: str) -> None:
    """float64 (the CLI's default) turns on jax_enable_x64; float32 leaves it off."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def common_parser() -> argparse.ArgumentParser:
    """Options shared by the subcommands that run the closed loop."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                   help="floating-point precision (default float64)")
    return p


def add_loop_options(p: argparse.ArgumentParser, *, t_final: float | None = 5.0) -> None:
    """Options that describe one closed loop (controller, arm, gains, steps)."""
    p.add_argument("--config", metavar="FILE.toml", help="read settings from a TOML file; "
                   "command-line options override it")
    p.add_argument("--controller", help="controller (default bfttc_ftdo): "
                   "bfttc_ftdo, bfttc, ctpd, or another registered one")
    p.add_argument("--arm", help="arm model: two_link (default), planar:N, or FILE.toml")
    p.add_argument("--gains", metavar="FILE", help="gains from a JSON (ftdo tune) or TOML file")
    if t_final is not None:
        p.add_argument("--t-final", type=float, help=f"horizon in seconds (default {t_final})")
    p.add_argument("--dt", type=float, help="RK4 step in seconds (default 1e-3)")
    p.add_argument("--eps", type=float, help="signed-power regularisation; 0 = exact paper form "
                   "(default 1e-4)")


class LoopSettings(dict):
    """Resolved settings of one closed loop (a dict with attribute access)."""

    __getattr__ = dict.__getitem__


def resolve_loop(args, *, t_final_default: float = 5.0) -> LoopSettings:
    """Merge defaults, ``--config`` and command-line options into pytrees."""
    from ftdo_jax.config import (
        arm_from_spec,
        disturbance_from_table,
        load_gains_file,
        load_toml,
        reference_from_table,
    )
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.gains import gains_from_dict
    from ftdo_jax.powers import DEFAULT_EPS

    cfg = load_toml(args.config) if getattr(args, "config", None) else {}
    sim = dict(cfg.get("simulation", {}))
    pick = lambda name, default: (  # noqa: E731
        getattr(args, name) if getattr(args, name, None) is not None else sim.get(name, default)
    )
    controller = get_controller(pick("controller", "bfttc_ftdo"))
    arm_spec = getattr(args, "arm", None)
    if arm_spec and arm_spec.endswith(".toml"):
        arm_table = load_toml_arm(arm_spec)
        arm = arm_from_spec(arm_table.pop("kind", "two_link"), arm_table)
    else:
        arm = arm_from_spec(arm_spec or "two_link", cfg.get("arm"))
    base = controller.gains_type()
    gains = gains_from_dict(cfg.get("gains", {}), base) if "gains" in cfg else base
    if getattr(args, "gains", None):
        gains = load_gains_file(args.gains, base)
    if hasattr(arm, "n_joints") and arm.n_joints != 2 and hasattr(gains, "for_joints"):
        gains = gains.for_joints(arm.n_joints)
    reference = reference_from_table(cfg.get("reference")) if "reference" in cfg else None
    if hasattr(arm, "n_joints") and arm.n_joints != 2:
        from ftdo_jax.reference import SinusoidReference

        reference = (reference or SinusoidReference()).for_joints(arm.n_joints)
    t_final = pick("t_final", t_final_default)
    dt = pick("dt", 1e-3)
    eps = pick("eps", DEFAULT_EPS)
    for name, v in (("t_final", t_final), ("dt", dt), ("eps", eps)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(name, v, "must be a number")
    return LoopSettings(
        controller=controller.name, arm=arm, gains=gains, t_final=float(t_final),
        dt=float(dt), eps=float(eps),
        reference=reference,
        disturbance=disturbance_from_table(cfg.get("disturbance")) if "disturbance" in cfg else None,
        sim=sim,
    )


def load_toml_arm(path) -> dict:
    """The ``[arm]`` table of an arm file."""
    from ftdo_jax.config import load_toml

    data = load_toml(path)
    return dict(data.get("arm", {}))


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
    p.add_argument("--tol", type=float, default=1e-3, help="convergence tolerance on |e1| [rad]")
    p.add_argument("--out", metavar="FILE.npz", help="write t, q, dq, q_ref, tau, omega, omega_hat")
    p.add_argument("--plot", nargs="?", const="", metavar="FILE.png",
                   help="write a PNG of the run (default: beside --out, or simulate.png)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_run_simulate)


def _run_simulate(args) -> int:
    import numpy as np

    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.gains import Gains
    from ftdo_jax.metrics import DEFAULT_T_SS, trajectory_metrics
    from ftdo_jax.simulate import simulate

    s = resolve_loop(args)
    n = s.arm.n_joints
    q0 = args.q0 if args.q0 is not None else s.sim.get("q0", [0.2] * n)
    dq0 = args.dq0 if args.dq0 is not None else s.sim.get("dq0", [0.0] * n)
    for name, v in (("q0", q0), ("dq0", dq0)):
        if not isinstance(v, list) or len(v) != n:
            raise ConfigError(name, v, f"must have one value per joint ({n})")
    save_every = args.save_every if args.save_every is not None else s.sim.get("save_every", 1)
    dtype = np.float64 if args.dtype == "float64" else np.float32
    with warnings.catch_warnings():  # divergence is reported below
        warnings.simplefilter("ignore", RuntimeWarning)
        traj = simulate(
            s.arm, s.gains, np.asarray(q0, dtype), np.asarray(dq0, dtype), t_final=s.t_final,
            dt=s.dt, controller=s.controller, eps=s.eps, reference=s.reference,
            disturbance=s.disturbance, save_every=save_every,
        )
    bounds = fixed_time_bounds(s.gains) if isinstance(s.gains, Gains) else None
    t_obs = float(bounds.T4) if bounds is not None else 0.0
    t_ss = float(bounds.T5) if bounds is not None else DEFAULT_T_SS
    m = trajectory_metrics(traj, tol=args.tol, t_obs=t_obs, t_ss=t_ss).to_dict()
    report = {"controller": s.controller, "t_final": s.t_final, "dt": s.dt, "eps": s.eps,
              "dtype": args.dtype, "metrics": m, "diverged": bool(traj.diverged)}
    if bounds is not None:
        report["bounds"] = {k: float(v) for k, v in bounds._asdict().items()}
    if bool(traj.diverged):
        report["t_diverged"] = float(traj.t_diverged)
    if args.out:
        np.savez(args.out, **{k: np.asarray(getattr(traj, k)) for k in
                              ("t", "q", "dq", "q_ref", "tau", "omega", "omega_hat")})
    if args.plot is not None:
        path = args.plot or (os.path.splitext(args.out)[0] + ".png" if args.out else "simulate.png")
        from ftdo_jax.plotting import plot_trajectory

        plot_trajectory(traj, path, title=f"{s.controller}, q0 = {q0}",
                        t5=float(bounds.T5) if bounds is not None else None)
        report["plot"] = path
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print_report(report)
    if bool(traj.diverged):
        print(f"ftdo: rollout diverged at t = {float(traj.t_diverged):.4g} s", file=sys.stderr)
        return 1
    return 0


def _print_report(r: dict) -> None:
    print(f"controller {r['controller']}, t_final {r['t_final']} s, dt {r['dt']} s, "
          f"eps {r['eps']}, {r['dtype']}")
    from ftdo_jax.metrics import UNITS as units
    for k, v in r["metrics"].items():
        print(f"  {k:<17} {v:12.6g} {units.get(k, '')}")
    if "bounds" in r:
        b = r["bounds"]
        conv = r["metrics"]["convergence_time"]
        verdict = "within" if conv <= b["T5"] else "NOT within"
        print(f"  bounds: T3 {b['T3']:.4g} s, T4 {b['T4']:.4g} s, T5 {b['T5']:.4g} s "
              f"-> converged {verdict} T5")
    if "plot" in r:
        print(f"  plot: {r['plot']}")
    if r.get("diverged"):
        print(f"  DIVERGED at t = {r['t_diverged']:.4g} s (state frozen from then on; "
              "metrics cover the frozen trajectory)")


# --------------------------------------------------------------------------- bounds


def _register_bounds(sub, common):
    p = sub.add_parser("bounds", help="the fixed-time bounds T1..T5 of a set of gains",
                       description="Closed-form settling-time bounds, eqs. (18), (25), (29), (37).")
    p.add_argument("--config", metavar="FILE.toml", help="read [gains] from a TOML file")
    p.add_argument("--gains", metavar="FILE", help="gains from a JSON (ftdo tune) or TOML file")
    p.add_argument("--theta", type=float, default=1.0, help="θ of eq. (37), in (0, 1] (default 1)")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=_run_bounds)


def _run_bounds(args) -> int:
    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.config import load_gains_file, load_toml
    from ftdo_jax.gains import Gains, gains_from_dict, validate_gains

    gains = Gains()
    if args.config:
        gains = gains_from_dict(load_toml(args.config).get("gains", {}))
    if args.gains:
        gains = load_gains_file(args.gains)
    validate_gains(gains)
    b = {k: float(v) for k, v in fixed_time_bounds(gains, args.theta)._asdict().items()}
    if args.json:
        print(json.dumps(b, indent=2))
    else:
        eqs = {"T1": "(18)", "T2": "(25)", "T3": "(29)", "T4": "(37)", "T5": "T3 + T4"}
        for k, v in b.items():
            print(f"{k} = {v:.4f} s   eq. {eqs[k]}")
    return 0


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ftdo",
        description="Fixed-time control of robot arms with a disturbance observer "
                    "(Zhang et al., Processes 12, 93, 2024), in JAX.",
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
    return parser


def main(argv=None) -> int:
    use_all_cpu_cores()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from ftdo_jax.errors import ConfigError

    try:
        setup_dtype(getattr(args, "dtype", "float64"))
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"ftdo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ftdo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
