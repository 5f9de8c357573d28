"""``ftdo sweep``: a metric over a grid of initial states, or of controller periods and delays.

    ftdo sweep --q1 -1 1 41 --q2 -1 1 41 [--controller bfttc_ftdo --controller bfttc]
               [--dq0 0 0] [--metric convergence_time] [--t-final 5] [--out DIR]
    ftdo sweep --sweep period --periods 0.5e-3 1e-3 2e-3 5e-3 --delays 0 1 2
               [--q0 0.2 0.2] [--encoder-counts N] [--velocity difference]
               [--torque-limit NM] [--metric rmse] [--t-final 5] [--out DIR]

The nominal arm (plant = model), the paper's disturbance f = [0.2 sin t,
0.2 cos t] and q̇(0) = ``--dq0``. ``--sweep q0`` (the default) puts q(0) on
the grid of ``--q1`` × ``--q2``; ``--sweep period`` starts every cell from
``--q0`` and runs the sampled controller (docs/sampled.md) with the cell's
period (a whole multiple of ``--dt``) and delay in ticks, the other settings
(encoder counts, velocity estimate, torque limit, observer torque) from the
sampled-control options or the ``[control]`` table. Both run every cell in
one program. Writes ``sweep.json`` (per controller: the metric's maximum and
median, diverged and unconverged cells; for ``--sweep q0`` the fraction
within T5, for ``--sweep period`` the best cell and, per delay, the largest
period up to which no cell diverged), ``sweep.npz`` (the grids) and
``sweep_heatmap.png``: for the convergence time over q(0), T5 marked on the
colour bar — the picture of "fixed time, independent of the initial state";
otherwise the metric per cell. Diverged cells count as +inf (red).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

# Settings.
T_FINAL = 5.0
PAPER_FORCE = {"sin_amplitude": (0.2, 0.2), "sin_frequency": (1.0, 1.0),
               "sin_phase": (0.0, math.pi / 2)}
OUT = "sweep"
Q_GRID = [-1.0, 1.0, 41]
PERIODS = [1e-3, 2e-3, 5e-3, 1e-2]
DELAYS = [0, 1, 2]
Q0 = [0.2, 0.2]
#: the metrics a sweep can map (``ftdo_jax.metrics.Metrics``) and their units
METRICS = {"convergence_time": "s", "rmse": "rad", "iae": "rad s", "ise": "rad² s",
           "peak_torque": "N m", "chattering": "N m/s", "chattering_ss": "N m/s",
           "observer_rms": "rad/s²"}
MAX_PERIODS = 1000
CHUNK = 1024  # samples per chunk


def register(sub, common):
    from ftdo_jax.experiments.montecarlo import add_distributed_options, add_study_options

    p = sub.add_parser("sweep", parents=[common],
                       help="a metric over a grid of q(0), or of controller periods and delays",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_study_options(p, t_final=T_FINAL, out=OUT)
    p.add_argument("--sweep", choices=("q0", "period"), default="q0",
                   help="what the grid spans: q0, the initial angles q1(0) × q2(0), or "
                        "period, the sampled controller's period × delay (default %(default)s)")
    p.add_argument("--metric", choices=tuple(METRICS), default="convergence_time",
                   help="the metric per cell (default convergence_time)")
    p.add_argument("--q1", type=float, nargs=3, metavar=("LOW", "HIGH", "N"),
                   help="--sweep q0: grid of q1(0) [rad] (default -1 1 41)")
    p.add_argument("--q2", type=float, nargs=3, metavar=("LOW", "HIGH", "N"),
                   help="--sweep q0: grid of q2(0) [rad] (default -1 1 41)")
    p.add_argument("--periods", type=float, nargs="+", metavar="S",
                   help="--sweep period: controller periods [s], whole multiples of --dt "
                        "(default 0.001 0.002 0.005 0.01)")
    p.add_argument("--delays", type=int, nargs="+", metavar="K",
                   help="--sweep period: delays [ticks] (default 0 1 2)")
    p.add_argument("--q0", type=float, nargs=2, metavar="Q",
                   help="--sweep period: initial angles [rad] (default 0.2 0.2)")
    p.add_argument("--joints", type=int, nargs=2, metavar=("I", "J"), default=[1, 2],
                   help="--sweep q0 on an arm of more joints: the two joints (1-based) whose "
                        "q(0) --q1 and --q2 span; the others start on the reference, "
                        "q(0) = q_d(0) (default 1 2)")
    p.add_argument("--dq0", type=float, nargs=2, metavar="DQ", default=[0.0, 0.0],
                   help="initial rates [rad/s] (default 0 0)")
    p.add_argument("--chunk", type=int, help=f"samples per chunk (default {CHUNK})")
    p.add_argument("--block", type=int, help="samples vmapped together per device (default: "
                   "the samples per device rounded up to a power of two, at most 1024 on CPU "
                   "and 8192 on accelerators)")
    add_distributed_options(p)
    p.set_defaults(func=run)


def grid_axis(spec, name):
    """``numpy.linspace`` of a (low, high, n) triple; ConfigError if malformed."""
    import numpy as np

    from ftdo_jax import validate
    from ftdo_jax.errors import ConfigError

    lo, hi, n = spec
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ConfigError(name, list(spec), "low must be <= high, both finite")
    if not math.isfinite(n) or n != int(n) or n < 1:
        raise ConfigError(name, list(spec), "the number of points must be an integer >= 1")
    if n > validate.MAX_SAMPLES:
        raise ConfigError(name, list(spec), f"at most {validate.MAX_SAMPLES} points")
    if n > 1 and lo == hi:
        raise ConfigError(name, list(spec), "low == high with more than one point repeats one "
                          "cell; allowed: low < high, or N = 1")
    grid = np.linspace(lo, hi, int(n))
    if not np.all(np.isfinite(grid)) or np.min(np.abs(grid)) > validate.Q_BOUND:
        raise ConfigError(name, list(spec), f"the grid must reach |q| <= {validate.Q_BOUND:g} "
                          "rad (beyond it every run counts as diverged at once)")
    if np.max(np.abs(grid)) > validate.Q_BOUND:
        validate.warn(f"{name}: cells with |q| > {validate.Q_BOUND:g} rad count as diverged at once")
    return grid


def grid_scenarios(q1, q2, dq0, nominal, dtype, joints=(0, 1), base=None):
    """A batch of scenarios: q(0) over the grid (row-major, q2 slowest), nominal plant.

    On an arm of n > 2 joints the grid spans joints ``joints`` (0-based) and the
    others start at ``base`` (n,); q̇(0) = ``dq0`` on the two joints, 0 elsewhere."""
    import numpy as np

    Q1, Q2 = np.meshgrid(q1, q2)
    n = nominal.n_joints
    if n == 2 and tuple(joints) == (0, 1):
        return paper_scenarios(np.stack([Q1.ravel(), Q2.ravel()], axis=1), dq0, nominal, dtype)
    q0 = np.tile(np.asarray(base if base is not None else np.zeros(n), float), (Q1.size, 1))
    q0[:, joints[0]], q0[:, joints[1]] = Q1.ravel(), Q2.ravel()
    v0 = np.zeros(n)
    v0[list(joints)] = dq0
    return paper_scenarios(q0, v0, nominal, dtype)


def paper_scenarios(q0, dq0, nominal, dtype, sampling=None, max_delay=None):
    """A batch of scenarios from the (n, 2) initial angles ``q0``: the paper's
    force, the nominal plant, q̇(0) = ``dq0`` and (``sampling``, a batched
    :class:`~ftdo_jax.scenarios.SamplingDraw`) a sampled controller per scenario."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.scenarios import Scenario, ScenarioForce

    n = int(np.shape(q0)[0])
    rep = lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (n,) + np.shape(x))  # noqa: E731
    force = ScenarioForce(
        sin_amplitude=rep(PAPER_FORCE["sin_amplitude"]), sin_frequency=rep(PAPER_FORCE["sin_frequency"]),
        sin_phase=rep(PAPER_FORCE["sin_phase"]), ms_amplitude=rep(((0.0, 0.0),)),
        ms_frequency=rep(((0.0, 0.0),)), ms_phase=rep(((0.0, 0.0),)), step_value=rep((0.0, 0.0)),
        step_on=rep(0.0), step_off=rep(0.0), terms=("sinusoid",),
    )
    plant = as_arrays(nominal, dtype)
    plant = jax.tree_util.tree_map(rep, plant)  # every leaf; static fields stay
    return Scenario(
        q0=jnp.asarray(q0, dtype), dq0=rep(dq0),
        plant=plant, disturbance=force, noise_key=jnp.zeros((n, 2), jnp.uint32),
        noise_q=rep(0.0), noise_dq=rep(0.0), tau_max=rep(jnp.inf), sampling=sampling,
        max_delay=max_delay,
    )


def period_axes(args, dt: float):
    """The swept periods and delays, checked: periods whole multiples of ``dt``,
    delays integers in [0, 1000], no repeats."""
    from ftdo_jax import validate
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.sampled import ControlConfig

    periods = list(PERIODS if args.periods is None else args.periods)
    delays = list(DELAYS if args.delays is None else args.delays)
    for name, values in (("periods", periods), ("delays", delays)):
        if len(values) > MAX_PERIODS:
            raise ConfigError(name, f"{len(values)} values", f"allowed: at most {MAX_PERIODS}")
        if len(set(values)) != len(values):
            raise ConfigError(name, values, "repeats a value; allowed: distinct values")
    for p in periods:
        validate.number("periods", p, lo=0, lo_open=True)
        try:
            ControlConfig(period=float(p)).ticks(dt)
        except ConfigError as exc:
            raise ConfigError("periods", p, exc.allowed) from None
    for k in delays:
        if not 0 <= k <= 1000:
            raise ConfigError("delays", k, "must be integers in [0, 1000] (ticks)")
    return [float(p) for p in periods], [int(k) for k in delays]


def period_scenarios(periods, delays, q0, dq0, nominal, control, dtype):
    """A batch of scenarios, one per (delay, period) cell (row-major, delay slowest):
    ``q0``, the paper's force, the nominal plant, and the sampled controller of
    the cell (encoder and torque limit from ``control``)."""
    import math

    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax.scenarios import SamplingDraw

    P, K = np.meshgrid(np.asarray(periods, float), np.asarray(delays, int))
    n = P.size
    counts = control.encoder_counts
    resolution = 0.0 if counts is None else 2 * math.pi / counts
    limit = math.inf if control.torque_limit is None else float(control.torque_limit)
    sampling = SamplingDraw(period=jnp.asarray(P.ravel(), dtype),
                            delay=jnp.asarray(K.ravel(), jnp.int32),
                            resolution=jnp.full((n,), resolution, dtype),
                            limit=jnp.full((n,), limit, dtype))
    return paper_scenarios(np.broadcast_to(np.asarray(q0, float), (n, 2)), dq0, nominal, dtype,
                           sampling=sampling, max_delay=max(delays))


def _check_mode(args, cfg):
    """Options of the other ``--sweep`` mode are refused."""
    from ftdo_jax.errors import ConfigError

    if args.sweep == "q0":
        for name in ("periods", "delays", "q0"):
            if getattr(args, name) is not None:
                raise ConfigError(name, getattr(args, name), "applies to --sweep period; "
                                  "allowed with --sweep q0: --q1, --q2")
        return
    for name in ("q1", "q2"):
        if getattr(args, name) is not None:
            raise ConfigError(name, getattr(args, name), "applies to --sweep q0; allowed "
                              "with --sweep period: --periods, --delays, --q0")
    for flag, key in (("control_period", "period"), ("delay_ticks", "delay_ticks")):
        if getattr(args, flag, None) is not None:
            raise ConfigError(flag.replace("_", "-"), getattr(args, flag),
                              f"--sweep period sets the {key} of each cell; allowed: --periods, "
                              "--delays (omit this option)")
        if key in cfg.get("control", {}):
            raise ConfigError(f"control.{key}", cfg["control"][key],
                              f"--sweep period sets the {key} of each cell; allowed: --periods, "
                              "--delays (remove the key from [control])")


def cell_values(samples, metric):
    """The metric per cell, +inf where the run diverged."""
    import numpy as np

    return np.where(samples["diverged"], np.inf, np.asarray(samples[metric], float))


def largest_stable_periods(diverged, periods, delays):
    """Per delay: the largest period up to which no cell diverged (``diverged``:
    (delays, periods) booleans; None: the shortest period already diverged)."""
    import numpy as np

    order = np.argsort(periods)
    out = {}
    for i, k in enumerate(delays):
        best = None
        for j in order:
            if diverged[i, j]:
                break
            best = float(periods[j])
        out[str(k)] = best
    return out


def run(args) -> int:
    import dataclasses

    import numpy as np
    from ftdo_jax.experiments.montecarlo import (
        loop_bounds,
        loop_windows,
        resolve_controllers,
        start_distributed,
    )
    from tqdm import tqdm

    from ftdo_jax import held_warnings, validate
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.sampled import make_loop
    from ftdo_jax.study import LoopSpec, run_batch, warn_empty_loop_windows

    start_distributed(args)  # before anything touches a device
    # ---- everything is checked before anything runs or is written
    from ftdo_jax.commands import tables
    from ftdo_jax.config import load_toml

    cfg = load_toml(args.config, tables(args)) if args.config else {}
    _check_mode(args, cfg)
    period_mode = args.sweep == "period"
    if period_mode:
        dt = args.dt if args.dt is not None else cfg.get("simulation", {}).get("dt", 1e-3)
        dt = float(validate.number("dt", dt, lo=0, lo_open=True))
        periods, delays = period_axes(args, dt)
        q0 = Q0 if args.q0 is None else list(args.q0)
        validate.numbers("q0", q0, shapes=[(2,)], what="two finite numbers")
        shape, name_cells = (len(delays), len(periods)), "periods/delays"
        cells_value = [periods, delays]
    else:
        q1 = grid_axis(Q_GRID if args.q1 is None else args.q1, "q1")
        q2 = grid_axis(Q_GRID if args.q2 is None else args.q2, "q2")
        shape, name_cells = (q2.size, q1.size), "q1/q2"
        cells_value = [list(args.q1 or Q_GRID), list(args.q2 or Q_GRID)]
    validate.numbers("dq0", list(args.dq0), shapes=[(2,)], what="two finite numbers")
    out = Path(args.out if args.out is not None else OUT)
    validate.output_dir("out", out, create_parents=args.out is None)
    validate.unused(cfg, {"simulation": (("q0", "dq0", "save_every"), "the grid or --q0 sets "
                                         "q(0), --dq0 sets dq(0), only metrics are kept"),
                          "disturbance": (None, "the sweep applies the paper's force"),
                          "scenarios": (None, "the sweep is a grid, not random scenarios"),
                          "montecarlo": (None, "settings of ftdo montecarlo")}, "ftdo sweep")
    t_final = args.t_final if args.t_final is not None else cfg.get("simulation", {}).get(
        "t_final", T_FINAL)
    t_final = validate.number("t_final", t_final, lo=0, lo_open=True)
    cells = shape[0] * shape[1]
    # the grid's scenarios are built in memory: ~60 numbers per cell
    validate.check_memory(name_cells, cells_value, 3.0 * cells * 60 * 8,
                          f"a grid of {cells:.3g} cells")
    if cells > validate.MAX_SAMPLES:
        raise ConfigError(name_cells, cells_value,
                          f"{cells:.3g} cells; allowed: at most {validate.MAX_SAMPLES}")
    # --sweep period: each loop's controller runs sampled (the period and delay per cell)
    loop_args = argparse.Namespace(**{**vars(args), "control_period": dt}) if period_mode else args
    loops = resolve_controllers(loop_args, {}, float(t_final))
    for s in loops.values():
        if s.arm.n_joints != 2 and period_mode:
            raise ConfigError("arm", f"{s.arm.n_joints} joints", "ftdo sweep --sweep period "
                              "runs the paper's two-joint case: allowed: a two-joint arm")
        if len(set(args.joints)) != 2 or not all(1 <= j <= s.arm.n_joints for j in args.joints):
            raise ConfigError("joints", args.joints, f"allowed: two different joints in 1 … "
                              f"{s.arm.n_joints}")
        validate.check_resources(n_steps=s.n_steps, n_samples=cells, n_runs=len(loops),
                                 name=name_cells, value=cells_value)
    if args.chunk is not None:
        validate.integer("chunk", args.chunk, lo=1)
    if args.block is not None:
        validate.check_block(validate.integer("block", args.block, lo=1), 2)
    bounds = loop_bounds(loops)
    t5 = bounds["T5"] if bounds else None
    t_obs, t_ss = loop_windows(loops)
    tol = validate.tol(args.tol if args.tol is not None else 1e-3)
    dtype = np.float64 if args.dtype == "float64" else np.float32
    metric = args.metric
    specs = {}
    for name, s in loops.items():
        control = s.control
        if period_mode:  # the cells give the numbers; the loop, the estimate and the observer
            control = dataclasses.replace(control, period=s.dt, delay_ticks=0)
        spec = LoopSpec(controller=name, t_final=s.t_final, dt=s.dt, eps=s.eps, tol=float(tol),
                        t_obs=t_obs, t_ss=t_ss, model_is_plant=True, control=control)
        if control is not None:  # refuses settings the controller cannot run, before compiling
            make_loop(get_controller(name), s.eps, dt=s.dt, control=control,
                      max_delay=max(delays) if period_mode else None)
        specs[name] = spec
        warn_empty_loop_windows(spec)  # before the progress bars start
    import jax

    if args.chunk is not None:  # a chunk is a whole number of blocks per device: say so
        from ftdo_jax.study import batch_block, chunk_note, study_devices

        n_dev = len(study_devices())
        note = chunk_note(args.chunk, cells, n_dev, args.block or batch_block(cells, n_dev),
                          name="--chunk")
        if note:
            validate.warn(note)
    held_warnings.ready()

    writer = jax.process_index() == 0  # process 0 writes everything
    if writer:
        from ftdo_jax import outdir

        outdir.hold(out)  # one writer per folder, to the end of the run
    report = {"sweep": args.sweep, "metric": metric}
    if period_mode:
        report.update(periods=periods, delays=delays, q0=q0)
        arrays = {"periods": np.asarray(periods), "delays": np.asarray(delays)}
    else:
        report.update(q1=cells_value[0], q2=cells_value[1])
        arrays = {"q1": q1, "q2": q2}
    report.update({"dq0": args.dq0, "t_final": float(t_final), "tol": tol, "bounds": bounds,
                   "control": _control_json(specs, period_mode), "controllers": {}})
    grids = {}
    for name, s in loops.items():
        spec = specs[name]
        if period_mode:
            scen = period_scenarios(periods, delays, q0, args.dq0, s.arm, spec.control, dtype)
        else:
            from ftdo_jax.reference import as_reference

            base = np.asarray(as_reference(s.reference, s.arm.n_joints)(0.0))
            scen = grid_scenarios(q1, q2, args.dq0, s.arm, dtype,
                                  joints=tuple(j - 1 for j in args.joints), base=base)
        with tqdm(total=cells, unit="sample", desc=name, file=sys.stderr) as bar:
            r = run_batch(scen, spec, gains=s.gains, model=s.arm, reference=s.reference,
                          chunk=args.chunk or CHUNK, block=args.block, progress=bar.update)
        diverged = np.asarray(r.samples["diverged"], bool).reshape(shape)
        grid = cell_values(r.samples, metric).reshape(shape)
        grids[name] = grid
        arrays[f"{name}__{metric}"] = grid
        fin = np.isfinite(grid)
        if period_mode:
            arrays[f"{name}__diverged"] = diverged
            arrays[f"{name}__peak_torque"] = r.samples["peak_torque"].reshape(shape)
            i, j = np.unravel_index(np.argmin(np.where(fin, grid, np.inf)), shape)
            report["controllers"][name] = {
                f"max_{metric}": float(grid[fin].max()) if fin.any() else None,
                f"median_{metric}": float(np.median(grid[fin])) if fin.any() else None,
                "best": {"period": periods[j], "delay_ticks": delays[i],
                         metric: float(grid[i, j])} if fin.any() else None,
                "n_not_finite": int((~fin).sum()), "n_diverged": int(diverged.sum()),
                "largest_stable_period": largest_stable_periods(diverged, periods, delays),
                "wall_s": round(r.wall_s, 2),
            }
            continue
        if metric != "convergence_time":
            report["controllers"][name] = {
                f"max_{metric}": float(grid[fin].max()) if fin.any() else None,
                f"median_{metric}": float(np.median(grid[fin])) if fin.any() else None}
        conv = cell_values(r.samples, "convergence_time").reshape(shape)
        arrays[f"{name}__convergence_time"] = conv
        arrays[f"{name}__peak_torque"] = r.samples["peak_torque"].reshape(shape)
        fin = np.isfinite(conv)
        report["controllers"].setdefault(name, {}).update({
            "max_convergence_time": float(conv[fin].max()) if fin.any() else None,
            "median_convergence_time": float(np.median(conv[fin])) if fin.any() else None,
            "n_not_converged": int((~fin).sum()), "n_diverged": int(diverged.sum()),
            "fraction_within_T5": float(np.mean(conv <= t5)) if t5 is not None else None,
            "wall_s": round(r.wall_s, 2),
        })
    if not writer:
        print(f"process {jax.process_index()} of {jax.process_count()}: done "
              f"(process 0 writes {out})")
        return 0
    plot = sweep_figure(report, arrays, out / "sweep_heatmap.png")
    report["plot"] = Path(plot).name
    (out / "sweep.json").write_text(validate.dumps(report, indent=2))
    np.savez(out / "sweep.npz", **arrays)
    for name, c in report["controllers"].items():
        if period_mode:
            b = c["best"]
            print(f"{name:<12} {metric}: best {b[metric]:.4g} at period {1e3 * b['period']:g} ms, "
                  f"delay {b['delay_ticks']}" if b else f"{name:<12} {metric}: no finite cell",
                  end="")
            print(f"; diverged {c['n_diverged']} of {cells}; largest stable period per delay: "
                  + ", ".join(f"{k}: {'none' if v is None else f'{1e3 * v:g} ms'}"
                              for k, v in c["largest_stable_period"].items()))
            continue
        line = f"{name:<12} "
        if metric != "convergence_time":
            mx = c[f"max_{metric}"]
            line += f"max {metric} {mx if mx is None else f'{mx:.4g}'} {METRICS[metric]}; "
        mx = c["max_convergence_time"]
        print(line + f"max conv. time {mx if mx is None else round(mx, 4)} s"
              + (f" (T5 = {t5:.4g} s), within T5 {100 * c['fraction_within_T5']:.1f} %" if t5 else "")
              + f", not converged {c['n_not_converged']}, diverged {c['n_diverged']}")
    print(f"wrote {out}/sweep.json, sweep.npz, {report['plot']}")
    return 0


def sweep_figure(report: dict, arrays, path) -> str:
    """``sweep_heatmap.png`` of a sweep from its ``sweep.json`` (``report``) and
    ``sweep.npz`` (``arrays``): the convergence time over q(0) with T5 marked,
    or the metric over q(0) or over the period and delay."""
    from ftdo_jax.experiments.study_plots import heatmap_figure, metric_heatmap

    metric = report.get("metric", "convergence_time")
    grids = {name: arrays[f"{name}__{metric}"] for name in report["controllers"]}
    t_final = float(report["t_final"])
    label = f"{metric} [{METRICS[metric]}]"
    if report.get("sweep") == "period":
        return metric_heatmap(
            [f"{1e3 * p:g}" for p in report["periods"]], [str(k) for k in report["delays"]],
            grids, path, xlabel="controller period [ms]", ylabel="delay [ticks]", label=label,
            title=f"{metric} over the controller's period and delay, q(0) = {report['q0']}, "
                  f"{t_final:g} s")
    q1, q2 = arrays["q1"], arrays["q2"]
    if metric == "convergence_time":
        t5 = (report.get("bounds") or {}).get("T5")
        return heatmap_figure(q1, q2, grids, path, t5=t5, t_final=t_final,
                              title=f"Convergence time over q(0), q̇(0) = {report.get('dq0')}")
    return metric_heatmap(q1, q2, grids, path, xlabel="q1(0) [rad]", ylabel="q2(0) [rad]",
                          label=label, title=f"{metric} over q(0), q̇(0) = {report.get('dq0')}")


def _control_json(specs, period_mode):
    """The loops' controller settings (None: the continuous loop; ``--sweep period``:
    without the period and delay, which are the cells')."""
    control = next(iter(specs.values())).control
    if control is None:
        return None
    d = control.to_dict()
    if period_mode:
        del d["period"], d["delay_ticks"]
    return d
