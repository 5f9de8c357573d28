"""``ftdo montecarlo``: robustness of controllers over random scenarios.

    ftdo montecarlo --controller bfttc_ftdo --controller bfttc --n 10000 \\
        --seed 0 --t-final 10 [--family sinusoid model_error initial_state] \\
        [--model-error 20] [--chunk 1024] [--gains [NAME=]FILE] [--config FILE.toml] \\
        [--control-period S --delay-ticks K ...] [--out DIR] [--resume DIR]

Every controller runs on the same scenarios (same seed). Writes to DIR:
``summary.json`` (n, n_diverged, the fraction converged within T5, mean and
5/50/95/99 % quantiles of every metric, the diverged samples listed),
``samples.npz`` (per-sample metrics ``<controller>__<metric>`` and scenario
parameters ``scenario__<name>``), three figures, ``run.json`` (the settings,
for ``--resume``) and ``chunks/<controller>/`` (finished chunks, written
atomically; ``--resume DIR`` continues from them).

A ``[montecarlo]`` table in ``--config`` sets the keys below, a ``[scenarios]``
table the :class:`~ftdo_jax.scenarios.ScenarioConfig`, a ``[control]`` table
(or the sampled-control options) the controller every sample runs
(:class:`~ftdo_jax.sampled.ControlConfig`, docs/sampled.md); options override
them. The ``sampling`` family draws each sample's period, delay, encoder and
torque limit instead (``[scenarios]`` ``sampling_*`` ranges).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# Settings (defaults of the command; a [montecarlo] table or options override them).
DEFAULTS = {
    "controllers": ["bfttc_ftdo"],
    "n": 1000,
    "seed": 0,
    "t_final": 10.0,
    "chunk": 1024,
    "block": None,  # None: 1024 on CPU, 8192 on accelerators
    "tol": 1e-3,
    "out": "montecarlo",
}
MONTECARLO_KEYS = tuple(DEFAULTS)

#: The sampled-control options (``ftdo_jax.commands.CONTROL_FLAGS``), as ``run.json`` keys.
CONTROL_RESUMED = ("control_period", "delay_ticks", "encoder_counts", "velocity",
                   "velocity_cutoff_hz", "torque_limit", "observer_torque")

#: The options that ``run.json`` records and ``--resume`` restores.
RESUMED = ("controller", "n", "seed", "t_final", "family", "model_error", "chunk", "block", "gains",
           "config", "arm", "dt", "eps", "tol", "dtype", "plots", *CONTROL_RESUMED)


#: The config tables this command adds (``load_toml``'s ``tables``).
CONFIG_TABLES = {"montecarlo": MONTECARLO_KEYS}


def register(sub, common):
    p = sub.add_parser(
        "montecarlo", parents=[common], help="Monte Carlo robustness study over random scenarios",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_study_options(p, t_final=DEFAULTS["t_final"], out=DEFAULTS["out"])
    p.add_argument("--n", type=int, help=f"number of samples (default {DEFAULTS['n']})")
    p.add_argument("--seed", type=int, help=f"PRNG seed (default {DEFAULTS['seed']})")
    p.add_argument("--family", nargs="+", action="extend", metavar="F",
                   help="scenario families (default sinusoid model_error initial_state); "
                        "any of sinusoid multisine step pulse model_error payload "
                        "initial_state noise saturation sampling (each sample's controller "
                        "period, delay, encoder and torque limit, docs/sampled.md)")
    p.add_argument("--model-error", type=float, metavar="P",
                   help="model error ±P %% (default 20; 0 <= P < 100)")
    p.add_argument("--chunk", type=int, help="samples per chunk, written to disk as it finishes "
                   f"(default {DEFAULTS['chunk']}); rounded up to a whole number of blocks on "
                   "every device (a line says so)")
    p.add_argument("--block", type=int, help="samples computed together per device (default "
                   "1024 on CPU, 8192 on accelerators); results are bit-identical for one block "
                   "size")
    p.add_argument("--resume", metavar="DIR", help="continue the study in DIR (its settings are "
                   "read from DIR/run.json)")
    p.add_argument("--no-plots", dest="plots", action="store_false", help="skip the figures")
    add_distributed_options(p)
    p.set_defaults(func=run, plots=True)


def add_distributed_options(p):
    """``--distributed`` and ``--coordinator/--num-processes/--process-id`` (also ``ftdo sweep``)."""
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first: one process per host, the "
                        "study spans every process's devices (coordinator from the environment: "
                        "SLURM, Open MPI, or JAX_COORDINATOR_ADDRESS etc.)")
    p.add_argument("--coordinator", metavar="HOST:PORT",
                   help="multi-process run: the coordinator's address (process 0 listens there); "
                        "with --num-processes and --process-id")
    p.add_argument("--num-processes", type=int, metavar="N", help="multi-process run: processes")
    p.add_argument("--process-id", type=int, metavar="I",
                   help="multi-process run: this process's index, 0 … N−1 (0 writes the results)")


def start_distributed(args) -> None:
    """``jax.distributed.initialize`` from the options, before anything touches a device.

    Every process runs the blocks of its own devices; results are gathered per
    chunk and process 0 writes them (:func:`ftdo_jax.study.run_chunks`).
    """
    from ftdo_jax.errors import ConfigError

    given = {"coordinator": args.coordinator, "num_processes": args.num_processes,
             "process_id": args.process_id}
    if all(v is None for v in given.values()):
        if getattr(args, "distributed", False):
            import jax

            jax.distributed.initialize()
        return
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise ConfigError(f"--{missing[0].replace('_', '-')}", None,
                          "--coordinator, --num-processes and --process-id go together")
    host, _, port = str(args.coordinator).rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError("--coordinator", args.coordinator, "must be HOST:PORT (port 1-65535)")
    if args.num_processes < 1:
        raise ConfigError("--num-processes", args.num_processes, "must be an integer >= 1")
    if not 0 <= args.process_id < args.num_processes:
        raise ConfigError("--process-id", args.process_id,
                          f"must lie in 0 … {args.num_processes - 1}")
    import jax

    jax.distributed.initialize(coordinator_address=args.coordinator,
                               num_processes=args.num_processes, process_id=args.process_id)


def add_study_options(p, *, t_final: float, out: str):
    """Loop options shared with ``ftdo sweep`` (``--controller`` may repeat), with
    the sampled controller's (:func:`ftdo_jax.commands.add_control_options`);
    ``t_final`` and ``out`` are the command's defaults."""
    from ftdo_jax.commands import add_control_options

    p.add_argument("--config", metavar="FILE.toml", help="settings from a TOML file "
                   "([simulation], [gains], [montecarlo], [scenarios], ...; default: none)")
    p.add_argument("--controller", action="append", metavar="NAME",
                   help="controller; repeat to compare several (default bfttc_ftdo)")
    p.add_argument("--arm", help="nominal arm: two_link (default) or FILE.toml")
    p.add_argument("--gains", action="append", metavar="[NAME=]FILE",
                   help="gains from a JSON (ftdo tune) or TOML file: FILE for every controller, "
                        "NAME=FILE for controller NAME only (wins over FILE); repeatable. A "
                        "[gains.NAME] table in a TOML file or --config holds NAME's own gains "
                        "(default: each controller's own defaults)")
    p.add_argument("--t-final", type=float, help=f"horizon in seconds (default {t_final:g})")
    p.add_argument("--dt", type=float, help="RK4 step in seconds (default 1e-3)")
    p.add_argument("--eps", type=float, help="signed-power regularisation (default 1e-4)")
    p.add_argument("--tol", type=float, help="convergence tolerance on |e1| [rad] (default 1e-3)")
    p.add_argument("--out", metavar="DIR", help=f"output directory (default {out})")
    add_control_options(p)


def resolve_controllers(args, table: dict, t_final: float):
    """One resolved loop (``cli.resolve_loop``) per ``--controller``."""
    from ftdo_jax import validate
    from ftdo_jax.commands import resolve_loop
    from ftdo_jax.errors import ConfigError

    names = args.controller or table.get("controllers") or DEFAULTS["controllers"]
    if isinstance(names, str):
        names = [names]
    if not isinstance(names, list) or not names:
        raise ConfigError("controllers", names, "must be a list of controller names")
    for name in names:
        validate.string("controller", name)
    from ftdo_jax.commands import gains_sources

    for name, path in gains_sources(getattr(args, "gains", None))[1].items():
        if name not in names:
            raise ConfigError("gains", f"{name}={path}", f"names a controller this run does not "
                              f"run; allowed: NAME one of {', '.join(dict.fromkeys(names))}")
    loops = {}
    for name in dict.fromkeys(names):
        ns = argparse.Namespace(**{**vars(args), "controller": name, "t_final": t_final})
        loops[name] = resolve_loop(ns, t_final_default=t_final)
    return loops


def _pick(args, name, table, default):
    v = getattr(args, name, None)
    return v if v is not None else table.get(name, default)


def loop_bounds(loops):
    """The fixed-time bounds T1 … T5 of the first study in ``loops`` that runs
    :class:`~ftdo_jax.gains.Gains` (None when none does)."""
    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.gains import Gains

    for s in loops.values():
        if isinstance(s.gains, Gains):
            return {k: float(v) for k, v in fixed_time_bounds(s.gains)._asdict().items()}
    return None


def loop_windows(loops):
    """(t_obs, t_ss) of every study in ``loops``: :func:`ftdo_jax.bounds.metric_windows`
    of the first that runs :class:`~ftdo_jax.gains.Gains` (T4, T5), so that every
    controller is measured over the same windows."""
    from ftdo_jax.bounds import metric_windows
    from ftdo_jax.gains import Gains

    gains = next((s.gains for s in loops.values() if isinstance(s.gains, Gains)), None)
    return metric_windows(gains)


def _given(args, k):
    """The value of option ``k`` as the user gave it (None: not given)."""
    if k == "dtype":
        return getattr(args, "dtype_given", getattr(args, "dtype", None))
    if k == "plots":
        return None if getattr(args, "plots", True) else False
    return getattr(args, k, None)


def _load_resume(args):
    """Restore the settings of the study in ``--resume DIR`` from its run.json.

    An option given together with ``--resume`` must equal the stored one (it
    cannot change the study); ``--no-plots`` is honoured.
    """
    from ftdo_jax import validate
    from ftdo_jax.commands import gains_sources
    from ftdo_jax.errors import ConfigError

    path = Path(args.resume) / "run.json"
    if not path.is_file():
        raise ConfigError("resume", args.resume, "has no run.json (not a montecarlo output dir)")
    saved = validate.read_json("resume", path)
    if not isinstance(saved, dict) or not set(saved) <= set(RESUMED) or "n" not in saved:
        raise ConfigError("resume", str(path), "is corrupt (not the run.json of ftdo "
                          "montecarlo); allowed: a study folder written by ftdo montecarlo")
    for k in RESUMED:
        given, stored = _given(args, k), saved.get(k)
        if given is None or k == "plots":
            continue
        same = (_same_files(given, stored) if k in ("config", "gains") else given == stored)
        if not same:
            raise ConfigError(k.replace("_", "-"), given, f"conflicts with --resume {args.resume}, "
                              f"whose study has {k} = {stored!r}; omit the option (a resumed "
                              "study keeps its settings) or start a new study with --out")
    if args.out is not None and os.path.realpath(args.out) != os.path.realpath(args.resume):
        raise ConfigError("out", args.out, f"conflicts with --resume {args.resume}: a resumed "
                          "study writes to its own folder; omit --out")
    plots = args.plots
    for k in RESUMED:
        setattr(args, k, saved.get(k))
    try:
        args.plots = validate.boolean("plots", saved.get("plots", True)) and plots
        args.dtype = validate.dtype_name("dtype", args.dtype)
        if args.config is not None:
            validate.input_file("config", args.config)
        plain, per_controller = gains_sources(args.gains)
        for gains_path in ([plain] if plain else []) + list(per_controller.values()):
            validate.input_file("gains", gains_path)
    except ConfigError as exc:
        raise _restored(exc, path) from None
    args.out = args.resume
    return args


def _same_files(a, b) -> bool:
    """Whether two ``--config`` or ``--gains`` values (a path, ``NAME=PATH``, a
    list of them, or None) name the same files."""
    def norm(v):
        vals = [] if v is None else [v] if isinstance(v, str) else v
        if not isinstance(vals, list) or not all(isinstance(x, str) for x in vals):
            return v
        out = []
        for x in vals:
            name, sep, path = x.partition("=")
            keep = sep and not os.path.exists(x)
            out.append((name, os.path.realpath(path)) if keep else ("", os.path.realpath(x)))
        return sorted(out)
    return norm(a) == norm(b)


def _restored(exc, path):
    """``exc`` with the run.json it came from named."""
    from ftdo_jax.errors import ConfigError

    return ConfigError(f"{exc.field} (restored from {path})", exc.value, exc.allowed)


def _check_previous_run(args, out: Path) -> None:
    """Refuse to overwrite the run.json and summary of another finished study in ``out``.

    A folder whose run.json records other settings (anything but the figures)
    and that holds finished chunks or a summary is another study: rewriting
    its run.json would make it un-resumable.
    """
    from ftdo_jax import validate
    from ftdo_jax.errors import ConfigError

    path = out / "run.json"
    if not path.exists():
        return
    finished = (out / "summary.json").exists() or any((out / "chunks").glob("*/chunk_*.npz"))
    if not finished:
        return  # a run stopped before its first chunk: nothing to lose
    old = validate.read_json("out", path)
    if not isinstance(old, dict):
        raise ConfigError("out", str(path), "is corrupt (not the run.json of ftdo montecarlo); "
                          "use another --out")
    new = {k: getattr(args, k, None) for k in RESUMED}

    def same(k):
        a, b = old.get(k), new.get(k)
        return _same_files(a, b) if k in ("config", "gains") else a == b

    diff = [k for k in RESUMED if k != "plots" and not same(k)]
    if diff:
        raise ConfigError("out", str(out), f"holds another finished study (its run.json differs in: "
                          f"{', '.join(diff)}); use another --out, or --resume {out}")


def _settings(args, cfg):
    """n, seed, t_final, chunk, block, tol and out from options, [montecarlo] and defaults."""
    from ftdo_jax import validate

    table = dict(cfg.get("montecarlo", {}))
    sim = cfg.get("simulation", {})
    n = validate.integer("n", _pick(args, "n", table, DEFAULTS["n"]), lo=1, hi=validate.MAX_SAMPLES)
    seed = validate.integer("seed", _pick(args, "seed", table, DEFAULTS["seed"]), lo=0,
                            hi=validate.MAX_SEED)
    t_final = validate.number("t_final", _pick(args, "t_final", table,
                                               sim.get("t_final", DEFAULTS["t_final"])),
                              lo=0, lo_open=True)
    chunk = validate.integer("chunk", _pick(args, "chunk", table, DEFAULTS["chunk"]), lo=1)
    block = _pick(args, "block", table, DEFAULTS["block"])
    if block is not None:
        block = validate.integer("block", block, lo=1)
    tol = validate.tol(_pick(args, "tol", table, DEFAULTS["tol"]))
    out = _pick(args, "out", table, DEFAULTS["out"])
    validate.string("montecarlo.out" if getattr(args, "out", None) is None else "out", out)
    validate.output_dir("out", out, create_parents=out == DEFAULTS["out"])
    if "controllers" in table:
        c = table["controllers"]
        if not isinstance(c, list) or not c:
            validate.string("montecarlo.controllers", c)
    return table, n, seed, t_final, chunk, block, tol, Path(out)


def _prepare(args):
    """Every setting of the study, checked (nothing is written)."""
    import numpy as np

    from ftdo_jax import outdir, validate
    from ftdo_jax.commands import tables
    from ftdo_jax.config import load_toml
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import ChunkStore, LoopSpec, StudySpec, warn_empty_loop_windows

    # ---- everything is checked before the first byte is written
    cfg = load_toml(args.config, tables(args) or CONFIG_TABLES) if args.config else {}
    validate.unused(cfg, {"simulation": (("q0", "dq0", "save_every"), "the scenarios set the "
                                         "initial state; only metrics are kept"),
                          "disturbance": (None, "the scenarios draw the forces")},
                    "ftdo montecarlo")
    table, n, seed, t_final, chunk, block, tol, out = _settings(args, cfg)
    if not (getattr(args, "distributed", False) or getattr(args, "num_processes", None)):
        outdir.probe(out)  # another writer's folder is refused before its contents are read
    scen = dict(cfg.get("scenarios", {}))
    if args.family:
        scen["families"] = list(args.family)
    if args.model_error is not None:
        scen["model_error_percent"] = args.model_error
    scenarios = ScenarioConfig.from_dict(scen)
    loops = resolve_controllers(args, table, float(t_final))
    bounds = loop_bounds(loops)
    t_obs, t_ss = loop_windows(loops)
    dtype = np.float64 if args.dtype == "float64" else np.float32
    specs = {}
    for name, s in loops.items():
        spec = StudySpec(
            loop=LoopSpec(controller=name, t_final=s.t_final, dt=s.dt, eps=s.eps, tol=float(tol),
                          t_obs=float(t_obs), t_ss=float(t_ss), control=s.control),
            scenarios=scenarios, n=n, seed=seed, chunk=chunk, block=block, gains=s.gains,
            model=s.arm, reference=s.reference,
        )
        specs[name] = spec.checked(dtype, n_runs=len(loops))
        warn_empty_loop_windows(specs[name].loop)  # before the progress bars start
        # a folder holding another study is refused here, before anything is written
        ChunkStore.check(out / "chunks" / name, specs[name].fingerprint(dtype))
    _check_previous_run(args, out)

    return specs, loops, bounds, scenarios, dtype, (n, seed, t_final, chunk, block, tol, out)


def run(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from ftdo_jax import outdir, validate
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.held_warnings import ready
    from ftdo_jax.study import run_study, summarize

    start_distributed(args)  # before anything touches a device
    if args.resume and not (args.distributed or args.num_processes):
        outdir.probe(args.resume)  # a running study is not resumed beside itself
        args = _load_resume(args)
    try:
        prep = _prepare(args)
    except ConfigError as exc:
        if not args.resume:
            raise
        raise _restored(exc, Path(args.resume) / "run.json") from None
    specs, loops, bounds, scenarios, dtype, (n, seed, t_final, chunk, block, tol, out) = prep

    import jax

    if args.chunk is not None or chunk != DEFAULTS["chunk"]:
        # a chunk is a whole number of blocks on every device: say what --chunk became
        from ftdo_jax.study import chunk_note, default_block, study_devices

        note = chunk_note(chunk, n, len(study_devices()), block or default_block(),
                          name="--chunk" if args.chunk is not None else "[montecarlo] chunk")
        if note:
            validate.warn(note)
    ready()

    if jax.process_index() == 0:  # process 0 writes everything
        outdir.hold(out)  # one writer per folder, to the end of the run
        run_json = {k: getattr(args, k, None) for k in RESUMED}
        from ftdo_jax.study import atomic_write

        atomic_write(out / "run.json", json.dumps(run_json, indent=2).encode())

    results, t_start = {}, time.perf_counter()
    for name, spec in specs.items():
        with tqdm(total=n, unit="sample", desc=name, file=sys.stderr, dynamic_ncols=True,
                  smoothing=0.3) as bar:
            results[name] = run_study(spec, out_dir=out / "chunks" / name, progress=bar.update,
                                      dtype=dtype)
    wall = time.perf_counter() - t_start

    summary = {
        "settings": {"n": n, "seed": seed, "t_final": float(t_final), "tol": float(tol),
                     "chunk": chunk, "block": block, "dtype": args.dtype,
                     "dt": next(iter(loops.values())).dt, "eps": next(iter(loops.values())).eps,
                     "scenarios": scenarios.to_dict(), "control": _control_json(loops)},
        "bounds": bounds,
        "devices": {"count": jax.device_count(), "platform": jax.default_backend(),
                    "processes": jax.process_count()},
        "wall_s": round(wall, 2),
        "controllers": {},
    }
    t5 = bounds["T5"] if bounds else None
    arrays = {}
    for name, r in results.items():
        summary["controllers"][name] = {
            **summarize(r.samples, t5=t5),
            "wall_s": round(r.wall_s, 2), "n_computed": r.n_computed,
            "samples_per_s": round(r.n_computed / r.wall_s, 1) if r.wall_s > 0 else None,
        }
        for k, v in r.samples.items():
            if k in _METRIC_KEYS:
                arrays[f"{name}__{k}"] = v
            else:
                arrays.setdefault(f"scenario__{k}", v)
    if jax.process_index() == 0:
        (out / "summary.json").write_text(validate.dumps(summary, indent=2))
        np.savez(out / "samples.npz", **arrays)
        if args.plots:
            summary["plots"] = make_plots(results, out, t5=t5, t_final=float(t_final))
            (out / "summary.json").write_text(validate.dumps(summary, indent=2))
        print_summary(summary, out)
    else:
        print(f"process {jax.process_index()} of {jax.process_count()}: done "
              f"(process 0 writes {out})")
    return 0


def _control_json(loops):
    """The loop's sampled controller as a dict (None: the continuous loop)."""
    control = next(iter(loops.values())).control
    return None if control is None else control.to_dict()


_METRIC_KEYS = ("convergence_time", "rmse", "iae", "ise", "peak_torque", "chattering",
                "chattering_ss", "observer_rms", "diverged", "t_diverged")


def make_plots(results: dict, out: Path, *, t5, t_final):
    """The study's three figures; returns their paths."""
    import numpy as np
    from ftdo_jax.experiments.study_plots import distribution_figure, scatter_figure

    ok = {k: ~np.asarray(r.samples["diverged"], bool) for k, r in results.items()}
    conv = {k: r.samples["convergence_time"][ok[k]] for k, r in results.items()}
    peak = {k: r.samples["peak_torque"][ok[k]] for k, r in results.items()}
    amp = {k: r.samples["force_amplitude"][ok[k]] for k, r in results.items()}
    n = next(iter(results.values())).n
    paths = [
        distribution_figure(conv, out / "convergence_time.png", quantity="convergence time",
                            unit="s", t5=t5, t_final=t_final,
                            title=f"Convergence time (|e1| ≤ tol), {n} scenarios"),
        distribution_figure(peak, out / "peak_torque.png", quantity="peak |τ|", unit="N m",
                            log=True, title=f"Peak torque, {n} scenarios"),
        scatter_figure(amp, conv, out / "convergence_vs_amplitude.png",
                       xlabel="disturbance amplitude bound max_i Σ|a| [N]",
                       ylabel="convergence time [s]", t5=t5,
                       title="Convergence time against disturbance amplitude"),
    ]
    return [os.path.basename(p) for p in paths]


def print_summary(summary: dict, out: Path) -> None:
    b = summary["bounds"]
    print(f"{summary['settings']['n']} scenarios, t_final {summary['settings']['t_final']} s, "
          f"{summary['devices']['count']} {summary['devices']['platform']} device(s), "
          f"{summary['wall_s']} s" + (f", T5 = {b['T5']:.4g} s" if b else ""))
    for name, s in summary["controllers"].items():
        conv = s["metrics"]["convergence_time"]
        frac = s.get("fraction_converged_within_T5")
        fmt = lambda v: "inf" if v is None else f"{v:.4g}"  # noqa: E731
        print(f"  {name:<12} diverged {s['n_diverged']:>5}   "
              + (f"within T5 {100 * frac:6.2f} %   " if frac is not None else "")
              + f"conv. time median {fmt(conv['q50'])} s, q99 {fmt(conv['q99'])} s   "
              f"rmse median {fmt(s['metrics']['rmse']['q50'])} rad   "
              f"peak |tau| q99 {fmt(s['metrics']['peak_torque']['q99'])} N m")
    print(f"  wrote {out}/summary.json, samples.npz" + (
        ", " + ", ".join(summary["plots"]) if summary.get("plots") else ""))
