"""The controller's period against the steady state: the period figure of ``ftdo reproduce``.

For the paper's gains (B-FTTC + FTDO, the paper's disturbance and reference,
q(0) of reproduce's first case) the controller runs sampled
(:mod:`ftdo_jax.sampled`) at periods from 0.1 ms to 10 ms, each a whole
number of plant steps at dt = 0.1 ms: true velocity, no delay, no encoder,
no torque limit, so that only the period differs from the paper's loop. All
periods run as one batch in one compiled program (the per-sample numbers of
:class:`~ftdo_jax.sampled.TickParams`); the continuous loop at the same dt
runs beside it as the reference. Per period, after t_ss = min T5:

- ``band``: max over t ≥ t_ss of max_j |e1_j| [rad], the residual error band;
- ``rmse``: √(mean over t ≥ t_ss and joints of e1²) [rad];
- ``chattering_ss``: the steady-state chattering of :mod:`ftdo_jax.metrics`
  (Σ_j |τ_k − τ_{k−1}| over the steps from t ≥ t_ss, per second) [N m/s];
- ``stable``: not diverged and ``band`` < ``BAND_BOUND``;
- ``smooth``: stable and ``chattering_ss`` at most ``CHATTER_FACTOR`` times
  the continuous loop's (no limit cycle at the tick).

``largest_stable_period_s`` (``largest_smooth_period_s``) is the largest
period of the grid up to which every period is stable (smooth);
``euler_limit_period_s`` = 2/ρ is where the explicit Euler step of the
controller state loses linear stability (ρ the loop's fastest linear rate,
:func:`ftdo_jax.stability.fastest_rate`). ``ftdo reproduce`` writes
``sampled.json`` and ``fig_period.png`` (:func:`write_period_outputs`).
"""

from __future__ import annotations

import json
from pathlib import Path

from ftdo_jax.validate import json_safe

# ----------------------------------------------------------------- settings
DT = 1e-4                       # s, plant step: the shortest period is one step
PERIODS = (1e-4, 1e-2)          # s, the grid's ends
N_PERIODS = 25                  # log-spaced points before rounding to whole steps
T_FINAL = 5.0                   # s, horizon; the steady state is t >= min T5
BAND_BOUND = 0.5                # rad, a band at or above this counts as unstable
CHATTER_FACTOR = 10.0           # chattering_ss above this times the continuous loop's: a limit cycle
Q0 = (0.2, 0.2)                 # rad, reproduce's first case
VELOCITIES = ("true", "difference")   # the law's velocity, one curve each
JSON_NAME = "sampled.json"
FIGURE_NAME = "fig_period.png"
# --------------------------------------------------------------------------


def period_steps(lo: float = PERIODS[0], hi: float = PERIODS[1], n: int = N_PERIODS, *,
                 dt: float = DT) -> tuple[int, ...]:
    """Plant steps per tick of a log-spaced grid of periods in [lo, hi]: each
    point rounded to a whole number (≥ 1) of steps of ``dt``, duplicates dropped."""
    import numpy as np

    from ftdo_jax.errors import ConfigError

    if not (0 < lo <= hi):
        raise ConfigError("periods", (lo, hi), "must satisfy 0 < lo <= hi [s]")
    grid = np.geomspace(lo / dt, hi / dt, n)
    return tuple(sorted({max(1, int(round(float(s)))) for s in grid}))


def steady_recorder(n_joints: int, dtype, *, t_ss: float, dt: float):
    """A :class:`~ftdo_jax.integrate.Recorder` (one sample) of the steady state
    t ≥ ``t_ss``: the largest |e1|, Σ e1², their count and the steady-state
    chattering (:func:`ftdo_jax.online.accumulate`)."""
    import jax.numpy as jnp

    from ftdo_jax.integrate import Recorder
    from ftdo_jax.online import accumulate, init_accumulator

    def init(y0):
        z = jnp.zeros((), dtype)
        return (z, z, jnp.zeros((), jnp.int32), init_accumulator(n_joints, dtype, ("ss_chatter",)))

    def update(state, s):
        band, sum_sq, count, acc = state
        e1 = s.y.q - s.out.q_ref
        late = s.t >= t_ss
        band = jnp.where(late, jnp.maximum(band, jnp.max(jnp.abs(e1))), band)
        sum_sq = jnp.where(late, sum_sq + jnp.sum(e1**2), sum_sq)
        count = count + late.astype(jnp.int32)
        acc = accumulate(acc, s.k, s.t, e1, s.out.tau, s.out.omega, s.out.omega_hat,
                         tol=0.0, t_obs=0.0, t_ss=t_ss)
        return band, sum_sq, count, acc

    def finalize(state, n_steps):
        band, sum_sq, count, acc = state
        rmse = jnp.sqrt(sum_sq / (jnp.maximum(count, 1).astype(dtype) * n_joints))
        chat = acc.ss_chatter / (jnp.maximum(acc.ss_count, 1).astype(dtype) * dt)
        return {"band": band, "rmse": rmse, "chattering_ss": chat}

    return Recorder(init, update, finalize)


def period_batch(steps, gains=None, *, velocity: str = "true", dt: float = DT,
                 t_final: float = T_FINAL, t_ss: float | None = None, q0=Q0, eps: float = 0.0,
                 layout: str = "soa") -> dict:
    """The sampled loop at periods ``steps``·dt, one batch in one compiled program.

    Args:
      steps: plant steps per tick, one per sample (None: the continuous loop,
        one sample).
      gains: B-FTTC/FTDO gains (default the paper's).
      velocity: the law's velocity (:class:`~ftdo_jax.sampled.ControlConfig`).
      dt, t_final: plant step and horizon [s].
      t_ss: start of the steady state [s] (default min T5 of ``gains``).
      q0: initial angles [rad]; q̇(0) = 0.
      eps: signed-power regularisation (0: the paper's exact form).
      layout: ``"soa"`` or ``"vmap"`` (:func:`ftdo_jax.batch.closed_loop_batch`).

    Returns:
      NumPy arrays, one entry per sample: ``band``, ``rmse``, ``chattering_ss``,
      ``diverged``, ``t_diverged`` and ``q_final`` (the angles at t_final).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax import Gains, TwoLinkArm, as_arrays, fixed_time_bounds
    from ftdo_jax.batch import closed_loop_batch
    from ftdo_jax.closed_loop import LoopArgs
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.disturbance import as_disturbance
    from ftdo_jax.reference import as_reference
    from ftdo_jax.sampled import ControlConfig, TickParams
    from ftdo_jax.simulate import check_settings

    gains = Gains() if gains is None else gains
    t_ss = float(fixed_time_bounds(gains).T5) if t_ss is None else float(t_ss)
    n_steps = check_settings(t_final, dt, 1, eps)
    dtype = jnp.result_type(float)
    arm = as_arrays(TwoLinkArm(), dtype)
    shared = (LoopArgs(arm, arm, as_arrays(gains, dtype), as_arrays(as_reference(None, 2), dtype),
                       as_arrays(as_disturbance(None), dtype)), jnp.asarray(q0, dtype))
    sampled = steps is not None
    if sampled:
        inputs = jnp.asarray(steps, jnp.int32)
        control, max_delay = ControlConfig(period=dt, velocity=velocity), 0
    else:
        inputs = jnp.zeros((1,), jnp.int32)
        control, max_delay = None, None

    def setup(k, sh):
        args, q = sh
        if sampled:
            inf = jnp.asarray(jnp.inf, dtype)
            args = args._replace(control=TickParams(k, jnp.zeros_like(k), jnp.zeros((), dtype),
                                                    inf, jnp.asarray(100.0, dtype)))
        return args, q, jnp.zeros_like(q)

    @jax.jit
    def run(inputs, shared):
        r = closed_loop_batch(get_controller("bfttc_ftdo"), eps, setup, inputs, shared,
                              recorder=steady_recorder(2, dtype, t_ss=t_ss, dt=dt), dt=dt,
                              n_steps=n_steps, layout=layout, model_is_plant=True,
                              control=control, max_delay=max_delay)
        return {**r.record, "diverged": r.diverged, "t_diverged": r.t_diverged,
                "q_final": r.y.q}

    return {k: np.asarray(v) for k, v in jax.block_until_ready(run(inputs, shared)).items()}


def period_study(gains=None, *, dt: float = DT, periods=PERIODS, n_periods: int = N_PERIODS,
                 t_final: float = T_FINAL, velocities=VELOCITIES, band_bound: float = BAND_BOUND,
                 chatter_factor: float = CHATTER_FACTOR, q0=Q0, eps: float = 0.0,
                 t_ss: float | None = None) -> dict:
    """The residual band, its RMS and the steady-state chattering against the period.

    Returns the content of ``sampled.json``: the settings, the grid
    (``period_s``, ``steps``), the continuous loop at the same dt
    (``continuous``), and per velocity estimate the per-period lists
    (``band_rad``, ``rmse_rad``, ``chattering_ss_Nm_s``, ``diverged``,
    ``stable``, ``smooth``) with ``largest_stable_period_s`` and
    ``largest_smooth_period_s`` (None: not even the shortest period is) and
    ``stable_over_whole_grid``; ``euler_limit_period_s`` = 2/ρ.
    """
    from ftdo_jax import Gains, fixed_time_bounds, gains_to_dict
    from ftdo_jax.stability import fastest_rate

    gains = Gains() if gains is None else gains
    t_ss = float(fixed_time_bounds(gains).T5) if t_ss is None else float(t_ss)
    steps = period_steps(*periods, n_periods, dt=dt)
    kw = dict(dt=dt, t_final=t_final, t_ss=t_ss, q0=q0, eps=eps)
    cont = period_batch(None, gains, **kw)
    report = {
        "settings": {
            "controller": "bfttc_ftdo", "paper_gains": gains_to_dict(gains) == gains_to_dict(Gains()),
            "gains": gains_to_dict(gains), "q0": list(q0),
            "dt": dt, "t_final": t_final, "t_ss": t_ss, "eps": eps, "band_bound_rad": band_bound,
            "delay_ticks": 0, "encoder_counts": None, "torque_limit": None,
            "reference": "q_d(t) = [sin t, cos t] rad",
            "disturbance": "f(t) = [0.2 sin t, 0.2 cos t] N at the end effector",
            "chatter_factor": chatter_factor,
            "stable": "not diverged and band < band_bound_rad",
            "smooth": "stable and chattering_ss <= chatter_factor * the continuous loop's",
            "largest_stable_period": "the largest period of the grid up to which every "
                                     "period is stable (smooth: likewise)",
        },
        "period_s": [s * dt for s in steps],
        "steps": list(steps),
        "continuous": {"band_rad": float(cont["band"][0]), "rmse_rad": float(cont["rmse"][0]),
                       "chattering_ss_Nm_s": float(cont["chattering_ss"][0]),
                       "diverged": bool(cont["diverged"][0])},
        "euler_limit_period_s": 2.0 / fastest_rate(gains, eps),
        "velocity": {},
    }

    def largest(flags):
        last = None
        for s, ok in zip(steps, flags, strict=True):
            if not ok:
                break
            last = s * dt
        return last

    for velocity in velocities:
        r = period_batch(steps, gains, velocity=velocity, **kw)
        stable = [bool(not d and b < band_bound) for d, b in zip(r["diverged"], r["band"],
                                                                 strict=True)]
        calm = chatter_factor * report["continuous"]["chattering_ss_Nm_s"]
        smooth = [bool(ok and c <= calm) for ok, c in zip(stable, r["chattering_ss"], strict=True)]
        report["velocity"][velocity] = {
            "band_rad": [float(x) for x in r["band"]],
            "rmse_rad": [float(x) for x in r["rmse"]],
            "chattering_ss_Nm_s": [float(x) for x in r["chattering_ss"]],
            "diverged": [bool(x) for x in r["diverged"]],
            "stable": stable,
            "smooth": smooth,
            "largest_stable_period_s": largest(stable),
            "stable_over_whole_grid": all(stable),
            "largest_smooth_period_s": largest(smooth),
        }
    return report


def period_figure(report: dict, path: Path) -> str:
    """Log–log: (a) the band and its RMS, (b) the steady-state chattering, against the period."""
    import numpy as np

    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    p_ms = 1e3 * np.asarray(report["period_s"])
    cont = report["continuous"]
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(12, 4.6))
    styles = {"true": ("C0", "-"), "difference": ("C1", "--")}
    for velocity, r in report["velocity"].items():
        color, ls = styles.get(velocity, ("C2", "-."))
        ok = np.asarray(r["stable"])
        band = np.asarray(r["band_rad"], float)
        rmse = np.asarray(r["rmse_rad"], float)
        chat = np.asarray(r["chattering_ss_Nm_s"], float)
        lab = f"{velocity} velocity"
        ax_a.loglog(p_ms, band, ls, color=color, marker="o", ms=3.5, label=f"max |e1|, {lab}")
        ax_a.loglog(p_ms, rmse, ls, color=color, marker="s", ms=3, alpha=0.55,
                    label=f"RMS e1, {lab}")
        ax_b.loglog(p_ms, chat, ls, color=color, marker="o", ms=3.5, label=lab)
        for ax, y in ((ax_a, band), (ax_b, chat)):
            if (~ok).any():
                ax.loglog(p_ms[~ok], np.where(np.isfinite(y[~ok]), y[~ok], np.nan), "x",
                          color="C3", ms=7, mew=1.6)
        largest = r["largest_stable_period_s"]
        if largest is not None:
            at_least = "≥ " if r["stable_over_whole_grid"] else ""
            for ax in (ax_a, ax_b):
                ax.axvline(1e3 * largest, color=color, ls=":", lw=1.4,
                           label=f"largest stable period, {velocity}: {at_least}{1e3 * largest:g} ms")
    euler = 1e3 * report["euler_limit_period_s"]
    for ax in (ax_a, ax_b):
        ax.axvline(euler, color="0.4", ls="--", lw=1,
                   label=f"Euler limit of the observer, 2/ρ = {euler:.3g} ms")
    bound = report["settings"]["band_bound_rad"]
    ax_a.axhline(bound, color="C3", ls="--", lw=1, label=f"stability bound {bound:g} rad")
    for ax, key in ((ax_a, "band_rad"), (ax_b, "chattering_ss_Nm_s")):
        if cont[key] is not None and cont[key] > 0:
            ax.axhline(cont[key], color="k", ls="-.", lw=1,
                       label=f"continuous loop: {cont[key]:.3g}")
        ax.set_xlabel("controller period [ms]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7.5, loc="best")
    s = report["settings"]
    ax_a.set_ylabel(f"error after T5 = {s['t_ss']:.3f} s [rad]")
    ax_a.set_title("(a) residual error band (max over t >= T5 of max_j |e1_j|) and RMS",
                   fontsize=9)
    ax_b.set_ylabel("steady-state chattering [N m/s]")
    ax_b.set_title("(b) chattering after T5 (chattering_ss)", fontsize=9)
    which = "paper's gains" if s["paper_gains"] else "given gains"
    fig.suptitle(f"B-FTTC+FTDO, {which}, sampled (ZOH, no delay, no encoder, no limit), "
                 f"plant RK4 dt = {1e3 * s['dt']:g} ms, {s['t_final']:g} s; "
                 "x: band or chattering of an unstable period", fontsize=9.5)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return str(path)


def write_period_outputs(out, gains=None, *, plots: bool = True, **kw) -> dict:
    """:func:`period_study` to ``out``/sampled.json, and (``plots``) its figure to
    ``out``/fig_period.png; returns the report (with ``figure`` when drawn)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = period_study(gains, **kw)
    if plots:
        report["figure"] = period_figure(report, out / FIGURE_NAME)
    (out / JSON_NAME).write_text(json.dumps(json_safe(report), indent=2, allow_nan=False) + "\n")
    return report


def period_summary(report: dict) -> str:
    """One line: the largest stable and smooth period per velocity estimate."""
    def ms(v):
        return "none" if v is None else f"{1e3 * v:g} ms"

    bound = report["settings"]["band_bound_rad"]
    parts = []
    for velocity, r in report["velocity"].items():
        at_least = ">= " if r["stable_over_whole_grid"] else ""
        parts.append(f"{velocity} velocity stable (band < {bound:g} rad) up to "
                     f"{at_least}{ms(r['largest_stable_period_s'])}, without a limit cycle up to "
                     f"{ms(r['largest_smooth_period_s'])}")
    return "; ".join(parts) + f" (Euler limit 2/rho = {ms(report['euler_limit_period_s'])})"
