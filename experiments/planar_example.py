"""B-FTTC + FTDO on a 3-link planar arm: the paper's two links and a wrist.

The arm is :func:`ftdo_jax.planar.default_planar_arm` (3): Table 1's links
followed by a 0.30 kg, 0.10 m wrist; its dynamics come from the Lagrangian by
autodiff (:mod:`ftdo_jax.planar`). The gains are the paper's, put on three
joints by :meth:`ftdo_jax.Gains.for_joints` (scalars unchanged; κ4 = (100,
1000) becomes (100, 1000, 1000)). The disturbance is the paper's end-effector
force f(t) = [0.2 sin t, 0.2 cos t].

Run ``ftdo planar-example [--out DIR]``. It writes

- ``planar_run.png``: tracking, error, torque, ω and ω̂ of one run;
- ``planar_arm.png``: the arm drawn at a few instants, and the tip's path;
- ``planar_starts.png``: max_j |e1_j| from several initial states, with T5;
- ``planar_energy.png``: energy of the unforced arm released from rest (RK4);
- ``planar_summary.json``: the numbers quoted in docs/planar.md.
"""

from __future__ import annotations

import math
import os

import numpy as np

# --------------------------------------------------------------------------- settings

ARM_SPEC = "planar:3"
#: q_d(t) = offset + amplitude · sin(frequency · t + phase), per joint: the
#: paper's [sin t, cos t] on the first two joints, and the wrist at 2 rad/s.
REFERENCE = dict(amplitude=(1.0, 1.0, 0.5), frequency=(1.0, 1.0, 2.0),
                 phase=(0.0, math.pi / 2, 0.0), offset=(0.0, 0.0, 0.0))
Q0 = (0.2, 0.2, 0.2)                  # the run of planar_run.png [rad]
N_STARTS = 8                          # initial states of planar_starts.png
START_SPREAD = (1.5, 2.0)             # q0 ~ U(−1.5, 1.5) rad, q̇0 ~ U(−2, 2) rad/s
SEED = 0
T_FINAL = 5.0                         # horizon [s]
SNAPSHOTS = (0.0, 0.1, 0.2, 0.4, 1.0, 2.0, 3.0, 4.0)   # instants drawn in planar_arm.png [s]
TOL = 1e-3                            # convergence tolerance on max_j |e1_j| [rad]
ENERGY_SWING = 0.5                    # released at rest, ±0.5 rad from hanging straight down
ENERGY_T_FINAL, ENERGY_DT = 10.0, 5e-4  # [s]
N_CHECK_STATES = 20                   # random states of the n = 2 closed-form check
OUT = os.path.join("results", "planar")


def example_reference(n_joints: int):
    """The example's reference on ``n_joints`` joints."""
    from ftdo_jax.reference import SinusoidReference

    return SinusoidReference(**REFERENCE).for_joints(n_joints)


def initial_states(n_joints: int, n_starts: int = N_STARTS, seed: int = SEED):
    """(q0, q̇0), each (n_starts, n_joints): the first is (Q0, 0), the rest uniform."""
    rng = np.random.default_rng(seed)
    qs, dqs = START_SPREAD
    q0 = rng.uniform(-qs, qs, (n_starts, n_joints))
    dq0 = rng.uniform(-dqs, dqs, (n_starts, n_joints))
    q0[0] = np.resize(np.asarray(Q0), n_joints)
    dq0[0] = 0.0
    return q0, dq0


def run_example(s, *, n_starts: int = N_STARTS, dtype=np.float64) -> dict:
    """Simulate the example (one run and ``n_starts`` initial states) for loop settings ``s``.

    Returns a dict with the trajectories (``traj``, ``starts``) and the
    summary numbers (``summary``).
    """
    import jax

    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.gains import Gains
    from ftdo_jax.metrics import trajectory_metrics
    from ftdo_jax.simulate import simulate

    n = s.arm.n_joints
    ref = s.reference if s.reference is not None else example_reference(n)
    bounds = fixed_time_bounds(s.gains) if isinstance(s.gains, Gains) else None
    t_obs = float(bounds.T4) if bounds is not None else 0.0

    def one(q0, dq0):
        return simulate(s.arm, s.gains, q0, dq0, t_final=s.t_final, dt=s.dt,
                        controller=s.controller, eps=s.eps, reference=ref,
                        disturbance=s.disturbance)

    q0s, dq0s = initial_states(n, n_starts)
    starts = jax.vmap(one)(np.asarray(q0s, dtype), np.asarray(dq0s, dtype))
    traj = jax.tree_util.tree_map(lambda x: x[0], starts)
    metrics = jax.vmap(lambda tr: trajectory_metrics(tr, tol=TOL, t_obs=t_obs))(starts)
    e = np.abs(np.asarray(starts.q) - np.asarray(starts.q_ref)).max(axis=-1)  # (S, T)
    t = np.asarray(traj.t)
    summary = {
        "arm": {k: np.asarray(getattr(s.arm, k)).tolist() for k in ("mass", "length", "com",
                                                                     "inertia", "g")},
        "controller": s.controller, "t_final": s.t_final, "dt": s.dt, "eps": s.eps,
        "dtype": np.dtype(dtype).name, "tol": TOL,
        "gains": {k: np.asarray(v).tolist() for k, v in vars(s.gains).items()},
        "bounds": ({k: float(v) for k, v in bounds._asdict().items()} if bounds is not None
                   else None),
        "run": {"q0": q0s[0].tolist(), "dq0": dq0s[0].tolist(),
                **{k: float(v[0]) for k, v in metrics._asdict().items()}},
        "starts": {
            "n": n_starts, "seed": SEED, "spread": START_SPREAD,
            "convergence_time": np.asarray(metrics.convergence_time).tolist(),
            "diverged": np.asarray(starts.diverged).tolist(),
            "peak_torque": np.asarray(metrics.peak_torque).tolist(),
        },
    }
    if bounds is not None:
        after = t >= float(bounds.T5)
        summary["starts"]["max_error_after_T5"] = float(e[:, after].max()) if after.any() else None
        summary["starts"]["all_within_T5"] = bool(
            np.all(np.asarray(metrics.convergence_time) <= float(bounds.T5))
            and not np.any(np.asarray(starts.diverged))
        )
    return {"traj": traj, "starts": starts, "errors": e, "summary": summary, "bounds": bounds,
            "reference": ref}


def energy_check(arm):
    """Release ``arm`` at rest ENERGY_SWING rad from hanging; energy over ENERGY_T_FINAL s.

    Returns (t, T, V, V_hang, summary): the drift is measured relative to
    the energy of the motion, E(0) − V(hanging straight down).
    """
    import jax.numpy as jnp

    from ftdo_jax.arm import potential_energy
    from ftdo_jax.planar import unforced_energy

    n = arm.n_joints
    hang = jnp.zeros(n).at[0].set(-jnp.pi / 2)
    q0 = hang + ENERGY_SWING * jnp.asarray([(-1.0) ** i for i in range(n)])
    t, _, T, V, div = unforced_energy(arm, q0, t_final=ENERGY_T_FINAL, dt=ENERGY_DT,
                                      save_every=20)
    T, V = np.asarray(T), np.asarray(V)
    v_hang = float(potential_energy(arm, hang))
    E = T + V
    swing = E[0] - v_hang
    summary = {"q0": np.asarray(q0).tolist(), "t_final": ENERGY_T_FINAL, "dt": ENERGY_DT,
               "swing_energy": float(swing), "max_kinetic": float(T.max()),
               "max_relative_drift": float(np.max(np.abs(E - E[0])) / swing),
               "diverged": bool(div)}
    return np.asarray(t), T, V, v_hang, summary


def two_link_check(n_states: int = N_CHECK_STATES, seed: int = SEED) -> dict:
    """max |·| of PlanarArm(2) − TwoLinkArm for M, C, G, J at random states (eqs. 42–45)."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax.arm import TwoLinkArm, coriolis_matrix, gravity_vector, jacobian, mass_matrix
    from ftdo_jax.planar import PlanarArm

    two = TwoLinkArm()
    pa = PlanarArm.from_two_link(two)
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.uniform(-np.pi, np.pi, (n_states, 2)))
    dq = jnp.asarray(rng.uniform(-3, 3, (n_states, 2)))

    def diff(x, v):
        return {k: jnp.max(jnp.abs(f(pa, x, v) - f(two, x, v))) for k, f in (
            ("M", lambda a, x, v: mass_matrix(a, x)), ("C", coriolis_matrix),
            ("G", lambda a, x, v: gravity_vector(a, x)), ("J", lambda a, x, v: jacobian(a, x)))}

    d = jax.jit(jax.vmap(diff))(q, dq)
    return {"n_states": n_states, **{k: float(jnp.max(v)) for k, v in d.items()}}


# --------------------------------------------------------------------------- figures


def plot_energy(t, T, V, v_hang, path, *, n_joints: int) -> str:
    """Kinetic and potential energy of the released arm, and the relative drift of T + V."""
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    E = T + V
    swing = E[0] - v_hang
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(t, T, label="T")
    ax[0].plot(t, V - v_hang, label=r"V − V$_{hang}$")
    ax[0].plot(t, E - v_hang, "k", lw=1, label="T + V − V$_{hang}$")
    ax[0].set_ylabel("energy [J]")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, (E - E[0]) / swing, "k", lw=1)
    ax[1].set_ylabel(r"(E − E$_0$) / (E$_0$ − V$_{hang}$)")
    ax[1].set_xlabel("t [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"{n_joints}-link arm released at rest, τ = 0 (RK4, dt = {ENERGY_DT:g} s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)



def plot_arm(arm, traj, reference, path, snapshots=SNAPSHOTS) -> str:
    """The arm drawn at ``snapshots`` and the tip's path against the desired tip path."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax.planar import end_effector, joint_positions
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    t = np.asarray(traj.t)
    q = np.asarray(traj.q)
    tip = np.asarray(jax.vmap(lambda x: end_effector(arm, x))(jnp.asarray(q)))
    qd = np.asarray(jax.vmap(reference)(jnp.asarray(t)))
    tip_d = np.asarray(jax.vmap(lambda x: end_effector(arm, x))(jnp.asarray(qd)))
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    ax.plot(tip_d[:, 0], tip_d[:, 1], "k--", lw=1, label="desired tip path")
    ax.plot(tip[:, 0], tip[:, 1], color="C3", lw=1.2, label="tip path")
    cmap = plt.get_cmap("viridis")
    for i, ts in enumerate(snapshots):
        k = int(np.argmin(np.abs(t - ts)))
        p = np.asarray(joint_positions(arm, jnp.asarray(q[k])))
        c = cmap(i / max(len(snapshots) - 1, 1))
        ax.plot(p[:, 0], p[:, 1], "-o", color=c, lw=2, ms=3, label=f"t = {t[k]:.2g} s")
    ax.plot([0], [0], "ks", ms=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]  (gravity along −y)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{arm.n_joints}-link planar arm, B-FTTC + FTDO")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def plot_starts(t, errors, path, *, t5=None, tol=TOL) -> str:
    """max_j |e1_j|(t) from each initial state (log scale), with T5 and the tolerance."""
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, e in enumerate(errors):
        ax.semilogy(t, np.maximum(e, 1e-12), lw=1, color=f"C{i % 10}")
    ax.axhline(tol, color="k", ls="--", lw=1, label=f"tol = {tol:g} rad")
    if t5 is not None:
        ax.axvline(t5, color="k", ls=":", lw=1, label=f"$T_5$ = {t5:.3g} s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\max_j |e_{1,j}|$ [rad]")
    ax.set_title(f"{len(errors)} initial states")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


# --------------------------------------------------------------------------- command


def register(sub, common) -> None:
    """Add ``ftdo planar-example``."""
    from ftdo_jax.commands import add_loop_options

    p = sub.add_parser(
        "planar-example", parents=[common],
        help="B-FTTC + FTDO on a 3-link planar arm (the paper's links and a wrist), with figures",
        description="Simulate the 3-link planar example (or another --arm) from several "
                    "initial states and write its figures and a JSON summary.",
    )
    add_loop_options(p, t_final=T_FINAL, arm=ARM_SPEC)
    p.add_argument("--out", metavar="DIR", default=OUT, help=f"output folder (default {OUT})")
    p.add_argument("--n-starts", type=int, default=N_STARTS,
                   help=f"number of initial states (default {N_STARTS})")
    p.set_defaults(func=run, arm=ARM_SPEC)


def run(args) -> int:
    from ftdo_jax import held_warnings, validate
    from ftdo_jax.commands import resolve_loop, tables
    from ftdo_jax.config import load_toml
    from ftdo_jax.errors import ConfigError
    from ftdo_jax.plotting import plot_trajectory

    # ---- everything is checked before anything runs or is written
    validate.integer("n_starts", args.n_starts, lo=1, hi=4096)
    validate.output_dir("out", args.out, create_parents=args.out == OUT)
    s = resolve_loop(args, t_final_default=T_FINAL)
    validate.unused(load_toml(args.config, tables(args)) if args.config else {},
                    {"simulation": (("q0", "dq0", "save_every"), "the example draws its own "
                                    "initial states and keeps every sample")},
                    "ftdo planar-example")
    if not (args.config and "reference" in load_toml(args.config, tables(args))):
        s = type(s)({**s, "reference": None})  # the example's reference unless a config sets one
    dtype = np.float64 if args.dtype == "float64" else np.float32
    validate.check_resources(n_steps=s.n_steps, n_samples=args.n_starts,
                             n_joints=s.arm.n_joints, itemsize=np.dtype(dtype).itemsize,
                             stored_samples=s.n_steps + 1, name="t_final", value=s.t_final)
    from ftdo_jax.planar import PlanarArm

    if not isinstance(s.arm, PlanarArm):
        raise ConfigError("arm", args.arm, "ftdo planar-example draws a planar chain; allowed: "
                          "planar:N or a FILE.toml with kind = 'planar'")
    held_warnings.ready()
    from ftdo_jax import outdir

    outdir.hold(args.out)  # one writer per folder, to the end of the run
    res = run_example(s, n_starts=args.n_starts, dtype=dtype)
    summary = res["summary"]
    t5 = float(res["bounds"].T5) if res["bounds"] is not None else None
    files = [
        plot_trajectory(res["traj"], os.path.join(args.out, "planar_run.png"),
                        title=f"{s.arm.n_joints}-link planar arm, {s.controller}, "
                              f"q0 = {summary['run']['q0']}", t5=t5),
        plot_arm(s.arm, res["traj"], res["reference"], os.path.join(args.out, "planar_arm.png")),
        plot_starts(np.asarray(res["traj"].t), res["errors"],
                    os.path.join(args.out, "planar_starts.png"), t5=t5),
    ]
    t_e, T_e, V_e, v_hang, summary["energy"] = energy_check(s.arm)
    files.append(plot_energy(t_e, T_e, V_e, v_hang, os.path.join(args.out, "planar_energy.png"),
                             n_joints=s.arm.n_joints))
    summary["two_link_check"] = two_link_check()
    path = os.path.join(args.out, "planar_summary.json")
    with open(path, "w") as fh:
        fh.write(validate.dumps(summary, indent=2))
    files.append(path)
    _print_summary(summary)
    for f in files:
        print(f"  wrote {f}")
    st = summary["starts"]
    if any(st["diverged"]):
        import sys

        print("ftdo: a rollout of the planar example diverged", file=sys.stderr)
        return 1
    return 0


def _print_summary(sm: dict) -> None:
    n = len(sm["arm"]["mass"])
    print(f"{n}-link planar arm, {sm['controller']}, t_final {sm['t_final']} s, dt {sm['dt']} s, "
          f"eps {sm['eps']}, {sm['dtype']}")
    r = sm["run"]
    print(f"  run q0 = {r['q0']}: convergence {r['convergence_time']:.4g} s, "
          f"rmse {r['rmse']:.4g} rad, peak torque {r['peak_torque']:.4g} N m, "
          f"observer rms {r['observer_rms']:.4g} rad/s^2")
    st = sm["starts"]
    ct = np.asarray(st["convergence_time"])
    print(f"  {st['n']} initial states: convergence {ct.min():.4g} … {ct.max():.4g} s, "
          f"diverged {sum(st['diverged'])}")
    if sm["bounds"] is not None:
        print(f"  T5 = {sm['bounds']['T5']:.4g} s; all within T5: {st['all_within_T5']}; "
              f"max error after T5: {st['max_error_after_T5']:.3g} rad")
    en = sm.get("energy")
    if en:
        print(f"  unforced arm, {en['t_final']} s at dt {en['dt']} s: max |E − E0| / (E0 − V_hang)"
              f" = {en['max_relative_drift']:.3g} (E0 − V_hang = {en['swing_energy']:.4g} J)")
    ck = sm.get("two_link_check")
    if ck:
        print(f"  planar:2 vs TwoLinkArm at {ck['n_states']} states: max |dM| {ck['M']:.2g}, "
              f"|dC| {ck['C']:.2g}, |dG| {ck['G']:.2g}, |dJ| {ck['J']:.2g}")
