"""``ftdo bench``: closed-loop throughput of JAX against NumPy and SciPy, in one run.

The B-FTTC + FTDO loop on the paper's case (RK4, dt = 1 ms, eps = 1e-4), timed as

* JAX, :func:`ftdo_jax.batch.batch_rollout` (the one closed loop, struct of
  arrays) on one device (``jax``), float64 and float32;
* the study engine (:func:`ftdo_jax.study.run_study`, every device): the
  default scenario families with model error (``study``), without
  (``study_nominal``), a three-link planar arm (``planar3``), and the default
  families under the sampled controller of docs/sampled.md (``study_sampled``:
  1 ms tick, one tick of delay, 2^16 encoder counts, difference velocity,
  50 N m limit), with CPU time per sample-step with and without compilation;
* one step of the default tuner (``tune_step``: the objective's gradient in
  the tuner's default mode, forward, and an Adam update; ``tune_step_reverse``:
  the same in reverse mode) against the forward objective, compiled as the
  tuner compiles them, and the forward objective and step compiled without the
  tuner's per-program XLA options (``tune_forward_plain``,
  ``tune_step_plain``);
* diffrax (``diffrax``, ``diffrax_grad``): the same vector field through
  ``diffrax.diffeqsolve`` with a fixed-step classical RK4 tableau, vmapped,
  and its gradient with ``RecursiveCheckpointAdjoint``, beside
  ``batch_rollout`` on the same batch, when diffrax is installed;
* JAX, ``vmap`` of :func:`ftdo_jax.simulate` (``jax_vmap``: the straightforward
  version that records every sample), for reference;
* the gradient of a tracking cost (mean ∫‖e1‖² dt) with respect to the gains,
  with and without ``jax.checkpoint``, as a multiple of the forward rollout;
* NumPy, RK4 vectorised over the batch, and SciPy ``solve_ivp`` (RK45,
  rtol 1e-6), one rollout at a time (:mod:`experiments.baselines_numpy`);
* the same nominal loop written by hand: in C, struct of arrays, vectorised by
  the compiler with vector math (``c_ref``, :mod:`experiments.c_ref`: compiled
  with the system C compiler, skipped without one), and a Numba kernel over
  the batch (``numba``, :mod:`experiments.numba_ref`: skipped without numba).

Throughput is closed-loop RK4 steps per second: batch × steps / wall time,
the median of several repeats after a warm-up call, with compile time apart.
For SciPy's adaptive steps the number of 1 ms steps of the same horizon is
counted. Baselines run shorter horizons (and SciPy fewer samples) when they
would take too long. A final check confirms that all implementations agree on
the final state.
"""

from __future__ import annotations

import functools
import itertools
import json
import os
import platform
import statistics
import sys
import time
from unittest import mock

import numpy as np

# ----------------------------------------------------------------- settings

DT = 1e-3
EPS = 1e-4
BATCHES = (1, 64, 1024, 4096)
SEED = 0
#: horizon [s] per batch, for the JAX rollouts (quick, full)
JAX_HORIZON = {"quick": {1: 2.0, 64: 1.0, 1024: 0.5, 4096: 0.25},
               "full": {1: 10.0, 64: 5.0, 1024: 2.0, 4096: 2.0}}
REPEATS = {"quick": 3, "full": 7}
#: study rows: (batch, horizon [s])
STUDY = {"quick": (4096, 0.5), "full": (4096, 10.0)}
PLANAR3 = STUDY  # the same batch and horizon as the two-link study it is compared with
UR5 = STUDY  # likewise
#: the ``study_sampled`` row's controller (``ftdo_jax.sampled.ControlConfig`` keywords)
SAMPLED_CONTROL = {"period": 1e-3, "delay_ticks": 1, "encoder_counts": 2**16,
                   "velocity": "difference", "torque_limit": 50.0}
#: diffrax against batch_rollout: (batch, horizon [s])
DIFFRAX = {"quick": (1024, 0.2), "full": (4096, 1.0)}
#: vmap(simulate), recording every sample: (batch, horizon)
VMAP = {"quick": (4096, 0.1), "full": (4096, 0.5)}
#: gradient of the tracking cost: (batch, horizon)
GRAD = {"quick": (64, 0.5), "full": (64, 2.0)}
#: One ``simulate`` and its reverse-mode gradient: horizon [s].
SIM_GRAD = {"quick": 2.0, "full": 10.0}
#: NumPy RK4 horizon [s] per batch; SciPy (samples, horizon)
NUMPY_HORIZON = {"quick": {1: 0.05, 64: 0.05, 1024: 0.02, 4096: 0.01},
                 "full": {1: 0.5, 64: 0.5, 1024: 0.2, 4096: 0.1}}
SCIPY = {"quick": (1, 0.2), "full": (4, 1.0)}
#: the hand-written references (``c_ref``, ``numba``): (batch, horizon [s])
NATIVE = {"quick": (4096, 0.5), "full": (4096, 2.0)}
SCIPY_RTOL, SCIPY_ATOL = 1e-6, 1e-9
#: Rounds (at least) of the side-by-side timing of a gradient and its forward
#: program, whose per-round ratios give ``cost_vs_forward``.
RATIO_REPEATS = 5
#: agreement check: samples, horizon [s], tolerance on the final (q, q̇, Γ)
AGREE = {"quick": (2, 0.3), "full": (8, 2.0)}
AGREE_TOL = 1e-6


# ----------------------------------------------------------------- helpers


def initial_states(batch: int, seed: int = SEED) -> np.ndarray:
    """(batch, 2) initial angles: 0.2 rad plus N(0, 0.1²) per joint (dq0 = 0)."""
    rng = np.random.default_rng(seed)
    return 0.2 + 0.1 * rng.standard_normal((batch, 2))


def set_dtype(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def time_calls(fn, repeats: int):
    """(first-call seconds, median of ``repeats`` later calls, all of them, median
    process CPU seconds of those calls, all threads): :func:`time_side_by_side`
    of one program."""
    t = time_side_by_side({"fn": fn}, repeats)["fn"]
    return t["first"], t["wall"], t["walls"], t["cpu"]


def rotation(names: list, r: int) -> list:
    """``names`` in the order of round ``r`` of alternating timings: starting at
    the r-th (cyclically), so that over the rounds none always runs first."""
    k = r % len(names)
    return names[k:] + names[:k]


def time_side_by_side(fns: dict, repeats: int) -> dict:
    """Time several programs in alternating rounds: each is called once (the
    first call: compile included), then ``repeats`` rounds call every one of
    them once, in an order that rotates from round to round, so that each round
    sees the machine in the same state for all of them.

    Returns ``{name: {"first": s, "wall": median s, "walls": [...], "cpu":
    median CPU s, "cpus": [...]}}``. :func:`paired_ratio` turns two entries
    into the median of their per-round ratios."""
    import jax

    out = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out[name] = {"first": time.perf_counter() - t0, "walls": [], "cpus": []}
    names = list(fns)
    for r in range(repeats):
        for name in rotation(names, r):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fns[name]())
            out[name]["walls"].append(time.perf_counter() - t0)
            out[name]["cpus"].append(time.process_time() - c0)
    for v in out.values():
        v["wall"], v["cpu"] = statistics.median(v["walls"]), statistics.median(v["cpus"])
    return out


def paired_ratio(times: dict, num: str, den: str, key: str = "walls") -> float:
    """Median over the rounds of :func:`time_side_by_side` of ``num``'s time
    over ``den``'s in the same round (``key`` "walls" or "cpus")."""
    return statistics.median(a / b for a, b in zip(times[num][key], times[den][key], strict=True))


def machine_info() -> dict:
    import jax
    import scipy

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {
        "cores": os.cpu_count(), "cpu": cpu, "platform": platform.platform(),
        "python": platform.python_version(), "jax": jax.__version__,
        "jaxlib": getattr(__import__("jaxlib"), "__version__", "?"), "numpy": np.__version__,
        "scipy": scipy.__version__, "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()], "n_devices": jax.device_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _record(impl, dtype, batch, n_steps, wall, cpu=None, **extra) -> dict:
    """One result; ``cpu_ns_per_step`` is process CPU time per sample-step (all
    threads), which other processes on a shared machine disturb far less than
    the wall time."""
    rec = {"impl": impl, "dtype": dtype, "batch": batch, "steps": n_steps,
           "t_final": n_steps * DT, "wall_s": wall, "steps_per_s": batch * n_steps / wall}
    if cpu is not None:
        rec["cpu_ns_per_step"] = cpu / (batch * n_steps) * 1e9
    rec.update(extra)
    return rec


# ----------------------------------------------------------------- JAX


def bench_jax(dtype: str, batch: int, t_final: float, repeats: int) -> dict:
    """Forward rollouts of :func:`ftdo_jax.batch.batch_rollout` on one device."""
    import jax.numpy as jnp

    from ftdo_jax.batch import batch_rollout

    set_dtype(dtype)
    q0 = jnp.asarray(initial_states(batch), dtype=jnp.dtype(dtype))
    n_steps = int(round(t_final / DT))

    def call():
        return batch_rollout(q0=q0, t_final=t_final, dt=DT, eps=EPS).q

    first, wall, walls, cpu = time_calls(call, repeats)
    res = batch_rollout(q0=q0, t_final=t_final, dt=DT, eps=EPS)
    return _record("jax", dtype, batch, n_steps, wall, cpu, compile_s=max(first - wall, 0.0),
                   repeats=walls, n_devices=1, diverged=int(np.sum(np.asarray(res.diverged))))


def bench_study(impl: str, batch: int, t_final: float, *, families=None, arm=None,
                control=None) -> dict:
    """The study engine (``ftdo montecarlo``'s) on ``batch`` random scenarios over
    every device: the first call (compile included) and a second one.
    ``control``: ``ControlConfig`` keywords of a sampled controller."""
    import dataclasses

    import jax

    from ftdo_jax.gains import Gains
    from ftdo_jax.sampled import ControlConfig
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec, StudySpec, run_study

    set_dtype("float64")
    cfg = ScenarioConfig() if families is None else dataclasses.replace(
        ScenarioConfig(), families=tuple(families))
    n_joints = 2 if arm is None else arm.n_joints
    loop = LoopSpec(t_final=t_final, dt=DT, eps=EPS,
                    control=None if control is None else ControlConfig(**control))
    spec = StudySpec(loop=loop, scenarios=cfg, n=batch,
                     seed=SEED, chunk=batch, model=arm,
                     gains=None if arm is None else Gains().for_joints(n_joints))
    n_steps = int(round(t_final / DT))
    times = []
    for _ in range(2):
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_study(spec)
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    (w1, c1), (w2, c2) = times
    steps = batch * n_steps
    return _record(impl, "float64", batch, n_steps, w2, c2, compile_s=max(w1 - w2, 0.0),
                   cpu_ns_per_step_with_compile=c1 / steps * 1e9, wall_s_with_compile=w1,
                   n_devices=jax.device_count(), families=list(cfg.families),
                   n_joints=n_joints, diverged=int(np.sum(res.samples["diverged"])),
                   **({} if control is None else {"control": dict(control)}))


def bench_tune_step(repeats: int, reverse: bool = True, options: bool = True) -> list[dict]:
    """One step of the default tuner (value and gradient of the objective on its
    training batch in the tuner's parameters, then an Adam update) against the
    forward objective, timed side by side (:func:`time_side_by_side`):
    ``tune_step`` in the default gradient mode (forward), and with ``reverse``
    ``tune_step_reverse`` in reverse mode with the default checkpointing, all
    compiled as the tuner compiles them (with
    :data:`ftdo_jax.runtime.TUNER_COMPILER_OPTIONS`). With ``options``,
    ``tune_forward_plain`` and ``tune_step_plain`` are the forward
    objective and the default step compiled without those options."""
    import jax
    import optax
    from ftdo_jax.tune.cli import DEFAULTS
    from ftdo_jax.tune.objective import ObjectiveConfig, breakdown
    from ftdo_jax.tune.optimise import aot_compile, value_and_grad
    from ftdo_jax.tune.params import decode, encode, make_parametrisation

    from ftdo_jax import Gains
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios

    set_dtype("float64")
    obj = {k: v for k, v in DEFAULTS["objective"].items()
           if k in {f.name for f in __import__("dataclasses").fields(ObjectiveConfig)}}
    cfg = ObjectiveConfig(**obj)
    t = DEFAULTS["tune"]
    b = int(t["train_size"])
    scen = draw_scenarios(jax.random.PRNGKey(SEED), b, ScenarioConfig())
    param = make_parametrisation(bool(t["tune_exponents"]), t["alpha1_range"], t["beta1_range"])
    base = as_arrays(Gains(), jax.numpy.float64)
    theta = encode(Gains(), param)
    opt = optax.adam(1e-2)
    state = opt.init(theta)

    def loss(th):
        bd = breakdown(decode(th, base, param), scen, cfg)
        return bd.objective, bd

    def make_step(mode):
        @jax.jit
        def step(th, st):
            (value, _), grads = value_and_grad(loss, mode)(th)
            upd, st = opt.update(grads, st, th)
            return optax.apply_updates(th, upd), st, value
        return step

    # compiled as the tuner compiles its programs (aot_compile: its per-program
    # XLA options); the *_plain pair is the same forward and step without them
    modes = {"tune_step": t["gradient_mode"], **({"tune_step_reverse": "reverse"} if reverse else {})}
    fwd = jax.jit(lambda th: loss(th)[0])
    fwd_c, compile_s = aot_compile(fwd, theta)
    fns, forward_of, compile_s = {"tune_forward": lambda: fwd_c(theta)}, {}, {"tune_forward": compile_s}
    for impl, mode in modes.items():
        step, compile_s[impl] = aot_compile(make_step(mode), theta, state)
        fns[impl], forward_of[impl] = (lambda step=step: step(theta, state)[2]), "tune_forward"
    if options:
        def plain(fn, *args):
            t0 = time.perf_counter()
            return fn.lower(*args).compile(), time.perf_counter() - t0

        fwd_plain, compile_s["tune_forward_plain"] = plain(fwd, theta)
        step_plain, compile_s["tune_step_plain"] = plain(make_step(t["gradient_mode"]),
                                                             theta, state)
        fns["tune_forward_plain"] = lambda: fwd_plain(theta)
        fns["tune_step_plain"] = lambda: step_plain(theta, state)[2]
        forward_of["tune_step_plain"] = "tune_forward_plain"
        modes["tune_step_plain"] = t["gradient_mode"]
    times = time_side_by_side(fns, max(repeats, RATIO_REPEATS))
    n = cfg.n_steps
    rows = []
    for impl, tm in times.items():
        extra = {} if impl not in forward_of else dict(
            cost_vs_forward=paired_ratio(times, impl, forward_of[impl]),
            cpu_vs_forward=paired_ratio(times, impl, forward_of[impl], "cpus"),
            gradient_mode=modes[impl],
            checkpoint_chunk=cfg.chunk if modes[impl] == "reverse" else 0)
        rows.append(_record(impl, "float64", b, n, tm["wall"], tm["cpu"],
                            compile_s=compile_s[impl], repeats=tm["walls"], **extra))
    return rows


def diffrax_rk4():
    """Classical RK4 as a diffrax explicit Runge–Kutta solver class."""
    import diffrax

    tb = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]), b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])))

    class RK4(diffrax.AbstractERK):
        tableau = tb  # class attributes, not fields (as diffrax's own tableaus)
        interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    return RK4


def bench_diffrax(batch: int, t_final: float, repeats: int) -> list[dict]:
    """The closed loop through ``diffrax.diffeqsolve`` (fixed-step RK4, vmapped),
    forward and gradient of the mean final ‖e1‖², beside ``batch_rollout``."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.batch import make_batch_rollout
    from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.disturbance import SinusoidForce
    from ftdo_jax.reference import SinusoidReference

    try:
        import diffrax
    except ImportError:
        return []
    set_dtype("float64")
    ctrl = get_controller("bfttc_ftdo")
    n_steps = int(round(t_final / DT))
    arm, gains = as_arrays(TwoLinkArm(), jnp.float64), as_arrays(Gains(), jnp.float64)
    ref, dist = as_arrays(SinusoidReference(), jnp.float64), as_arrays(SinusoidForce(), jnp.float64)
    q0 = jnp.asarray(initial_states(batch))
    dq0 = jnp.zeros_like(q0)
    f = make_vector_field(ctrl, EPS, model_is_plant=True)
    term = diffrax.ODETerm(lambda t, y, args: f(t, y, args)[0])
    solver = diffrax_rk4()()

    def solve_one(g, q, adjoint):
        args = LoopArgs(arm, arm, g, ref, dist)
        y0 = LoopState(q, jnp.zeros_like(q), ctrl.init(g, q, jnp.zeros_like(q)))
        sol = diffrax.diffeqsolve(term, solver, 0.0, n_steps * DT, DT, y0, args,
                                  saveat=diffrax.SaveAt(t1=True), max_steps=n_steps + 1,
                                  stepsize_controller=diffrax.ConstantStepSize(), adjoint=adjoint,
                                  throw=False)
        return jax.tree_util.tree_map(lambda x: x[-1], sol.ys)

    def dfx_cost(g):
        y = jax.vmap(lambda q: solve_one(g, q, diffrax.RecursiveCheckpointAdjoint()))(q0)
        return jnp.mean(jnp.sum((y.q - ref(n_steps * DT)) ** 2, axis=-1))

    run = make_batch_rollout("bfttc_ftdo", EPS, dt=DT, n_steps=n_steps, model_is_plant=True,
                             checkpoint=True)

    def soa_cost(g):
        y = run(arm, arm, g, ref, dist, q0, dq0)
        return jnp.mean(jnp.sum((y.q - ref(n_steps * DT)) ** 2, axis=-1))

    jitted = {"diffrax": jax.jit(dfx_cost), "jax_batch": jax.jit(soa_cost),
              "diffrax_grad": jax.jit(jax.grad(dfx_cost)),
              "jax_batch_grad": jax.jit(jax.grad(soa_cost))}
    fns = {impl: lambda f=f: f(gains) for impl, f in jitted.items()}
    times = time_side_by_side(fns, max(repeats, RATIO_REPEATS))
    out = []
    for impl, tm in times.items():
        extra = {"cost_vs_forward": paired_ratio(times, impl, impl[:-5])} \
            if impl.endswith("_grad") else {}
        out.append(_record(impl, "float64", batch, n_steps, tm["wall"], tm["cpu"],
                           compile_s=max(tm["first"] - tm["wall"], 0.0), n_devices=1,
                           repeats=tm["walls"],
                           note="diffrax RK4 tableau, ConstantStepSize, vmapped"
                           if impl.startswith("diffrax") else "batch_rollout, checkpointed",
                           **extra))
    return out


def bench_jax_vmap(batch: int, t_final: float, repeats: int) -> dict:
    """``vmap`` of :func:`simulate`: the straightforward version, every sample recorded."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm, simulate

    set_dtype("float64")
    q0 = jnp.asarray(initial_states(batch))
    run = jax.jit(jax.vmap(lambda q: simulate(TwoLinkArm(), Gains(), q, t_final=t_final, dt=DT,
                                              eps=EPS, check_dt=False).q))
    first, wall, walls, cpu = time_calls(lambda: run(q0), repeats)
    return _record("jax_vmap", "float64", batch, int(round(t_final / DT)), wall, cpu,
                   compile_s=max(first - wall, 0.0), repeats=walls, n_devices=1)


def bench_gradient(batch: int, t_final: float, repeats: int) -> list[dict]:
    """d(mean ∫‖e1‖² dt)/d(gains): wall time as a multiple of the forward rollout,
    with and without ``jax.checkpoint``; XLA's temp-buffer size of each program."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.batch import make_batch_rollout
    from ftdo_jax.disturbance import SinusoidForce
    from ftdo_jax.reference import SinusoidReference

    set_dtype("float64")
    n_steps = int(round(t_final / DT))
    arm = as_arrays(TwoLinkArm(), jnp.float64)
    gains = as_arrays(Gains(), jnp.float64)
    ref, dist = as_arrays(SinusoidReference(), jnp.float64), as_arrays(SinusoidForce(), jnp.float64)
    q0 = jnp.asarray(initial_states(batch))
    dq0 = jnp.zeros_like(q0)

    def cost_fn(checkpoint):
        run = make_batch_rollout("bfttc_ftdo", EPS, dt=DT, n_steps=n_steps, model_is_plant=True,
                                 checkpoint=checkpoint)
        return lambda g: jnp.mean(run(arm, arm, g, ref, dist, q0, dq0).ise)

    def temp_mib(jitted):
        mem = jitted.lower(gains).compile().memory_analysis()
        return None if mem is None else mem.temp_size_in_bytes / 2**20

    jitted = {"jax_forward_cost": jax.jit(cost_fn(False)),
              "jax_grad": jax.jit(jax.grad(cost_fn(False))),
              "jax_grad_checkpoint": jax.jit(jax.grad(cost_fn(True)))}
    times = time_side_by_side({k: lambda f=f: f(gains) for k, f in jitted.items()},
                              max(repeats, RATIO_REPEATS))
    out = []
    for impl, tm in times.items():
        f = jitted[impl]
        if impl == "jax_forward_cost":
            extra = {"cost": float(f(gains))}
        else:
            leaves = jax.tree_util.tree_leaves(f(gains))
            extra = {"cost_vs_forward": paired_ratio(times, impl, "jax_forward_cost"),
                     "finite": all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)}
        out.append(_record(impl, "float64", batch, n_steps, tm["wall"], tm["cpu"],
                           compile_s=max(tm["first"] - tm["wall"], 0), temp_mib=temp_mib(f),
                           repeats=tm["walls"], **extra))
    return out


def bench_simulate_gradient(t_final: float, repeats: int) -> list[dict]:
    """Reverse-mode gradient of ∫‖e1‖² dt through one ``simulate`` (paper case,
    q0 = (0.2, 0.2), with respect to every gain) against the forward cost:
    ``simulate_grad`` with each RK4 step ``jax.checkpoint``-ed (the default of
    :func:`ftdo_jax.integrate.rollout`), ``simulate_grad_stored`` storing every
    stage's intermediates (``checkpoint=False``); XLA's temp-buffer size of each."""
    import functools
    import importlib
    from unittest import mock

    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.integrate import rollout

    sim = importlib.import_module("ftdo_jax.simulate")  # the module (ftdo_jax.simulate is the function)
    set_dtype("float64")
    gains = as_arrays(Gains(), jnp.float64)
    q0 = jnp.array([0.2, 0.2])

    def cost(g):
        tr = sim.simulate(TwoLinkArm(), g, q0, t_final=t_final, eps=EPS, save_every=10)
        return jnp.sum((tr.q - tr.q_ref)[:-1] ** 2) * (tr.t[1] - tr.t[0])

    n_steps = int(round(t_final / DT))
    t0 = time.perf_counter()
    compiled = {"simulate_forward": jax.jit(cost).lower(gains).compile()}
    compile_s = {"simulate_forward": time.perf_counter() - t0}
    for impl, ck in (("simulate_grad", True), ("simulate_grad_stored", False)):
        jax.clear_caches()  # simulate's jitted rollout is traced again, with this rollout
        t0 = time.perf_counter()
        with mock.patch.object(sim, "rollout", functools.partial(rollout, checkpoint=ck)):
            compiled[impl] = jax.jit(jax.grad(cost)).lower(gains).compile()
        compile_s[impl] = time.perf_counter() - t0
    times = time_side_by_side({k: lambda c=c: c(gains) for k, c in compiled.items()},
                              max(repeats, RATIO_REPEATS))
    out = []
    for impl, tm in times.items():
        extra = {}
        if impl != "simulate_forward":
            mem = compiled[impl].memory_analysis()
            extra = {"cost_vs_forward": paired_ratio(times, impl, "simulate_forward"),
                     "temp_mib": None if mem is None else mem.temp_size_in_bytes / 2**20}
        out.append(_record(impl, "float64", 1, n_steps, tm["wall"], tm["cpu"],
                           compile_s=compile_s[impl], repeats=tm["walls"], **extra))
    return out


# ----------------------------------------------------------------- baselines


def bench_numpy(batch: int, t_final: float, repeats: int) -> dict:
    from ftdo_jax.experiments.baselines_numpy import PaperCase, rollout_numpy

    case = PaperCase(eps=EPS)
    q0 = initial_states(batch)
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        rollout_numpy(case, q0, t_final=t_final, dt=DT)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return _record("numpy", "float64", batch, int(round(t_final / DT)), statistics.median(walls),
                   statistics.median(cpus), repeats=walls)


def bench_scipy(n_samples: int, t_final: float) -> dict:
    from ftdo_jax.experiments.baselines_numpy import PaperCase, rollout_scipy

    case = PaperCase(eps=EPS)
    t0, c0 = time.perf_counter(), time.process_time()
    _, nfev = rollout_scipy(case, initial_states(n_samples), t_final=t_final, rtol=SCIPY_RTOL,
                            atol=SCIPY_ATOL)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return _record("scipy", "float64", n_samples, int(round(t_final / DT)), wall, cpu, nfev=nfev,
                   method="RK45", rtol=SCIPY_RTOL, atol=SCIPY_ATOL,
                   note="one rollout at a time; steps = 1 ms steps of the same horizon")


def native_rollouts(log=None) -> dict:
    """The hand-written references that can run here, ``{impl: rollout}`` (``c_ref``:
    :mod:`experiments.c_ref`, ``numba``: :mod:`experiments.numba_ref`); each
    missing one is logged with the reason (no C compiler, the compilation
    failed, numba not installed)."""
    from ftdo_jax.experiments import c_ref, numba_ref

    out = {}
    for impl, mod in (("c_ref", c_ref), ("numba", numba_ref)):
        why = mod.unavailable()
        if why is None:
            out[impl] = mod.rollout
        elif log is not None:
            log(f"  {impl}: skipped ({why})")
    return out


def bench_native(impl: str, rollout, batch: int, t_final: float, repeats: int) -> dict:
    """A hand-written reference (:func:`native_rollouts`): a first call (Numba
    compiles there), then the median of ``repeats`` calls."""
    from ftdo_jax.experiments.baselines_numpy import PaperCase

    case = PaperCase(eps=EPS)
    q0 = initial_states(batch)
    first, wall, walls, cpu = time_calls(lambda: rollout(case, q0, t_final=t_final, dt=DT),
                                         repeats)
    extra = {}
    if impl == "c_ref":
        from ftdo_jax.experiments import c_ref

        k, _ = c_ref.kernel()
        extra = {"compiler": k.compiler, "flags": list(k.flags), "compile_s": k.compile_s}
    else:
        import numba

        extra = {"compile_s": max(first - wall, 0.0), "threads": numba.get_num_threads()}
    return _record(impl, "float64", batch, int(round(t_final / DT)), wall, cpu, repeats=walls,
                   **extra)


# ----------------------------------------------------------------- agreement


def check_agreement(n_samples: int = 4, t_final: float = 0.5, tol: float = AGREE_TOL) -> dict:
    """Final (q, q̇, Γ) of every implementation against ``simulate`` (float64).

    Checked to ``tol`` (max abs difference): the batched rollout (float64), NumPy
    RK4, SciPy RK45 at rtol 1e-9, and the hand-written C and Numba references
    where they run (:func:`native_rollouts`). Reported only: SciPy at the benchmark's
    rtol 1e-6 (its own error is of that order) and the batched rollout in float32.
    """
    import jax
    import jax.numpy as jnp
    from ftdo_jax.experiments.baselines_numpy import PaperCase, rollout_numpy, rollout_scipy

    from ftdo_jax import Gains, TwoLinkArm, simulate
    from ftdo_jax.batch import batch_rollout

    set_dtype("float64")
    q0 = initial_states(n_samples)
    trajs = [simulate(TwoLinkArm(), Gains(), q, t_final=t_final, dt=DT, eps=EPS) for q in q0]
    ref = np.concatenate([np.stack([np.asarray(x[-1]) for x in (tr.q, tr.dq, tr.ctrl_state)], 0)
                          for tr in trajs], axis=1)  # (3, B*2): q, dq, Γ

    def flat(y):
        return np.stack([np.asarray(a, float).reshape(-1) for a in y], 0)

    case = PaperCase(eps=EPS)
    fast = batch_rollout(q0=jnp.asarray(q0), t_final=t_final, dt=DT, eps=EPS)
    results = {
        "jax_batch_float64": flat((fast.q, fast.dq, fast.ctrl)),
        "numpy": flat(rollout_numpy(case, q0, t_final=t_final, dt=DT)),
        "scipy_rtol1e-9": flat(rollout_scipy(case, q0, t_final=t_final, rtol=1e-9, atol=1e-12)[0]),
        "scipy_rtol1e-6": flat(rollout_scipy(case, q0, t_final=t_final, rtol=SCIPY_RTOL,
                                             atol=SCIPY_ATOL)[0]),
    }
    set_dtype("float32")
    f32 = batch_rollout(q0=jnp.asarray(q0, jnp.float32), t_final=t_final, dt=DT, eps=EPS)
    results["jax_batch_float32"] = flat((f32.q, f32.dq, f32.ctrl))
    set_dtype("float64")
    native = native_rollouts()
    for impl, rollout in native.items():
        results[impl] = flat(rollout(case, q0, t_final=t_final, dt=DT))
    checked = ("jax_batch_float64", "numpy", "scipy_rtol1e-9", *native)
    dev = {k: float(np.max(np.abs(v - ref))) for k, v in results.items()}
    return {"reference": "simulate (float64)", "n_samples": n_samples, "t_final": t_final,
            "tol": tol, "max_abs_diff": dev, "checked": list(checked),
            "ok": all(dev[k] <= tol for k in checked), "jax_version": jax.__version__}


# ----------------------------------------------------------------- diagnostics


def transcendental_costs(n: int = 8192, reps: int = 500) -> dict:
    """CPU ns per element of float64 exp, log, sin, tanh: XLA (inside a jitted
    ``lax.scan``, as in the rollout) and NumPy (one call per repeat)."""
    import jax
    import jax.numpy as jnp

    set_dtype("float64")
    ops = {"exp": (jnp.exp, np.exp), "log": (jnp.log, np.log), "sin": (jnp.sin, np.sin),
           "tanh": (jnp.tanh, np.tanh)}
    x = np.linspace(0.1, 0.9, n)
    out = {}
    for name, (jop, nop) in ops.items():
        f = jax.jit(lambda v, jop=jop: jax.lax.scan(
            lambda c, _: (0.5 * jop(c) + 0.3, None), v, None, length=reps)[0])
        jax.block_until_ready(f(x))
        c0 = time.process_time()
        jax.block_until_ready(f(x))
        xla = (time.process_time() - c0) / (n * reps) * 1e9
        c0 = time.process_time()
        for _ in range(reps):
            nop(x)
        out[name] = {"xla_ns": xla, "numpy_ns": (time.process_time() - c0) / (n * reps) * 1e9}
    return out


def hlo_op_counts(batch: int = 4096) -> dict:
    """Elementwise ops on (batch,) arrays in the compiled batched rollout (the first
    RK4 stage and the scanned body of stages 2-4), and the transcendentals among them."""
    import re
    from collections import Counter

    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.batch import make_batch_rollout
    from ftdo_jax.disturbance import SinusoidForce
    from ftdo_jax.reference import SinusoidReference

    set_dtype("float64")
    run = jax.jit(make_batch_rollout("bfttc_ftdo", EPS, dt=DT, n_steps=10, model_is_plant=True))
    args = [as_arrays(x, jnp.float64) for x in
            (TwoLinkArm(), TwoLinkArm(), Gains(), SinusoidReference(), SinusoidForce())]
    q0 = jnp.full((batch, 2), 0.2)
    txt = run.lower(*args, q0, jnp.zeros_like(q0)).compile().as_text()
    ops = Counter(re.findall(rf"= f64\[{batch}\]\{{0\}} ([a-z][\w-]*)\(", txt))
    skip = {"parameter", "broadcast", "bitcast", "constant"}
    trans = ("exponential", "log", "sine", "cosine", "tanh", "divide")
    jaxpr = jax.make_jaxpr(run)(*args, q0, jnp.zeros_like(q0)).jaxpr
    return {"elementwise_ops": sum(v for k, v in ops.items() if k not in skip),
            "fusions": txt.count(" fusion("), **{k: ops.get(k, 0) for k in trans},
            "ftdo_log_calls": primitive_count(jaxpr, "ftdo_log"),
            "xla_log_calls": primitive_count(jaxpr, "log"),
            "note": "static counts in the compiled program: the vector field of the first "
                    "RK4 stage, the scanned body of stages 2-4, and the work outside them; "
                    "ftdo_log_calls, xla_log_calls: ftdo_jax.logarithm's primitive and XLA's log "
                    "in the traced program"}


def primitive_count(jaxpr, name: str) -> int:
    """Equations of primitive ``name`` in ``jaxpr`` and every sub-jaxpr it calls."""
    from jax.extend.core import ClosedJaxpr, Jaxpr

    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == name
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                if isinstance(sub, ClosedJaxpr):
                    n += primitive_count(sub.jaxpr, name)
                elif isinstance(sub, Jaxpr):
                    n += primitive_count(sub, name)
    return n


def alternating_cpu_ns(fns: dict, args: tuple, steps: int, repeats: int) -> dict:
    """``repeats`` rounds, each calling every ``fns[name](*args)`` once in turn: the
    process's CPU nanoseconds per sample-step (``steps`` of them per call) of
    each call, by name. Alternating spreads the machine's drift over every
    program alike."""
    import jax

    out = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            c0 = time.process_time()
            jax.block_until_ready(fn(*args))
            out[name].append((time.process_time() - c0) / steps * 1e9)
    return out


def rk4_with_layout(compact: bool):
    """:func:`ftdo_jax.integrate.rk4_step` in the layout ``compact``, whatever
    layout its caller asks for (``integrate.rollout`` passes its own)."""
    from ftdo_jax.integrate import rk4_step

    def step(*args, **kw):
        return rk4_step(*args, **{**kw, "compact": compact})

    return step


def rk4_layout_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 5) -> dict:
    """The two layouts of :func:`ftdo_jax.integrate.rk4_step` side by side, in one
    process, float64: ``peeled`` (the first stage outside the stage scan, the
    batched engines' default) and ``compact`` (all four stages in the scan, as
    ``simulate`` runs).

    * ``rollout_compile_cpu_s``: compile CPU seconds of a 1 s rollout of the
      paper's closed loop (``integrate.rollout`` with ``include_final``, as
      ``simulate`` compiles it), per layout;
    * per scenario set (``default``: the default families; ``nominal``:
      sinusoid and initial state, no model error), per layout: the compile
      CPU seconds of the study's block program (``ftdo montecarlo``'s, on one
      device) and its CPU ns per sample-step on ``batch`` samples over
      ``t_final``, the median of ``repeats`` runs that alternate between the
      programs (:func:`_block_costs`).
    """

    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm, integrate
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.disturbance import as_disturbance
    from ftdo_jax.integrate import rollout, trajectory_recorder
    from ftdo_jax.reference import as_reference
    from ftdo_jax.study import DrawSource, make_block_fn

    set_dtype("float64")
    jax.config.update("jax_enable_compilation_cache", False)  # compile, never load
    f64 = jnp.float64
    ctrl = get_controller("bfttc_ftdo")
    arm, gains = as_arrays(TwoLinkArm(), f64), as_arrays(Gains(), f64)
    ref, dist = as_arrays(as_reference(None), f64), as_arrays(as_disturbance(None), f64)
    q0 = jnp.array([0.2, 0.2])
    y0 = LoopState(q0, jnp.zeros(2), ctrl.init(gains, q0, jnp.zeros(2)))
    layouts = (("peeled", False), ("compact", True))
    rollout_compile = {}
    for name, compact in layouts:
        one = jax.jit(lambda a, g, r, d, y, compact=compact: rollout(
            make_vector_field(ctrl, EPS), y, LoopArgs(a, a, g, r, d), dt=DT, n_steps=1000,
            recorder=trajectory_recorder(), include_final=True, compact=compact))
        lowered = one.lower(arm, gains, ref, dist, y0)
        c0 = time.process_time()
        lowered.compile()
        rollout_compile[name] = time.process_time() - c0
    block_compile = {}

    def compile_variants(spec, cfg, args):
        out = {}
        for name, compact in layouts:
            # the block program is traced with this layout
            with mock.patch.object(integrate, "rk4_step", rk4_with_layout(compact)):
                lowered = make_block_fn(DrawSource(cfg), spec, cached=False).lower(*args)
            c0 = time.process_time()
            out[name] = lowered.compile()
            block_compile[spec.model_is_plant, name] = time.process_time() - c0
        return out

    costs = _block_costs(batch, t_final, repeats, compile_variants)[2]
    for fam in ("default", "nominal"):
        for name, _ in layouts:
            costs[fam][name]["compile_cpu_s"] = block_compile[fam == "nominal", name]
    return {"rollout_compile_cpu_s": rollout_compile, **costs}


def format_layout_costs(costs: dict) -> str:
    """One line per layout of :func:`rk4_layout_costs`."""
    def study(fam, k):
        r = costs[fam][k]
        return (f"{fam} block compile {r['compile_cpu_s']:.2f} CPU s, "
                f"{r['cpu_ns_per_step']:.0f} CPU ns/step")

    return "\n".join(
        f"rk4_step {k:<8} 1 s rollout compile {costs['rollout_compile_cpu_s'][k]:.2f} CPU s; "
        f"study B={costs['batch']}, {costs['t_final']} s: {study('default', k)}; "
        f"{study('nominal', k)}" for k in ("peeled", "compact"))


def _block_args(batch: int, t_final: float) -> tuple:
    """The study's block program's arguments for ``batch`` samples over
    ``t_final`` on the paper's arm, gains and reference, float64 (the compilation
    cache off: programs compile, never load)."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.reference import as_reference
    from ftdo_jax.study import LoopSpec, loop_values

    set_dtype("float64")
    jax.config.update("jax_enable_compilation_cache", False)
    f64 = jnp.float64
    arm, gains = as_arrays(TwoLinkArm(), f64), as_arrays(Gains(), f64)
    ref = as_arrays(as_reference(None), f64)
    return (jnp.arange(batch, dtype=jnp.uint32), (jax.random.PRNGKey(SEED), arm), gains, arm, ref,
            loop_values(LoopSpec(t_final=t_final, dt=DT, eps=EPS), f64))


def _block_costs(batch: int, t_final: float, repeats: int, compile_variants) -> tuple:
    """The study's block program (``ftdo montecarlo``'s, on one device, float64)
    in several variants side by side, in one process: ``compile_variants(spec,
    cfg, args)`` gives ``{name: compiled}`` for a loop spec and scenario config,
    called for the default families and for the families without model error
    (sinusoid and initial state). Returns ``(runs, args, costs)``: the compiled
    programs by (family, name), their arguments, and the CPU ns per sample-step
    (median of ``repeats`` runs that alternate between the programs)."""
    import jax

    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec

    args = _block_args(batch, t_final)
    runs = {}
    for fam, cfg in (("default", ScenarioConfig()),
                     ("nominal", ScenarioConfig(families=("sinusoid", "initial_state")))):
        spec = LoopSpec(t_final=t_final, dt=DT, eps=EPS, model_is_plant=fam == "nominal")
        for name, fn in compile_variants(spec, cfg, args).items():
            jax.block_until_ready(fn(*args))
            runs[fam, name] = fn
    cpus = alternating_cpu_ns(runs, args, batch * round(t_final / DT), repeats)
    out = {fam: {} for fam, _ in runs}
    for (fam, name), ns in cpus.items():
        out[fam][name] = {"cpu_ns_per_step": statistics.median(ns), "rounds_cpu_ns": ns}
    return runs, args, {"batch": batch, "t_final": t_final, "repeats": repeats, **out}


def _patched_block_costs(batch: int, t_final: float, repeats: int, module, name: str,
                         variants: dict) -> dict:
    """:func:`_block_costs` of the study's block program compiled with
    ``module.name`` patched to each value of ``variants`` (``{label: value}``,
    ftdo's own first), and per scenario set the largest difference between the
    outputs of the first two variants."""
    from ftdo_jax.study import DrawSource, make_block_fn

    def compile_variants(spec, cfg, args):
        out = {}
        for label, value in variants.items():
            with mock.patch.object(module, name, value):
                out[label] = make_block_fn(DrawSource(cfg), spec, cached=False).lower(*args).compile()
        return out

    runs, args, costs = _block_costs(batch, t_final, repeats, compile_variants)
    first, second = list(variants)[:2]
    for fam in ("default", "nominal"):
        costs[fam]["max_abs_difference"] = _max_abs_difference(
            runs[fam, first](*args), runs[fam, second](*args))
    return costs


def _format_block_costs(costs: dict, labels, *, difference: bool = True) -> str:
    """One line per scenario set of a :func:`_block_costs` comparison: the CPU
    ns per sample-step of each ``(variant, label)`` of ``labels``, and with
    ``difference`` the largest difference of the outputs."""
    return "\n".join(
        f"study {fam:<8} B={costs['batch']}, {costs['t_final']} s, CPU ns/step: "
        + ", ".join(f"{text} {costs[fam][key]['cpu_ns_per_step']:.0f}" for key, text in labels)
        + (f" (outputs within {costs[fam]['max_abs_difference']:.2g})" if difference else "")
        for fam in ("default", "nominal"))


def _max_abs_difference(a, b) -> float:
    """The largest finite |x − y| over the floating-point leaves of two outputs of
    one program's variants (a metric that is +inf in both gives no difference)."""
    import jax

    with np.errstate(invalid="ignore"):  # inf - inf
        diffs = [np.abs(np.asarray(x, float) - np.asarray(y, float))
                 for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b),
                                 strict=True)
                 if np.issubdtype(np.asarray(x).dtype, np.floating)]
    return max((float(np.max(d[np.isfinite(d)], initial=0.0)) for d in diffs), default=0.0)


def trig_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """The two-link arm's sin and cos side by side, in one process, float64: the
    study's block program (``ftdo montecarlo``'s, on one device) with XLA's sin
    and cos, sin(q1 + q2) and cos(q1 + q2) evaluated directly (``direct``, six
    evaluations per state) and by the angle-addition formulas
    (``angle_addition``, ``ftdo_jax.arm.two_link_trig``, four), and with
    ``ftdo``'s default, angle addition and the polynomial sin and cos of
    :func:`ftdo_jax.trig.sincos` (``sincos``, two range reductions per state),
    on the default families and without model error (sinusoid and initial
    state). CPU ns per sample-step, the median of ``repeats`` runs that
    alternate between the programs (:func:`_block_costs`)."""
    import jax.numpy as jnp

    import ftdo_jax.arm as arm_mod
    import ftdo_jax.soa as soa_mod
    from ftdo_jax.study import DrawSource, make_block_fn

    def direct_trig(q):
        return jnp.sin(q[0]), jnp.cos(q[0]), jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])

    variants = (("direct", direct_trig, {}), ("angle_addition", arm_mod.two_link_trig, {}),
                ("sincos", arm_mod.two_link_trig, soa_mod._SINCOS))

    def compile_variants(spec, cfg, args):
        out = {}
        for name, trig, poly in variants:
            # traced with this trig; an empty _SINCOS keeps XLA's sin and cos
            with mock.patch.object(arm_mod, "two_link_trig", trig), \
                    mock.patch.object(soa_mod, "_SINCOS", poly):
                out[name] = make_block_fn(DrawSource(cfg), spec, cached=False).lower(*args).compile()
        return out

    return _block_costs(batch, t_final, repeats, compile_variants)[2]


def format_trig_costs(costs: dict) -> str:
    """One line per scenario set of :func:`trig_costs`."""
    return _format_block_costs(costs, (("direct", "XLA sin/cos direct"),
                                       ("angle_addition", "XLA sin/cos angle addition"),
                                       ("sincos", "polynomial sincos")), difference=False)


def log_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """The signed powers' logarithm side by side, in one process, float64: the
    study's block program (``ftdo montecarlo``'s, on one device) on the default
    families and without model error (sinusoid and initial state), with XLA's
    ``log`` (``xla``) and with ``ftdo``'s, the polynomial of
    :mod:`ftdo_jax.logarithm` that the struct-of-arrays interpreter
    evaluates for every float64 log of a batched entry (``polynomial``), each compiled
    with the CPU presets ``FAST_COMPILE`` and XLA's default (``ftdo``'s,
    :data:`ftdo_jax.runtime.COMPILE_PRESET`). CPU ns per sample-step, the median
    of ``repeats`` runs that alternate between the programs
    (:func:`_block_costs`), and the largest difference of the outputs from
    XLA's log under ``FAST_COMPILE``."""

    import ftdo_jax.soa as soa_mod
    from ftdo_jax.study import DrawSource, make_block_fn

    presets = {"fast_compile": "CPU_OPT_PRESET_FAST_COMPILE", "default": "CPU_OPT_PRESET_DEFAULT"}

    def compile_variants(spec, cfg, args):
        out = {}
        # an empty _LOG keeps XLA's log in the struct-of-arrays interpreter
        for name, logs in (("xla", frozenset()), ("polynomial", soa_mod._LOG)):
            for pname, preset in presets.items():
                with mock.patch.object(soa_mod, "_LOG", logs):
                    out[f"{name}/{pname}"] = make_block_fn(
                        DrawSource(cfg), spec, cached=False).lower(*args).compile(
                        {"xla_cpu_opt_preset": preset})
        return out

    runs, args, costs = _block_costs(batch, t_final, repeats, compile_variants)
    for fam in ("default", "nominal"):
        base = runs[fam, "xla/fast_compile"](*args)
        for name in [n for f, n in runs if f == fam]:
            costs[fam][name]["max_abs_difference"] = _max_abs_difference(
                base, runs[fam, name](*args))
    return costs


def format_log_costs(costs: dict) -> str:
    """One line per scenario set and log of :func:`log_costs`."""
    lines = []
    for fam in ("default", "nominal"):
        for log in ("xla", "polynomial"):
            r = {p: costs[fam][f"{log}/{p}"] for p in ("fast_compile", "default")}
            lines.append(
                f"study {fam:<8} B={costs['batch']}, {costs['t_final']} s, {log:<10} log: CPU "
                f"ns/step {r['fast_compile']['cpu_ns_per_step']:.0f} with FAST_COMPILE, "
                f"{r['default']['cpu_ns_per_step']:.0f} with the default preset (outputs "
                f"within {max(v['max_abs_difference'] for v in r.values()):.2g})")
    return "\n".join(lines)


def one_exp_pair(x, ps, eps: float = EPS) -> tuple:
    """The alternative that :func:`pair_costs` measures against
    :func:`ftdo_jax.powers.sig_powers` for the backstepping laws' complementary
    pair ``ps = (2 - p, p)``: sig^p from one log and one exp, and
    |x|^(2-p) = |x|·(|x|/|x|^p) from it by a division (the divisor a select,
    since XLA rewrites a division by an exp as a product with a second exp).
    The regularised form (``eps`` > 0) only."""
    import jax.numpy as jnp

    if not eps > 0.0:
        raise ValueError(f"eps: {eps}; allowed: > 0")
    hi_p, p = ps
    ax, s = jnp.abs(x), jnp.sign(x)
    outside = ax >= eps
    safe = jnp.where(outside, ax, jnp.full_like(ax, eps))
    lo = jnp.exp(p * jnp.log(safe))
    hi = safe * (safe / jnp.where(outside, lo, jnp.ones_like(lo)))

    def inner(q):
        return (2.0 - q) * eps ** (q - 1.0) * x + (q - 1.0) * eps ** (q - 2.0) * x * ax

    return jnp.where(outside, s * hi, inner(hi_p)), jnp.where(outside, s * lo, inner(p))


def pair_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """The B-FTTC's complementary signed powers sig^(2-m/n), sig^(m/n) of e1 and
    e2 side by side, in one process, float64: the study's block program
    (``ftdo montecarlo``'s, on one device) on the default families and without
    model error, with ``ftdo``'s :func:`ftdo_jax.powers.sig_powers` (one log,
    two exps: ``two_exps``) and with :func:`one_exp_pair` (one log, one exp
    and a division: ``one_exp``). CPU ns per sample-step, the median of
    ``repeats`` runs that alternate between the programs
    (:func:`_block_costs`), and the largest difference of the outputs."""

    import ftdo_jax.controllers.bfttc as bfttc_mod

    return _patched_block_costs(batch, t_final, repeats, bfttc_mod, "sig_powers",
                                {"two_exps": bfttc_mod.sig_powers, "one_exp": one_exp_pair})


def format_pair_costs(costs: dict) -> str:
    """One line per scenario set of :func:`pair_costs`."""
    return _format_block_costs(costs, (("two_exps", "two exps (ftdo's)"),
                                       ("one_exp", "one exp and a division")))


def per_stage_inputs(inputs):
    """The alternative that :func:`stage_input_costs` measures against
    :func:`ftdo_jax.integrate.time_inputs`: the same vector field
    ``f(t, y, args, u=None)``, unmarked, so that RK4 lets each stage compute
    its own input (four evaluations per step instead of two)."""
    from ftdo_jax.integrate import time_inputs

    def mark(field):
        f = time_inputs(inputs)(field)
        del f.time_inputs
        return f

    return mark


def stage_input_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """The closed loop's external force f(t) side by side, in one process,
    float64: the study's block program (``ftdo montecarlo``'s, on one device)
    on the default families and without model error, with the force evaluated
    once per distinct RK4 stage time and the one at t + dt carried to the next
    step (``ftdo``'s, :func:`ftdo_jax.integrate.time_inputs`: ``shared``, two
    per step) and in every stage (:func:`per_stage_inputs`: ``per_stage``,
    four). CPU ns per
    sample-step, the median of ``repeats`` runs that alternate between the
    programs (:func:`_block_costs`), and the largest difference of the outputs."""
    import ftdo_jax.closed_loop as closed_loop_mod

    return _patched_block_costs(batch, t_final, repeats, closed_loop_mod, "time_inputs",
                                {"shared": closed_loop_mod.time_inputs,
                                 "per_stage": per_stage_inputs})


def format_stage_input_costs(costs: dict) -> str:
    """One line per scenario set of :func:`stage_input_costs`."""
    return _format_block_costs(costs, (("shared", "force twice per step (ftdo's)"),
                                       ("per_stage", "in every stage")))


#: :func:`study_rollout_costs`' study programs: name -> (families, the model is the plant).
STUDY_VS_ROLLOUT = {
    "study_no_force": (("initial_state",), True),
    "study_nominal": (("sinusoid", "initial_state"), True),
    "study": (None, False),
}


def _rollout_and_blocks(batch: int, t_final: float, names=tuple(STUDY_VS_ROLLOUT)) -> dict:
    """``{name: (jitted function, its arguments)}``, float64, on ``batch``
    samples over ``t_final``: ``rollout`` (:func:`ftdo_jax.batch.batch_rollout`,
    the ``jax`` row's program: the paper's force, shared by the batch, and the
    final state) and the study's block program (``ftdo montecarlo``'s) on the
    family set of each of ``names`` (:data:`STUDY_VS_ROLLOUT`)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from ftdo_jax.batch import batch_rollout
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import DrawSource, LoopSpec, make_block_fn

    args = _block_args(batch, t_final)
    q0 = jnp.asarray(initial_states(batch), dtype=jnp.float64)
    programs = {"rollout": (jax.jit(lambda q: batch_rollout(q0=q, t_final=t_final, dt=DT,
                                                            eps=EPS).q), (q0,))}
    for name in names:
        families, nominal = STUDY_VS_ROLLOUT[name]
        cfg = ScenarioConfig() if families is None else dataclasses.replace(
            ScenarioConfig(), families=families)
        spec = LoopSpec(t_final=t_final, dt=DT, eps=EPS, model_is_plant=nominal)
        programs[name] = (make_block_fn(DrawSource(cfg), spec, cached=False), args)
    return programs


_COSTS_CHILD = r"""
import json, sys
from ftdo_jax.experiments import bench
costs = getattr(bench, sys.argv[1])(int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]))
print("COSTS " + json.dumps(costs))
"""


def _one_device_child(name: str, batch: int, t_final: float, repeats: int) -> dict:
    """``bench.<name>(batch, t_final, repeats)`` in a fresh process with the
    settings of ``ftdo``'s one-device commands (one host device, whose
    programs run on one thread: :func:`one_device_environ`), as the ``jax``
    row runs."""
    return _child_json(_COSTS_CHILD, "COSTS", one_device_environ(), name, str(batch),
                       str(t_final), str(repeats))


def study_rollout_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """:func:`study_rollout_costs_here` in a one-device child (:func:`_one_device_child`)."""
    return _one_device_child("study_rollout_costs_here", batch, t_final, repeats)


#: The vector widths (bits) ``ftdo bench --vector-width`` compares: the one
#: ``ftdo`` asks for on an AVX-512 CPU, then XLA's default.
VECTOR_WIDTHS = (512, 256)


def vector_width_costs(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """:func:`vector_width_costs_here` in a one-device child (:func:`_one_device_child`)."""
    return _one_device_child("vector_width_costs_here", batch, t_final, repeats)


def vector_width_costs_here(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """The width LLVM vectorises with, side by side in this process, float64,
    on one device: the batched rollout (``rollout``, the ``jax`` row's program)
    and the study's block program on the default families (``study``) and on
    the sinusoid and initial states (``study_nominal``), each compiled with
    every width of :data:`VECTOR_WIDTHS` as a per-program option
    (``xla_cpu_prefer_vector_width``, which overrides ``XLA_FLAGS``). CPU ns
    per sample-step on ``batch`` samples over ``t_final`` (medians of
    ``repeats`` alternating runs, compile excluded), the compile CPU seconds,
    and per program the largest difference between the widths' outputs."""
    import jax

    from ftdo_jax.runtime import VECTOR_WIDTH_FLAG

    programs = _rollout_and_blocks(batch, t_final, ("study", "study_nominal"))
    runs, compile_s, outs = {}, {}, {}
    for name, (fn, fn_args) in programs.items():
        for bits in VECTOR_WIDTHS:
            c0 = time.process_time()
            compiled = fn.lower(*fn_args).compile({VECTOR_WIDTH_FLAG: bits})
            compile_s[name, bits] = time.process_time() - c0
            runs[name, bits] = functools.partial(compiled, *fn_args)
            outs[name, bits] = jax.block_until_ready(runs[name, bits]())
    cpus = alternating_cpu_ns(runs, (), batch * round(t_final / DT), repeats)
    out = {"batch": batch, "t_final": t_final, "repeats": repeats, "widths": list(VECTOR_WIDTHS)}
    for name in programs:
        out[name] = {str(bits): {"cpu_ns_per_step": statistics.median(cpus[name, bits]),
                                 "rounds_cpu_ns": cpus[name, bits],
                                 "compile_cpu_s": compile_s[name, bits]}
                     for bits in VECTOR_WIDTHS}
        out[name]["max_abs_difference"] = _max_abs_difference(
            *(outs[name, bits] for bits in VECTOR_WIDTHS[:2]))
    return out


def format_vector_width_costs(costs: dict) -> str:
    """One line per program of :func:`vector_width_costs`."""
    return "\n".join(
        f"{name:<13} B={costs['batch']}, {costs['t_final']} s, one device, CPU ns/step: "
        + ", ".join(f"{bits}-bit {costs[name][str(bits)]['cpu_ns_per_step']:.0f} (compile "
                    f"{costs[name][str(bits)]['compile_cpu_s']:.2f} CPU s)"
                    for bits in costs["widths"])
        + f"; outputs within {costs[name]['max_abs_difference']:.2g}"
        for name in ("rollout", "study", "study_nominal"))


def study_rollout_costs_here(batch: int = 2048, t_final: float = 0.5, repeats: int = 7) -> dict:
    """Where the study engine's cost over the batched rollout goes, side by side
    in this process, float64, on one device: CPU ns per sample-step of
    ``rollout`` (:func:`ftdo_jax.batch.batch_rollout`, the ``jax`` row's
    program: the paper's force, shared by the batch, and the final state and
    ∫‖e1‖² only) and of the study's block program (``ftdo montecarlo``'s, with
    its scenario draw and online metrics) on the initial-state family alone
    (``study_no_force``: no force, no model error), with the sinusoid
    (``study_nominal``) and on the default families (``study``: model error
    too), on ``batch`` samples over ``t_final``; the medians of ``repeats``
    runs that alternate between the programs, compile excluded."""
    import jax

    runs = {name: functools.partial(fn.lower(*fn_args).compile(), *fn_args)
            for name, (fn, fn_args) in _rollout_and_blocks(batch, t_final).items()}
    for fn in runs.values():
        jax.block_until_ready(fn())
    cpus = alternating_cpu_ns(runs, (), batch * round(t_final / DT), repeats)
    return {"batch": batch, "t_final": t_final, "repeats": repeats,
            **{name: {"cpu_ns_per_step": statistics.median(ns), "rounds_cpu_ns": ns}
               for name, ns in cpus.items()}}


def format_study_rollout_costs(costs: dict) -> str:
    """One line of :func:`study_rollout_costs`."""
    return (f"B={costs['batch']}, {costs['t_final']} s, one device, CPU ns/step: "
            + ", ".join(f"{name} {costs[name]['cpu_ns_per_step']:.0f}"
                        for name in ("rollout", *STUDY_VS_ROLLOUT)))


def _child_json(code: str, tag: str, env: dict, *argv: str):
    """Run ``code`` in a fresh Python process with ``env``; return the JSON it
    prints on its last line that starts with ``tag`` (its stderr passes through)."""
    import subprocess

    p = subprocess.run([sys.executable, "-c", code, *argv], env=env, stdout=subprocess.PIPE,
                       text=True)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith(tag + " ")]
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"the {tag.lower()} process failed (exit status {p.returncode})")
    return json.loads(lines[-1][len(tag) + 1:])


_THREADS_PROBE = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from ftdo_jax.batch import batch_rollout
from ftdo_jax.experiments import bench
out = {}
for b, t in ((64, 1.0), (4096, 0.25)):
    q0 = 0.2 + 0.1 * np.random.default_rng(0).standard_normal((b, 2))
    _, wall, _, cpu = bench.time_calls(lambda: batch_rollout(q0=q0, t_final=t).q, 3)
    steps = b * round(t / 1e-3)
    out[f"rollout_B{b}"] = {"cpu_ns_per_step": cpu / steps * 1e9,
                            "wall_ns_per_step": wall / steps * 1e9}
for r in bench.bench_tune_step(3, reverse=False, options=False):
    out[r["impl"]] = {"cpu_ns_per_step": r["cpu_ns_per_step"],
                      "wall_ns_per_step": r["wall_s"] / (r["batch"] * r["steps"]) * 1e9}
print("THREADS " + json.dumps(out))
"""


def thread_costs(repeats: int = 3) -> dict:
    """XLA's CPU thread pool side by side: one host device with the pool of one
    thread that ``ftdo``'s one-device commands use (``NPROC=1``,
    ``ftdo_jax.runtime``) against XLA's default pool (a thread per core), each
    in a fresh process, ``repeats`` alternating rounds: CPU and wall ns per
    sample-step of the nominal batched rollout at batch 64 (1 s) and 4096
    (0.25 s), and of the tuner's objective and its step (``tune_forward``,
    ``tune_step``: batch 8, 3 s), float64. Medians over the rounds, every round
    in ``rounds``."""
    settings = {"one_thread": one_device_environ()}
    default = dict(settings["one_thread"])
    default.pop("NPROC")
    settings["xla_default_pool"] = default
    rounds = {name: [] for name in settings}
    for r in range(repeats):
        for name in rotation(list(settings), r):
            rounds[name].append(_child_json(_THREADS_PROBE, "THREADS", settings[name]))
    out = {"repeats": repeats, "rounds": rounds}
    for name, rs in rounds.items():
        out[name] = {case: {k: float(np.median([x[case][k] for x in rs])) for k in rs[0][case]}
                     for case in rs[0]}
    return out


def format_thread_costs(costs: dict) -> str:
    """One line per case of :func:`thread_costs`."""
    lines = []
    for case in costs["one_thread"]:
        a, b = costs["one_thread"][case], costs["xla_default_pool"][case]
        lines.append(f"{case:<14} CPU ns/step: one thread {a['cpu_ns_per_step']:.0f}, XLA's "
                     f"default pool {b['cpu_ns_per_step']:.0f} "
                     f"({b['cpu_ns_per_step'] / a['cpu_ns_per_step']:.2f}x); wall ns/step "
                     f"{a['wall_ns_per_step']:.0f} against {b['wall_ns_per_step']:.0f}")
    return "\n".join(lines)


def compile_costs(repeats: int = 3, batch: int = 1024, t_final: float = 0.5,
                  sim_t_final: float = 10.0) -> dict:
    """Three compile-time choices side by side in one process, each against its
    alternative, the median of ``repeats`` rounds that alternate between them;
    nothing is loaded from the compilation cache.

    - ``threefry``: JAX's two CPU lowerings of the threefry PRNG
      (``ftdo_jax.runtime.set_threefry_lowering``: a while loop, or the rounds
      unrolled): the compile CPU time of the study's scenario draw and of its
      whole block program (draw, closed loop, online metrics; the default
      families), and the CPU time of one call of each on ``batch`` samples
      (``t_final`` for the block).
    - ``simulate``: one paper-case rollout of ``sim_t_final`` compiled with XLA's
      default CPU fusion emitters and with ``simulate``'s
      ``SINGLE_ROLLOUT_OPTIONS``: compile CPU time and the CPU time of one call.
    - ``trajectory_metrics``: the CPU time of its first call on a 1 s
      trajectory of a new length, op by op (each operation compiled on its
      own) and as the one jitted program it is.
    """
    import importlib

    import jax
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm, runtime
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.disturbance import as_disturbance
    from ftdo_jax.reference import as_reference
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenario, sample_keys
    from ftdo_jax.study import DrawSource, LoopSpec, loop_values, make_block_fn

    sim = importlib.import_module("ftdo_jax.simulate")
    metrics_mod = importlib.import_module("ftdo_jax.metrics")
    from ftdo_jax import simulate

    set_dtype("float64")
    jax.config.update("jax_enable_compilation_cache", False)  # compile, never load
    f64 = jnp.float64
    cfg = ScenarioConfig()
    arm, gains = as_arrays(TwoLinkArm(), f64), as_arrays(Gains(), f64)
    ref, dist = as_arrays(as_reference(None), f64), as_arrays(as_disturbance(None), f64)
    key, idx = jax.random.PRNGKey(SEED), jnp.arange(batch, dtype=jnp.uint32)
    spec = LoopSpec(t_final=t_final, dt=DT, eps=EPS)
    q0 = jnp.array([0.2, 0.2])
    sim_args = (arm, arm, gains, q0, jnp.zeros(2), ref, dist)
    sim_static = dict(controller=get_controller("bfttc_ftdo"), eps=EPS, dt=DT,
                      n_steps=round(sim_t_final / DT), save_every=1, q_bound=100.0)
    tf = {name: {"draw_compile_cpu_s": [], "draw_cpu_ms": [], "block_compile_cpu_s": [],
                 "block_cpu_ns_per_step": []} for name in ("loop", "unrolled")}
    sm = {name: {"compile_cpu_s": [], "run_cpu_ms": []} for name in ("default", "single")}
    mt = {name: [] for name in ("op_by_op", "one_program")}
    new_length = itertools.count()

    def measure(fn, args, row, kc, kr, per):
        lowered = fn.lower(*args)
        c0 = time.process_time()
        compiled = lowered.compile()
        row[kc].append(time.process_time() - c0)
        jax.block_until_ready(compiled(*args))
        c0 = time.process_time()
        jax.block_until_ready(compiled(*args))
        row[kr].append((time.process_time() - c0) * per)

    try:
        for _ in range(repeats):
            for name, row in tf.items():
                runtime.set_threefry_lowering(name == "unrolled")
                # new functions each round, so that each is traced, lowered and compiled anew
                draw = jax.jit(lambda k, i: jax.vmap(lambda kk: draw_scenario(kk, cfg, arm, f64))(
                    sample_keys(k, i)))
                measure(draw, (key, idx), row, "draw_compile_cpu_s", "draw_cpu_ms", 1e3)
                measure(make_block_fn(DrawSource(cfg), spec, cached=False),
                        (idx, (key, arm), gains, arm, ref, loop_values(spec, f64)), row, "block_compile_cpu_s",
                        "block_cpu_ns_per_step", 1e9 / (batch * spec.n_steps))
            for name, row in sm.items():
                opts = sim.SINGLE_ROLLOUT_OPTIONS if name == "single" else None
                fn = jax.jit(functools.partial(sim._simulate_impl, **sim_static),
                             compiler_options=opts)
                measure(fn, sim_args, row, "compile_cpu_s", "run_cpu_ms", 1e3)
            for name, rows in mt.items():
                # a trajectory of a length not seen before, so that every operation compiles
                traj = simulate(TwoLinkArm(), Gains(), q0, t_final=1.0 + DT * next(new_length))
                fn = metrics_mod._trajectory_metrics
                fn = fn.__wrapped__ if name == "op_by_op" else fn
                c0 = time.process_time()
                jax.block_until_ready(fn(traj, 1e-3, 0.0, 1.0))
                rows.append(time.process_time() - c0)
    finally:
        runtime.set_threefry_lowering(True)

    def medians(rows):
        return {name: {**{k: statistics.median(v) for k, v in r.items()}, "rounds": r}
                for name, r in rows.items()}

    return {"repeats": repeats, "threefry": {"batch": batch, "t_final": t_final, **medians(tf)},
            "simulate": {"t_final": sim_t_final, **medians(sm)},
            "trajectory_metrics": {"t_final": 1.0, **{k: {"first_call_cpu_s": statistics.median(v),
                                                          "rounds": v} for k, v in mt.items()}}}


def format_compile_costs(costs: dict) -> str:
    """One line per alternative of :func:`compile_costs`."""
    t, s = costs["threefry"], costs["simulate"]
    lines = [f"threefry {k:<8} draw: compile {t[k]['draw_compile_cpu_s']:.2f} CPU s, "
             f"{t[k]['draw_cpu_ms']:.2f} CPU ms; study block: compile "
             f"{t[k]['block_compile_cpu_s']:.2f} CPU s, {t[k]['block_cpu_ns_per_step']:.0f} CPU "
             f"ns/step (B={t['batch']}, {t['t_final']} s)" for k in ("loop", "unrolled")]
    lines += [f"simulate {k:<8} compile {s[k]['compile_cpu_s']:.2f} CPU s, one {s['t_final']} s "
              f"rollout {s[k]['run_cpu_ms']:.0f} CPU ms" for k in ("default", "single")]
    m = costs["trajectory_metrics"]
    lines += [f"trajectory_metrics {k:<11} first call {m[k]['first_call_cpu_s']:.2f} CPU s "
              f"({m['t_final']} s trajectory)" for k in ("op_by_op", "one_program")]
    return "\n".join(lines)


#: XLA CPU flags compared by ``--diagnostics`` (each in a fresh process).
XLA_FLAG_VARIANTS = {
    # XLA's defaults: its default preset (ftdo's, ftdo_jax.runtime.COMPILE_PRESET) and
    # 256-bit vectors (ftdo asks for 512 where the CPU has AVX-512: vector_width_512)
    "xla_default": "",
    "preset_fast_compile": "--xla_cpu_opt_preset=FAST_COMPILE",
    "preset_fast_runtime": "--xla_cpu_opt_preset=FAST_RUNTIME",
    "thunk_runtime_off": "--xla_cpu_use_thunk_runtime=false",
    "vector_width_512": "--xla_cpu_prefer_vector_width=512",
    "fast_math_honouring_nan_inf": (
        "--xla_cpu_enable_fast_math=true --xla_cpu_fast_math_honor_nans=true "
        "--xla_cpu_fast_math_honor_infs=true --xla_cpu_fast_math_honor_division=true "
        "--xla_cpu_fast_math_honor_functions=true"),
    "fusion_emitters_off": "--xla_cpu_use_fusion_emitters=false",
}

_FLAG_PROBE = r"""
import json, sys, time
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from ftdo_jax import TwoLinkArm
from ftdo_jax.batch import batch_rollout
B, T = int(sys.argv[1]), float(sys.argv[2])
q0 = 0.2 + 0.1 * np.random.default_rng(0).standard_normal((B, 2))
out = {}
for name, kw in (("nominal", {}), ("model_error", {"model": TwoLinkArm(m2=0.9)})):
    c0 = time.process_time()
    r = jax.block_until_ready(batch_rollout(q0=q0, t_final=T, **kw))
    first = time.process_time() - c0
    c0 = time.process_time()
    jax.block_until_ready(batch_rollout(q0=q0, t_final=T, **kw).q)
    cpu = time.process_time() - c0
    out[name] = {"cpu_ns_per_step": cpu / (B * round(T / 1e-3)) * 1e9, "compile_cpu_s": first - cpu,
                 "checksum": float(np.asarray(r.q).sum())}
from ftdo_jax._pytree import as_arrays
from ftdo_jax.batch import make_batch_rollout
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.reference import as_reference
Bg = max(1, B // 16)
run = make_batch_rollout(dt=1e-3, n_steps=round(T / 1e-3), checkpoint=True)
leaves = [as_arrays(x, np.float64) for x in (TwoLinkArm(), TwoLinkArm(m2=0.9),
          get_controller("bfttc_ftdo").gains_type(), as_reference(None, 2), as_disturbance(None))]
q0g = jax.numpy.asarray(q0[:Bg])
grad = jax.jit(jax.grad(lambda g: run(leaves[0], leaves[1], g, *leaves[3:], q0g,
                                      0 * q0g).ise.mean()))
c0 = time.process_time()
jax.block_until_ready(grad(leaves[2]))
first = time.process_time() - c0
c0 = time.process_time()
g = jax.block_until_ready(grad(leaves[2]))
cpu = time.process_time() - c0
out["gradient"] = {"batch": Bg, "cpu_ns_per_step": cpu / (Bg * round(T / 1e-3)) * 1e9,
                   "compile_cpu_s": first - cpu,
                   "checksum": float(sum(np.sum(x) for x in jax.tree_util.tree_leaves(g)))}
print(json.dumps(out))
"""


def xla_flag_costs(batch: int = 4096, t_final: float = 0.5, rounds: int = 1, log=None) -> dict:
    """CPU ns per sample-step and compile CPU seconds of ``batch_rollout`` (one
    device, float64, nominal and with model error) and of its reverse-mode
    gradient (checkpointed, model error, batch/16) under each of
    :data:`XLA_FLAG_VARIANTS`, each in a fresh process.

    With ``rounds`` > 1 the variants run that many times, interleaved (round r
    starts at the r-th variant), so a machine whose speed drifts biases no
    variant; each figure is then the median over the rounds (``rounds_cpu_ns``
    lists them all)."""
    import subprocess

    names = list(XLA_FLAG_VARIANTS)
    runs = {name: [] for name in names}
    for r in range(rounds):
        for name in rotation(names, r):
            env = dict(os.environ, XLA_FLAGS=XLA_FLAG_VARIANTS[name], JAX_PLATFORMS="cpu")
            p = subprocess.run([sys.executable, "-c", _FLAG_PROBE, str(batch), str(t_final)],
                               env=env, capture_output=True, text=True)
            runs[name].append(json.loads(p.stdout.strip().splitlines()[-1]) if p.returncode == 0
                              else {"error": p.stderr.strip().splitlines()[-1:]})
            if log:
                log(f"  XLA_FLAGS {name} round {r + 1}/{rounds}")
    out = {}
    for name, rs in runs.items():
        ok = [x for x in rs if "error" not in x]
        if not ok:
            out[name] = rs[0]
            continue
        out[name] = {case: {"cpu_ns_per_step": float(np.median([x[case]["cpu_ns_per_step"]
                                                                for x in ok])),
                            "compile_cpu_s": float(np.median([x[case]["compile_cpu_s"]
                                                              for x in ok])),
                            "rounds_cpu_ns": [x[case]["cpu_ns_per_step"] for x in ok],
                            "checksum": ok[0][case]["checksum"]} for case in ok[0]}
    return out


def format_flag_costs(costs: dict) -> str:
    """One line per variant of :func:`xla_flag_costs`."""
    lines = []
    for k, v in costs.items():
        if "error" in v:
            lines.append(f"XLA_FLAGS {k}: {v['error']}")
            continue
        lines.append(f"XLA_FLAGS {k:<28} " + ", ".join(
            f"{case} {r['cpu_ns_per_step']:.0f} CPU ns/step (compile {r['compile_cpu_s']:.1f} s)"
            for case, r in v.items()))
    return "\n".join(lines)


# ----------------------------------------------------------------- report


def ratios(results: list[dict]) -> dict:
    """JAX (batch_rollout, one device) over NumPy per batch, and over SciPy."""
    best = {}
    for r in results:
        if r["impl"] == "jax" and r["dtype"] == "float64":
            best[r["batch"]] = max(best.get(r["batch"], 0.0), r["steps_per_s"])
    numpy_ = {r["batch"]: r["steps_per_s"] for r in results if r["impl"] == "numpy"}
    scipy_ = [r["steps_per_s"] for r in results if r["impl"] == "scipy"]
    out = {"jax_over_numpy": {str(b): best[b] / numpy_[b] for b in best if b in numpy_}}
    if scipy_:
        out["jax_over_scipy"] = {str(b): v / scipy_[0] for b, v in best.items()}
    return out


def format_table(report: dict) -> str:
    lines = [f"{'impl':<20} {'dtype':<8} {'batch':>6} {'dev':>4} {'steps':>6} "
             f"{'steps/s':>12} {'CPU ns/step':>12} {'compile s':>10}  note"]
    for r in report["results"]:
        note = ""
        if "cost_vs_forward" in r:
            note = f"{r['cost_vs_forward']:.2f}x forward"
        if r.get("temp_mib") is not None:
            note += f"{', ' if note else ''}temp {r['temp_mib']:.1f} MiB"
        if r["impl"] == "scipy":
            note = f"RK45 rtol {r['rtol']:g}, {r['nfev']} f-evals"
        if r["impl"] == "c_ref":
            flags = [f for f in r["flags"] if not f.startswith(("-l", "-fno-builtin"))]
            note = (f"{os.path.basename(r['compiler'])} {' '.join(flags)}"
                    + (", libmvec" if "-lmvec" in r["flags"] else ""))
        if r["impl"] == "numba":
            note = f"{r['threads']} threads"
        if "cpu_ns_per_step_with_compile" in r:
            note += (f"{', ' if note else ''}{r['cpu_ns_per_step_with_compile']:.4g} CPU ns/step "
                     f"with compile ({r['wall_s_with_compile']:.1f} s wall)")
        if "vs_two_link" in r:
            note += f", {r['vs_two_link']:.2f}x the two-link study"
        if "vs_continuous" in r:
            note += f", {r['vs_continuous']:.2f}x the continuous study"
        if r.get("diverged"):
            note += f" {r['diverged']} diverged"
        comp = f"{r['compile_s']:10.2f}" if "compile_s" in r else f"{'-':>10}"
        cpu = f"{r['cpu_ns_per_step']:12.4g}" if "cpu_ns_per_step" in r else f"{'-':>12}"
        lines.append(f"{r['impl']:<20} {r['dtype']:<8} {r['batch']:>6} {r.get('n_devices', 1):>4} "
                     f"{r['steps']:>6} {r['steps_per_s']:>12.4g} {cpu} {comp}  {note}")
    rt = report["ratios"]
    lines.append("JAX/NumPy (float64, best JAX per batch): "
                 + ", ".join(f"B={b}: {v:.3g}x" for b, v in rt["jax_over_numpy"].items()))
    if "jax_over_scipy" in rt:
        lines.append("JAX/SciPy: " + ", ".join(f"B={b}: {v:.3g}x"
                                               for b, v in rt["jax_over_scipy"].items()))
    a = report["agreement"]
    lines.append(f"agreement with simulate (float64) over {a['n_samples']} samples, "
                 f"{a['t_final']} s, max |final (q, dq, Gamma) diff|: "
                 + ", ".join(f"{k} {v:.2e}" for k, v in a["max_abs_diff"].items())
                 + f" -> {'OK' if a['ok'] else 'FAILED'} (tol {a['tol']:g} on {', '.join(a['checked'])})")
    m = report["machine"]
    lines.append(f"machine: {m['cores']} cores ({m['cpu']}), {m['backend']} backend, "
                 f"{m['n_devices']} devices, JAX {m['jax']}, NumPy {m['numpy']}, SciPy {m['scipy']}, "
                 f"load average at start {m['load_average']}")
    return "\n".join(lines)


def one_device_rows(mode: str, log=print) -> list[dict]:
    """The rows timed on one device: the batched rollout (float64 and float32,
    every batch of :data:`BATCHES`), the tuner's step, diffrax, ``vmap`` of
    ``simulate`` and the gradients. :func:`run_bench` runs them in a child
    process with the settings of ``ftdo``'s one-device commands
    (:func:`one_device_environ`)."""
    res = []
    rep = REPEATS[mode]
    for dtype in ("float64", "float32"):
        for b in BATCHES:
            res.append(bench_jax(dtype, b, JAX_HORIZON[mode][b], rep))
            log(f"  {res[-1]['impl']} {dtype} B={b}: {res[-1]['steps_per_s']:.4g} steps/s")
    tune = {r["impl"]: r for r in bench_tune_step(rep)}
    res.extend(tune.values())
    log(f"  tune_step: {tune['tune_step']['cost_vs_forward']:.2f}x forward, "
        f"reverse mode {tune['tune_step_reverse']['cost_vs_forward']:.2f}x, "
        f"without the tuner's XLA options {tune['tune_step_plain']['cost_vs_forward']:.2f}x")
    res.extend(bench_diffrax(*DIFFRAX[mode], rep))
    b, t = VMAP[mode]
    res.append(bench_jax_vmap(b, t, rep))
    log(f"  jax_vmap B={b}: {res[-1]['steps_per_s']:.4g} steps/s")
    res.extend(bench_gradient(*GRAD[mode], rep))
    log(f"  gradient: {res[-2]['cost_vs_forward']:.2f}x, checkpointed {res[-1]['cost_vs_forward']:.2f}x")
    res.extend(bench_simulate_gradient(SIM_GRAD[mode], rep))
    log(f"  simulate gradient: {res[-2]['cost_vs_forward']:.2f}x forward, "
        f"stored stages {res[-1]['cost_vs_forward']:.2f}x")
    return res


def one_device_environ(environ=os.environ) -> dict:
    """``environ`` with the XLA settings of ``ftdo``'s one-device commands
    (``ftdo_jax.commands.configure_runtime``): one host device, whose programs run on
    one thread; other ``XLA_FLAGS`` are kept."""
    from ftdo_jax.commands import configure_runtime
    from ftdo_jax.runtime import without_flags

    env = dict(environ)
    env["XLA_FLAGS"] = without_flags(env.get("XLA_FLAGS", ""), "xla_force_host_platform_device_count")
    env.pop("NPROC", None)
    configure_runtime("tune", env, cache=False)  # the bench compiles afresh (UNCACHED_COMMANDS)
    return env


_ONE_DEVICE_CHILD = r"""
import json, sys
from ftdo_jax.experiments import bench
rows = bench.one_device_rows(sys.argv[1], log=lambda s: print(s, file=sys.stderr, flush=True))
print("ROWS " + json.dumps(rows))
"""


def _one_device_rows_in_child(mode: str) -> list[dict]:
    rows = _child_json(_ONE_DEVICE_CHILD, "ROWS", one_device_environ(), mode)
    for r in rows:
        r["xla_threads"] = 1  # NPROC=1 (ftdo_jax.runtime)
    return rows


def spatial_rows(mode: str, log=print, two_link: dict | None = None) -> list[dict]:
    """The ``ur5`` row: the study engine on the UR5 of example-robot-data (6 joints,
    :func:`ftdo_jax.load_arm`), with its ratio to the two-link ``study`` row at the same
    batch and horizon (run here when ``two_link`` is not given); none without the
    ``robots`` extra."""
    from ftdo_jax.errors import ConfigError

    try:
        from ftdo_jax.spatial import load_arm

        arm = load_arm("ur5")
    except ConfigError as exc:
        log(f"  ur5: skipped ({exc})")
        return []
    rows = [] if two_link is not None else [bench_study("study", *UR5[mode])]
    two_link = two_link or rows[0]
    rows.append(bench_study("ur5", *UR5[mode], arm=arm))
    rows[-1]["vs_two_link"] = rows[-1]["cpu_ns_per_step"] / two_link["cpu_ns_per_step"]
    log(f"  ur5 B={UR5[mode][0]} {UR5[mode][1]} s: CPU {rows[-1]['cpu_ns_per_step']:.4g} ns/step "
        f"({rows[-1]['vs_two_link']:.3g} x the two-link study), "
        f"{rows[-1]['cpu_ns_per_step_with_compile']:.4g} with compile")
    return rows


def run_bench(quick: bool = True, log=print) -> dict:
    """Every row of ``ftdo bench`` (``--quick``: shorter horizons, fewer repeats).

    The study rows run in this process, one host device per CPU core, as
    ``ftdo montecarlo`` runs; the one-device rows (:func:`one_device_rows`) in
    a child process with the settings of the one-device commands, as
    ``ftdo tune`` runs."""
    mode = "quick" if quick else "full"
    t_start = time.perf_counter()
    report = {"mode": mode, "dt": DT, "eps": EPS, "case": "paper (B-FTTC + FTDO, RK4)",
              "machine": machine_info(), "results": []}
    res = report["results"]
    res.extend(_one_device_rows_in_child(mode))
    from ftdo_jax.planar import default_planar_arm

    for impl, kw, (b, t) in (
            ("study", {}, STUDY[mode]),
            ("study_nominal", {"families": ("sinusoid", "initial_state")}, STUDY[mode]),
            ("planar3", {"arm": default_planar_arm(3)}, PLANAR3[mode]),
            ("study_sampled", {"control": SAMPLED_CONTROL}, STUDY[mode])):
        res.append(bench_study(impl, b, t, **kw))
        log(f"  {impl} B={b} {t} s: CPU {res[-1]['cpu_ns_per_step']:.4g} ns/step, "
            f"{res[-1]['cpu_ns_per_step_with_compile']:.4g} with compile")
    res.extend(spatial_rows(mode, log, two_link=next(r for r in res if r["impl"] == "study")))
    by_impl = {r["impl"]: r for r in res}
    by_impl["planar3"]["vs_two_link"] = (by_impl["planar3"]["cpu_ns_per_step"]
                                         / by_impl["study"]["cpu_ns_per_step"])
    by_impl["study_sampled"]["vs_continuous"] = (by_impl["study_sampled"]["cpu_ns_per_step"]
                                                 / by_impl["study"]["cpu_ns_per_step"])
    for b in BATCHES:
        res.append(bench_numpy(b, NUMPY_HORIZON[mode][b], 1 if quick else 3))
        log(f"  numpy B={b}: {res[-1]['steps_per_s']:.4g} steps/s")
    res.append(bench_scipy(*SCIPY[mode]))
    log(f"  scipy: {res[-1]['steps_per_s']:.4g} steps/s")
    for impl, rollout in native_rollouts(log).items():
        res.append(bench_native(impl, rollout, *NATIVE[mode], REPEATS[mode]))
        log(f"  {impl} B={NATIVE[mode][0]}: CPU {res[-1]['cpu_ns_per_step']:.4g} ns/step")
    report["agreement"] = check_agreement(*AGREE[mode])
    report["ratios"] = ratios(res)
    report["machine"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    report["total_s"] = time.perf_counter() - t_start
    return report


# ----------------------------------------------------------------- CLI


def register(sub, common) -> None:
    p = sub.add_parser(
        "bench", parents=[common], help="throughput of JAX against NumPy and SciPy",
        description="Time the B-FTTC + FTDO closed loop (paper case, RK4, dt = 1 ms) in JAX "
                    "(batched rollout in float64 and float32 and its gradient, the study engine, a tuner step, diffrax) against "
                    "NumPy and SciPy baselines and, where they run, hand-written C and Numba "
                    "references (c_ref, numba); print a table and check agreement. --dtype is "
                    "ignored: both precisions are timed.",
    )
    p.add_argument("--quick", action="store_true", help="short horizons and few repeats (< 3 min)")
    p.add_argument("--out", metavar="FILE.json", help="write the report as JSON (default: no "
                   "file)")
    p.add_argument("--diagnostics", action="store_true",
                   help="also time float64 exp/log/sin/tanh in XLA and NumPy, count the ops "
                        "in the compiled batched rollout, and compare XLA CPU flags")
    p.add_argument("--xla-flags", action="store_true",
                   help="only compare XLA CPU flags (the compile presets, the thunk runtime, "
                        "vector width, fast math, fusion emitters) on the batched rollout and "
                        "its gradient, each in a fresh process, --rounds times interleaved")
    p.add_argument("--rk4-layouts", action="store_true",
                   help="only compare the two layouts of rk4_step (first stage peeled, the "
                        "batched engines'; all stages in one scan, simulate's): compile time "
                        "of a rollout, and the compile and CPU per sample-step of the study's "
                        "block program with and without model error, --rounds repeats "
                        "alternated in one process")
    p.add_argument("--compile", action="store_true",
                   help="only compare three compile-time choices with their alternatives: "
                        "JAX's two CPU lowerings of the threefry PRNG (a while loop; the rounds "
                        "unrolled, which ftdo uses) on the study's scenario draw and block "
                        "program, simulate's single-rollout XLA options against the defaults, "
                        "and trajectory_metrics as one program against op by op; compile and "
                        "run CPU time, --rounds repeats alternated in one process")
    p.add_argument("--threads", action="store_true",
                   help="only compare XLA's CPU thread pool: one thread (ftdo's one-device "
                        "commands) against XLA's default, on the batched rollout and the "
                        "tuner's step, --rounds alternating fresh processes")
    p.add_argument("--ur5", action="store_true",
                   help="only the ur5 row (the study on the UR5 from its URDF, 6 joints; needs "
                        "pip install 'ftdo-jax[robots]') and the two-link study row it is "
                        "compared with")
    p.add_argument("--trig", action="store_true",
                   help="only compare the two-link arm's sin and cos in the study's block "
                        "program: XLA's, with sin(q1 + q2), cos(q1 + q2) evaluated directly "
                        "and by angle addition, and ftdo's polynomial sincos: CPU per "
                        "sample-step, --rounds repeats alternated in one process")
    p.add_argument("--log", action="store_true",
                   help="only compare the signed powers' logarithm in the study's block "
                        "program: XLA's log against ftdo's polynomial (ftdo_jax.logarithm), "
                        "each under the CPU presets FAST_COMPILE and XLA's default: CPU per "
                        "sample-step, --rounds repeats alternated in one process")
    p.add_argument("--pair", action="store_true",
                   help="only compare the controller's complementary signed powers "
                        "sig^(2-m/n), sig^(m/n) in the study's block program: two exps "
                        "(ftdo's) against one exp and a division: CPU per sample-step, "
                        "--rounds repeats alternated in one process")
    p.add_argument("--stage-inputs", action="store_true",
                   help="only compare the external force f(t) in the study's block program: "
                        "evaluated once per distinct RK4 stage time, the one at t + dt carried "
                        "to the next step (ftdo's, two per step), against once per stage "
                        "(four): CPU per sample-step, --rounds repeats alternated in one "
                        "process")
    p.add_argument("--study-vs-rollout", action="store_true",
                   help="only compare the batched rollout (the jax row's program) with the "
                        "study's block program on one device: no force, the sinusoid, and the "
                        "default families: CPU per sample-step, --rounds repeats alternated in "
                        "one process")
    p.add_argument("--vector-width", action="store_true",
                   help="only compare the width LLVM vectorises with (512 bits, ftdo's on a CPU "
                        "with AVX-512, against XLA's 256) on the batched rollout and the "
                        "study's block program, one device: CPU per sample-step and compile, "
                        "--rounds repeats alternated in one process")
    p.add_argument("--rounds", type=int, default=3,
                   help="rounds of --xla-flags and repeats of --rk4-layouts, --compile, --trig, "
                        "--log, --pair, --stage-inputs, --study-vs-rollout and --vector-width "
                        "(default 3; medians are reported)")
    p.set_defaults(func=run)


def _write(report: dict, out: str | None) -> None:
    if out:
        with open(out, "w") as fh:
            json.dump(report, fh, indent=2, default=float)
        print(f"wrote {out}")


#: The side-by-side comparisons ``ftdo bench --rk4-layouts``, ``--trig``, ``--log``,
#: ``--pair``, ``--stage-inputs``, ``--study-vs-rollout``, ``--vector-width``, ``--threads``
#: and ``--compile`` run alone: report key -> (measure(repeats=...), format).
SIDE_BY_SIDE = {
    "rk4_layouts": (rk4_layout_costs, format_layout_costs),
    "trig": (trig_costs, format_trig_costs),
    "log": (log_costs, format_log_costs),
    "pair": (pair_costs, format_pair_costs),
    "stage_inputs": (stage_input_costs, format_stage_input_costs),
    "study_vs_rollout": (study_rollout_costs, format_study_rollout_costs),
    "vector_width": (vector_width_costs, format_vector_width_costs),
    "threads": (thread_costs, format_thread_costs),
    "compile": (compile_costs, format_compile_costs),
}


def run(args) -> int:
    from ftdo_jax.errors import ConfigError

    if args.out and os.path.isdir(args.out):
        raise ConfigError("out", args.out, "must be a file path, not a directory")
    if args.rounds < 1:
        raise ConfigError("rounds", args.rounds, "must be an integer >= 1")
    if args.xla_flags:
        report = {"machine": machine_info(), "batch": 4096, "t_final": 0.5,
                  "rounds": args.rounds, "xla_flags": xla_flag_costs(
                      rounds=args.rounds, log=lambda s: print(s, file=sys.stderr, flush=True))}
        print(format_flag_costs(report["xla_flags"]))
        _write(report, args.out)
        return 0
    if getattr(args, "ur5", False):
        mode = "quick" if args.quick else "full"
        rows = spatial_rows(mode, log=lambda s: print(s, file=sys.stderr, flush=True))
        report = {"mode": mode, "machine": machine_info(), "results": rows}
        for r in rows:
            print(f"{r['impl']:<8} B={r['batch']} steps={r['steps']}: CPU "
                  f"{r['cpu_ns_per_step']:.4g} ns per sample-step"
                  + (f", {r['vs_two_link']:.3g} x the two-link study" if "vs_two_link" in r else ""))
        _write(report, args.out)
        return 0 if rows else 1
    for name, (measure, show) in SIDE_BY_SIDE.items():
        if getattr(args, name):
            report = {"machine": machine_info(), name: measure(repeats=args.rounds)}
            print(show(report[name]))
            _write(report, args.out)
            return 0
    import importlib.util

    if importlib.util.find_spec("scipy") is None:
        raise ConfigError("scipy", "not installed",
                          "ftdo bench times a SciPy baseline: pip install 'ftdo-jax[bench]' "
                          "(from a checkout: pip install '.[bench]')")
    report = run_bench(quick=args.quick, log=lambda s: print(s, file=sys.stderr, flush=True))
    if args.diagnostics:
        report["transcendentals_cpu_ns"] = transcendental_costs()
        report["hlo_op_counts"] = hlo_op_counts()
        report["xla_flags"] = xla_flag_costs()
    print(format_table(report))
    if args.diagnostics:
        for k, v in report["transcendentals_cpu_ns"].items():
            print(f"float64 {k:<5} CPU ns/element: XLA {v['xla_ns']:.2f}, NumPy {v['numpy_ns']:.2f}")
        print("compiled batched rollout (static counts):", {k: v for k, v in report["hlo_op_counts"].items()
                                                         if k != "note"})
        print(format_flag_costs(report["xla_flags"]))
    print(f"total {report['total_s']:.0f} s")
    _write(report, args.out)
    return 0 if report["agreement"]["ok"] else 1
