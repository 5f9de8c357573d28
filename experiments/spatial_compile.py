"""What it costs to build the tuner's gradient program on a spatial arm (docs/spatial.md).

    python experiments/spatial_compile.py [--arm ur5] [--mode fwd|jvp|jacfwd]
        [--compact] [--plain-carry] [--batch 8] [--steps 20] [--calls 0]

Traces, lowers and compiles (without running) the objective's terms
(:func:`ftdo_jax.tune.objective.batch_terms`, struct-of-arrays layout) on
``--batch`` scenarios of ``--steps`` RK4 steps, differentiated as the tuner
does with respect to five gains (k0, k1, α, β, κ1): ``fwd`` the terms alone,
``jvp`` one tangent, ``jacfwd`` the tuner's forward mode. ``--compact`` takes
the compact RK4 step (one copy of the vector field); ``--plain-carry`` leaves
the rollout's initial carry independent of the arguments (replaces
``ftdo_jax.integrate._depending_on`` by the identity), to compare. Prints the
seconds to trace, the StableHLO lines, the seconds to compile and the peak
resident memory; with ``--calls N``, also the median wall and CPU seconds of N
calls of the compiled program after one warm-up call. The program is compiled
with the tuner's per-program options (``ftdo_jax.tune.optimise.compiler_options``:
on a spatial arm, XLA's ``FAST_COMPILE`` CPU preset) unless ``XLA_FLAGS``
names a preset, which then holds for it.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import statistics
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arm", default="ur5", help="arm spec (default ur5)")
    p.add_argument("--mode", choices=("fwd", "jvp", "jacfwd"), default="jacfwd")
    p.add_argument("--compact", action="store_true", help="the compact RK4 step")
    p.add_argument("--plain-carry", action="store_true",
                   help="initial carry independent of the arguments (for comparison)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--calls", type=int, default=0,
                   help="time this many calls of the compiled program (default 0: compile only)")
    a = p.parse_args(argv)
    if a.batch < 1 or a.steps < 1 or a.calls < 0:
        p.error(f"--batch {a.batch}, --steps {a.steps}, --calls {a.calls}: "
                "batch and steps must be at least 1, calls at least 0")

    from ftdo_jax.runtime import configure_xla

    configure_xla()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from ftdo_jax.tune import objective
    from ftdo_jax.tune.optimise import compiler_options

    import ftdo_jax.integrate as integrate
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.config import arm_from_spec
    from ftdo_jax.gains import Gains
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios
    from ftdo_jax.spatial import SpatialArm, spatial_reference

    if a.plain_carry:
        integrate._depending_on = lambda source, tree: tree
    objective.COMPACT_JOINTS = 1 if a.compact else 10**9
    arm = arm_from_spec(a.arm)
    n = arm.n_joints
    ref = spatial_reference(arm) if isinstance(arm, SpatialArm) else None
    scen = draw_scenarios(jax.random.key(0), a.batch, ScenarioConfig(), nominal_arm=arm)
    cfg = objective.ObjectiveConfig(t_final=a.steps * 1e-3, dt=1e-3)
    base = as_arrays(Gains().for_joints(n) if n != 2 else Gains())
    names = ("k0", "k1", "alpha", "beta", "kappa1")

    def f(x):
        g = dataclasses.replace(base, **{k: x[i] * jnp.ones(n) if k == "kappa1" else x[i]
                                         for i, k in enumerate(names)})
        t = objective.batch_terms(g, scen, cfg, arm, ref)
        return jnp.sum(t.ise) + jnp.sum(t.tau2)

    fn = {"fwd": f, "jacfwd": jax.jacfwd(f),
          "jvp": lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),))}[a.mode]
    x0 = jnp.asarray([0.5, 15.0, 20.0, 5.0, 35.0])
    t0 = time.perf_counter()
    lowered = jax.jit(fn).trace(x0).lower()
    t1 = time.perf_counter()
    lines = lowered.as_text().count("\n")
    options = compiler_options(x0, arm)
    compiled = lowered.compile(options)
    t2 = time.perf_counter()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"{a.arm} {a.mode} compact={a.compact} plain_carry={a.plain_carry} "
          f"options={options}: trace+lower "
          f"{t1 - t0:.1f} s, {lines} StableHLO lines, compile {t2 - t1:.1f} s, "
          f"peak memory {rss:.1f} GB")
    if a.calls:
        jax.block_until_ready(compiled(x0))
        wall, cpu = [], []
        for _ in range(a.calls):
            w, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(compiled(x0))
            wall.append(time.perf_counter() - w)
            cpu.append(time.process_time() - c)
        print(f"{a.calls} calls: median {statistics.median(wall):.3f} s wall, "
              f"{statistics.median(cpu):.3f} s CPU per call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
