"""B-FTTC + FTDO on a spatial 6-joint arm loaded from its URDF: the UR5 of example-robot-data.

The arm is ``ftdo_jax.load_arm("ur5")`` (MuJoCo parses the URDF; the dynamics
are :mod:`ftdo_jax.spatial`'s). The gains are the paper's, put on six joints
by :meth:`ftdo_jax.Gains.for_joints`; the reference is the arm's own
(:func:`ftdo_jax.spatial.spatial_reference`: each joint's amplitude around the
home pose); the force is the paper's, in the horizontal plane at the tool.

Run ``python experiments/spatial_example.py [--out DIR]`` (needs
``pip install '.[robots]'``). It writes ``spatial_ur5.png`` (joint errors,
torques, ω and ω̂ of one run) and ``spatial_ur5.json`` (the numbers quoted in
docs/spatial.md).
"""

from __future__ import annotations

import argparse
import json
import os

ARM = "ur5"
START_OFFSET = 0.1   # q0 = home + this, every joint [rad]; at rest
T_FINAL = 3.0        # [s]
DT = 1e-3            # RK4 step [s]
SAVE_EVERY = 5
OUT = os.path.join("docs", "figures")


def run(out: str = OUT) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax import Gains, fixed_time_bounds, load_arm, simulate
    from ftdo_jax.metrics import trajectory_metrics
    from ftdo_jax.plotting import plot_trajectory
    from ftdo_jax.reference import default_reference

    arm = load_arm(ARM)
    n = arm.n_joints
    gains = Gains().for_joints(n)
    t5 = float(fixed_time_bounds(gains).T5)
    q0 = jnp.asarray(arm.home) + START_OFFSET
    tr = simulate(arm, gains, q0, reference=default_reference(arm), t_final=T_FINAL, dt=DT,
                  save_every=SAVE_EVERY)
    os.makedirs(out, exist_ok=True)
    png = plot_trajectory(tr, os.path.join(out, f"spatial_{ARM}.png"),
                          title=f"{ARM.upper()} ({n} joints, URDF), B-FTTC + FTDO, "
                                f"q0 = home + {START_OFFSET} rad", t5=t5)
    e = np.abs(np.asarray(tr.q - tr.q_ref))
    after = np.asarray(tr.t) > t5
    m = trajectory_metrics(tr)
    summary = {"arm": ARM, "n_joints": n, "joints": list(arm.joint_names),
               "end_effector": arm.end_effector, "home": list(arm.home),
               "amplitude": list(arm.amplitude), "q0_offset": START_OFFSET, "t_final": T_FINAL,
               "dt": DT, "dtype": "float64", "T5": t5,
               "max_error_after_T5": float(e[after].max()),
               "convergence_time": float(m.convergence_time),
               "peak_torque": float(np.abs(np.asarray(tr.tau)).max()),
               "diverged": bool(tr.diverged), "figure": png}
    with open(os.path.join(out, f"spatial_{ARM}.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=OUT)
    s = run(p.parse_args(argv).out)
    print(f"{s['arm']}: {s['n_joints']} joints, T5 {s['T5']:.4g} s, max |e| after T5 "
          f"{s['max_error_after_T5']:.3g} rad, convergence {s['convergence_time']:.3g} s, "
          f"peak |tau| {s['peak_torque']:.4g} N m -> {s['figure']}")
    return 1 if s["diverged"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
