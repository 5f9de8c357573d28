"""``ftdo sweep``: convergence time over a grid of initial states.

    ftdo sweep --q1 -1 1 41 --q2 -1 1 41 [--controller bfttc_ftdo --controller bfttc]
               [--dq0 0 0] [--t-final 5] [--out DIR]

The nominal arm (plant = model), the paper's disturbance f = [0.2 sin t,
0.2 cos t], q̇(0) = ``--dq0``, and q(0) on the grid. Writes ``sweep.json``
(per controller: max and median convergence time, fraction within T5,
diverged and unconverged cells), ``sweep.npz`` (the grids) and
``sweep_heatmap.png``: convergence time with T5 marked on the colour bar —
the picture of "fixed time, independent of the initial state".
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


def register(sub, common):
    from ftdo_jax.experiments.montecarlo import add_distributed_options, add_study_options

    p = sub.add_parser("sweep", parents=[common], help="convergence time over a grid of q(0)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_study_options(p)
    p.add_argument("--q1", type=float, nargs=3, metavar=("LOW", "HIGH", "N"),
                   default=[-1.0, 1.0, 41], help="grid of q1(0) [rad] (default -1 1 41)")
    p.add_argument("--q2", type=float, nargs=3, metavar=("LOW", "HIGH", "N"),
                   default=[-1.0, 1.0, 41], help="grid of q2(0) [rad] (default -1 1 41)")
    p.add_argument("--dq0", type=float, nargs=2, metavar="DQ", default=[0.0, 0.0],
                   help="initial rates [rad/s] (default 0 0)")
    p.add_argument("--chunk", type=int, default=1024, help="samples per chunk (default 1024)")
    p.add_argument("--block", type=int, help="samples vmapped together per device")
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


def grid_scenarios(q1, q2, dq0, nominal, dtype):
    """A batch of scenarios: q(0) over the grid (row-major, q2 slowest), nominal plant."""
    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.scenarios import Scenario, ScenarioForce

    Q1, Q2 = np.meshgrid(q1, q2)
    n = Q1.size
    rep = lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (n,) + np.shape(x))  # noqa: E731
    force = ScenarioForce(
        sin_amplitude=rep(PAPER_FORCE["sin_amplitude"]), sin_frequency=rep(PAPER_FORCE["sin_frequency"]),
        sin_phase=rep(PAPER_FORCE["sin_phase"]), ms_amplitude=rep(((0.0, 0.0),)),
        ms_frequency=rep(((0.0, 0.0),)), ms_phase=rep(((0.0, 0.0),)), step_value=rep((0.0, 0.0)),
        step_on=rep(0.0), step_off=rep(0.0), terms=("sinusoid",),
    )
    plant = as_arrays(nominal, dtype)
    plant = type(plant)(**{k: rep(v) for k, v in vars(plant).items()})
    return Scenario(
        q0=jnp.asarray(np.stack([Q1.ravel(), Q2.ravel()], axis=1), dtype), dq0=rep(dq0),
        plant=plant, disturbance=force, noise_key=jnp.zeros((n, 2), jnp.uint32),
        noise_q=rep(0.0), noise_dq=rep(0.0), tau_max=rep(jnp.inf),
    )


def run(args) -> int:
    import numpy as np
    from ftdo_jax.experiments.montecarlo import loop_bounds, resolve_controllers, start_distributed
    from tqdm import tqdm

    from ftdo_jax import held_warnings, validate
    from ftdo_jax.metrics import DEFAULT_T_SS
    from ftdo_jax.study import LoopSpec, run_batch

    start_distributed(args)  # before anything touches a device
    # ---- everything is checked before anything runs or is written
    q1, q2 = grid_axis(args.q1, "q1"), grid_axis(args.q2, "q2")
    validate.numbers("dq0", list(args.dq0), shapes=[(2,)], what="two finite numbers")
    out = Path(args.out if args.out is not None else OUT)
    validate.output_dir("out", out, create_parents=args.out is None)
    from ftdo_jax.commands import tables
    from ftdo_jax.config import load_toml

    cfg = load_toml(args.config, tables(args)) if args.config else {}
    validate.unused(cfg, {"simulation": (("q0", "dq0", "save_every"), "the grid sets q(0), "
                                         "--dq0 sets dq(0), only metrics are kept"),
                          "disturbance": (None, "the sweep applies the paper's force"),
                          "scenarios": (None, "the sweep is a grid, not random scenarios"),
                          "montecarlo": (None, "settings of ftdo montecarlo")}, "ftdo sweep")
    t_final = args.t_final if args.t_final is not None else cfg.get("simulation", {}).get(
        "t_final", T_FINAL)
    t_final = validate.number("t_final", t_final, lo=0, lo_open=True)
    cells = q1.size * q2.size
    # the grid's scenarios are built in memory: ~60 numbers per cell
    validate.check_memory("q1/q2", [list(args.q1), list(args.q2)], 3.0 * cells * 60 * 8,
                          f"a grid of {cells:.3g} cells")
    if cells > validate.MAX_SAMPLES:
        from ftdo_jax.errors import ConfigError

        raise ConfigError("q1/q2", [list(args.q1), list(args.q2)],
                          f"{cells:.3g} cells; allowed: at most {validate.MAX_SAMPLES}")
    loops = resolve_controllers(args, {}, float(t_final))
    for s in loops.values():
        if s.arm.n_joints != 2:
            from ftdo_jax.errors import ConfigError

            raise ConfigError("arm", f"{s.arm.n_joints} joints", "ftdo sweep grids q1 and q2: "
                              "allowed: a two-joint arm")
        validate.check_resources(n_steps=s.n_steps, n_samples=cells, n_runs=len(loops),
                                 name="q1/q2", value=[list(args.q1), list(args.q2)])
    if args.chunk is not None:
        validate.integer("chunk", args.chunk, lo=1)
    if args.block is not None:
        validate.check_block(validate.integer("block", args.block, lo=1), 2)
    bounds = loop_bounds(loops)
    t5 = bounds["T5"] if bounds else None
    tol = validate.tol(args.tol if args.tol is not None else 1e-3)
    dtype = np.float64 if args.dtype == "float64" else np.float32
    held_warnings.ready()
    import jax

    writer = jax.process_index() == 0  # process 0 writes everything
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    grids, report, arrays = {}, {"q1": list(args.q1), "q2": list(args.q2), "dq0": args.dq0,
                                 "t_final": float(t_final), "tol": tol, "bounds": bounds,
                                 "controllers": {}}, {"q1": q1, "q2": q2}
    for name, s in loops.items():
        scen = grid_scenarios(q1, q2, args.dq0, s.arm, dtype)
        spec = LoopSpec(controller=name, t_final=s.t_final, dt=s.dt, eps=s.eps, tol=float(tol),
                        t_obs=bounds["T4"] if bounds else 0.0,
                        t_ss=bounds["T5"] if bounds else DEFAULT_T_SS, model_is_plant=True)
        with tqdm(total=q1.size * q2.size, unit="sample", desc=name, file=sys.stderr) as bar:
            r = run_batch(scen, spec, gains=s.gains, model=s.arm, reference=s.reference,
                          chunk=args.chunk, block=args.block, progress=bar.update)
        conv = np.where(r.samples["diverged"], np.inf, r.samples["convergence_time"])
        grid = conv.reshape(q2.size, q1.size)
        grids[name] = grid
        arrays[f"{name}__convergence_time"] = grid
        arrays[f"{name}__peak_torque"] = r.samples["peak_torque"].reshape(grid.shape)
        fin = np.isfinite(grid)
        report["controllers"][name] = {
            "max_convergence_time": float(grid[fin].max()) if fin.any() else None,
            "median_convergence_time": float(np.median(grid[fin])) if fin.any() else None,
            "n_not_converged": int((~fin).sum()), "n_diverged": int(r.samples["diverged"].sum()),
            "fraction_within_T5": float(np.mean(grid <= t5)) if t5 is not None else None,
            "wall_s": round(r.wall_s, 2),
        }
    if not writer:
        print(f"process {jax.process_index()} of {jax.process_count()}: done "
              f"(process 0 writes {out})")
        return 0
    from ftdo_jax.experiments.study_plots import heatmap_figure

    report["plot"] = Path(heatmap_figure(q1, q2, grids, out / "sweep_heatmap.png", t5=t5,
                                         t_final=float(t_final),
                                         title=f"Convergence time over q(0), q̇(0) = {args.dq0}")
                          ).name
    (out / "sweep.json").write_text(validate.dumps(report, indent=2))
    np.savez(out / "sweep.npz", **arrays)
    for name, c in report["controllers"].items():
        mx = c["max_convergence_time"]
        print(f"{name:<12} max conv. time {mx if mx is None else round(mx, 4)} s"
              + (f" (T5 = {t5:.4g} s), within T5 {100 * c['fraction_within_T5']:.1f} %" if t5 else "")
              + f", not converged {c['n_not_converged']}, diverged {c['n_diverged']}")
    print(f"wrote {out}/sweep.json, sweep.npz, {report['plot']}")
    return 0
