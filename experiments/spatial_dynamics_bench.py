"""M(q) and the bias C(q, q̇) q̇ + G(q) of a spatial arm, batched: candidate backends side by side.

Times one jitted, vmapped evaluation of M and the bias at ``BATCH`` random
states of the UR5 (example-robot-data's URDF), float64, on the CPU:

* ``ftdo_jax.spatial`` (this library's composite-rigid-body and Newton–Euler
  passes, :mod:`ftdo_jax.spatial`), under ``jax.vmap`` and in the struct-of-arrays
  layout of :mod:`ftdo_jax.soa` (the study engine's);
* MuJoCo XLA (``mujoco-mjx``, when installed): ``kinematics``, ``com_pos``,
  ``crb``, ``com_vel``, ``rne`` and ``full_m`` on the model that ``mujoco``
  compiles from the same URDF, under ``jax.vmap``;

and checks that every backend agrees with MuJoCo's C functions (``mj_fullM``,
``qfrc_bias``) at the first states. ``adam-robotics`` is not timed: its JAX
extra requires ``jax<=0.6.0`` (its wheel's metadata), and this project runs a
newer JAX.

Run ``python experiments/spatial_dynamics_bench.py [--batch B] [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

BATCH = 4096
REPEATS = 7
SEED = 0
ARM = "ur5"


def _time(fn, *args):
    out = fn(*args)
    import jax

    jax.block_until_ready(out)
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=BATCH)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from ftdo_jax import soa
    from ftdo_jax.arm import bias, mass_matrix
    from ftdo_jax.spatial import _urdf_for_mujoco, load_arm, robot_file

    arm = load_arm(ARM)
    n, b = arm.n_joints, args.batch
    rng = np.random.default_rng(SEED)
    q = jnp.asarray(rng.uniform(-np.pi, np.pi, (b, n)))
    dq = jnp.asarray(rng.uniform(-2, 2, (b, n)))

    path = robot_file(ARM)
    mj = mujoco.MjModel.from_xml_string(_urdf_for_mujoco(open(path).read(), path))
    d = mujoco.MjData(mj)
    want = []
    for k in range(4):
        d.qpos[:] = np.asarray(q[k]) + mj.qpos0
        d.qvel[:] = np.asarray(dq[k])
        mujoco.mj_forward(mj, d)
        full = np.zeros((n, n))
        mujoco.mj_fullM(mj, d, full)
        want.append((full, d.qfrc_bias.copy()))

    def own(qi, dqi):
        return mass_matrix(arm, qi), bias(arm, qi, dqi)

    rows = {}
    soa_fn = jax.jit(lambda x, v: soa.soa_call(own, soa.batched(x), soa.batched(v)))
    fns = {"ftdo_jax.spatial (vmap)": jax.jit(jax.vmap(own)), "ftdo_jax.spatial (soa)": soa_fn}
    try:
        from mujoco import mjx

        mx = mjx.put_model(mj, impl="jax")

        def mjx_fn(qi, dqi):
            dd = mjx.make_data(mx, impl="jax").replace(qpos=qi + mx.qpos0, qvel=dqi)
            dd = mjx.kinematics(mx, dd)
            dd = mjx.com_pos(mx, dd)
            dd = mjx.crb(mx, dd)
            dd = mjx.com_vel(mx, dd)
            dd = mjx.rne(mx, dd)
            return mjx.full_m(mx, dd), dd.qfrc_bias

        fns["mujoco-mjx (vmap)"] = jax.jit(jax.vmap(mjx_fn))
    except ImportError as exc:
        rows["mujoco-mjx (vmap)"] = {"skipped": f"not installed ({exc})"}

    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(q, dq))
        compile_s = time.perf_counter() - t0
        sec, out = _time(fn, q, dq)
        m_out, b_out = soa.tree_unbatch(out, b) if fn is soa_fn else out  # outside the timing
        err = max(max(float(np.abs(np.asarray(m_out[k]) - want[k][0]).max()),
                      float(np.abs(np.asarray(b_out[k]) - want[k][1]).max())) for k in range(4))
        rows[name] = {"ns_per_sample": sec / b * 1e9, "first_call_s": compile_s,
                      "max_abs_error_vs_mujoco_c": err}
    result = {"arm": ARM, "n_joints": n, "batch": b, "dtype": "float64", "repeats": REPEATS,
              "jax": jax.__version__, "mujoco": mujoco.__version__,
              "machine": platform.processor() or platform.machine(),
              "cpu_count": os.cpu_count(), "backends": rows}
    for name, r in rows.items():
        if "skipped" in r:
            print(f"{name:28s} {r['skipped']}")
        else:
            print(f"{name:28s} {r['ns_per_sample']:10.0f} ns/sample (M + bias)   first call "
                  f"{r['first_call_s']:.1f} s   max |error| vs MuJoCo C {r['max_abs_error_vs_mujoco_c']:.1e}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
