"""Performance metrics of a trajectory.

All integrals use the rectangle rule over the recorded samples (spacing h),
so the online accumulators of a study can reproduce them exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_TOL = 1e-3  # rad

#: Start of the steady-state window of ``chattering_ss`` [s]: min T5 = T3 + T4
#: (eqs. 29, 37) of the paper's gains. Pass ``t_ss`` = T5 of other gains.
DEFAULT_T_SS = 1.745

#: Units of the fields of :class:`Metrics`.
UNITS = {
    "convergence_time": "s", "rmse": "rad", "iae": "rad s", "ise": "rad^2 s",
    "peak_torque": "N m", "chattering": "N m/s", "chattering_ss": "N m/s",
    "observer_rms": "rad/s^2", "rmse_ss": "rad",
}


class Metrics(NamedTuple):
    """Scalar metrics of one rollout (or arrays of them, for a batch).

    ``str(m)`` gives one line per metric with its unit; ``m.to_dict()`` gives
    plain Python floats (lists for a batch).

    Attributes:
      convergence_time: the last sample time at which max_j |e1_j| > tol [s];
        0 if never, +inf if the error still exceeds tol at the final sample.
      rmse: √(mean over samples and joints of e1²) [rad].
      iae: ∫ Σ_j |e1_j| dt [rad s].
      ise: ∫ ‖e1‖² dt [rad² s].
      peak_torque: max over samples and joints of |τ| [N m].
      chattering: Σ_k Σ_j |τ_{k+1} − τ_k| / t_final, mean |Δτ| per second over
        the whole run [N m/s]; it includes the initial transient, so it
        depends on the horizon.
      observer_rms: √(mean over samples with t ≥ t_obs, and joints, of
        (ω̂ − ω)²) [rad/s²]; NaN when no sample has t ≥ t_obs.
      chattering_ss: the same sum over the steady state only, the steps
        whose start t_k ≥ t_ss, divided by their duration [N m/s]; NaN when
        no step starts at t ≥ t_ss.
      rmse_ss: √(mean over the samples with t_k ≥ t_ss, and joints, of e1²),
        the steady-state residual error [rad]; NaN when no sample has t_k ≥ t_ss.

    A metric whose window holds no sample is NaN (None in JSON), never 0, and
    :func:`warn_empty_windows` says so in one line.
    """

    convergence_time: float
    rmse: float
    iae: float
    ise: float
    peak_torque: float
    chattering: float
    observer_rms: float
    chattering_ss: float
    rmse_ss: float = 0.0

    def to_dict(self) -> dict:
        """The metrics as a dict of Python floats (nested lists for a batch)."""
        out = {}
        for k, v in self._asdict().items():
            a = np.asarray(v, dtype=float)
            out[k] = float(a) if a.ndim == 0 else a.tolist()
        return out

    def __str__(self) -> str:
        lines = []
        for k, v in self.to_dict().items():
            val = f"{v:.6g}" if isinstance(v, float) else str(np.round(np.asarray(v), 6).tolist())
            lines.append(f"{k:<17} {val:>12} {UNITS[k]}")
        return "\n".join(lines)


#: The metrics measured over a window, and the window each is measured over.
WINDOWED = {"observer_rms": "t_obs", "chattering_ss": "t_ss", "rmse_ss": "t_ss"}


def empty_windows(t, t_obs, t_ss) -> tuple:
    """The :data:`WINDOWED` metrics whose window holds no sample of the sample
    times ``t`` (a concrete (N + 1,) array): ``observer_rms`` when no t_k ≥
    t_obs, ``chattering_ss`` when no step starts at t_k ≥ t_ss (k < N),
    ``rmse_ss`` when no t_k ≥ t_ss. These metrics read NaN."""
    t = np.asarray(t)
    out = []
    if not np.any(t >= t_obs):
        out.append("observer_rms")
    if not np.any(t[:-1] >= t_ss):
        out.append("chattering_ss")
    if not np.any(t >= t_ss):
        out.append("rmse_ss")
    return tuple(out)


def warn_empty_windows(t, t_obs, t_ss, *, depth: int = 1) -> tuple:
    """Warn in one line (an :class:`~ftdo_jax.errors.InputWarning`) naming the
    metrics that :func:`empty_windows` finds empty, which read NaN; returns them.

    The library (:func:`trajectory_metrics`, :func:`ftdo_jax.study.run_study`)
    and the ``ftdo`` commands issue this same line."""
    from ftdo_jax.errors import warn

    empty = empty_windows(t, t_obs, t_ss)
    if empty:
        t_end = float(np.asarray(t)[-1])
        starts = {"t_obs": float(t_obs), "t_ss": float(t_ss)}
        why = "; ".join(
            f"{' and '.join(k for k in empty if WINDOWED[k] == w)} from t >= {w} = "
            f"{starts[w]:.4g} s" for w in dict.fromkeys(WINDOWED[k] for k in empty))
        warn(f"the run ends at t = {t_end:.4g} s, before a sample of the windows of {why}: "
             "they read NaN (null in JSON); a longer horizon measures them", depth=depth + 1)
    return empty


def convergence_time(t, e1, tol=DEFAULT_TOL):
    """Last time max_j |e1_j| exceeds ``tol``; 0 if never, +inf at the end."""
    over = jnp.max(jnp.abs(e1), axis=-1) > tol
    idx = jnp.arange(t.shape[0])
    last = jnp.max(jnp.where(over, idx, -1))
    tc = jnp.where(last < 0, 0.0, t[jnp.maximum(last, 0)])
    return jnp.where(last == t.shape[0] - 1, jnp.inf, tc)


def trajectory_metrics(traj, tol=DEFAULT_TOL, t_obs=0.0, t_ss=DEFAULT_T_SS) -> Metrics:
    """The :class:`Metrics` of a :class:`~ftdo_jax.simulate.Trajectory`.

    Args:
      traj: a trajectory (time-leading arrays).
      tol: convergence tolerance on max_j |e1_j| [rad].
      t_obs: observer error is measured on samples with t ≥ t_obs (e.g. T4).
      t_ss: steady-state chattering is measured on the steps that start at
        t ≥ t_ss, and the steady-state error on the samples at t ≥ t_ss (e.g.
        T5; default :data:`DEFAULT_T_SS`, the paper gains' T5).

    Example:
      >>> import jax.numpy as jnp
      >>> from ftdo_jax import Gains, TwoLinkArm, simulate, trajectory_metrics
      >>> traj = simulate(TwoLinkArm(), Gains(), jnp.array([0.2, 0.2]), t_final=0.3)
      >>> m = trajectory_metrics(traj)
      >>> m.to_dict()["peak_torque"] > 0
      True
    """
    from ftdo_jax.tracing import is_concrete

    if is_concrete(traj.t) and np.ndim(traj.t) == 1:
        warn_empty_windows(traj.t, t_obs, t_ss)
    return _trajectory_metrics(traj, tol, t_obs, t_ss)


@jax.jit
def _trajectory_metrics(traj, tol, t_obs, t_ss) -> Metrics:
    # one program per trajectory shape: op by op, the ~30 operations here would
    # each compile on their own the first time (ftdo bench --compile)
    t = traj.t
    h = t[1] - t[0]
    e1 = traj.q - traj.q_ref
    rect = slice(0, -1)  # samples 0 … N−1 weigh h each
    iae = h * jnp.sum(jnp.abs(e1[rect]))
    ise = h * jnp.sum(e1[rect] ** 2)
    rmse = jnp.sqrt(jnp.mean(e1**2))
    peak = jnp.max(jnp.abs(traj.tau))
    dtau = jnp.sum(jnp.abs(jnp.diff(traj.tau, axis=0)), axis=-1)  # (N,), step k -> k+1
    chat = jnp.sum(dtau) / (t[-1] - t[0])
    in_ss = t[:-1] >= t_ss
    chat_ss = _or_nan(jnp.sum(in_ss), jnp.sum(jnp.where(in_ss, dtau, 0.0))
                      / (jnp.maximum(jnp.sum(in_ss), 1) * h))
    mask = (t >= t_obs)[:, None]
    err2 = jnp.where(mask, (traj.omega_hat - traj.omega) ** 2, 0.0)
    count = jnp.sum(mask) * traj.omega.shape[-1]
    obs = _or_nan(count, jnp.sqrt(jnp.sum(err2) / jnp.maximum(count, 1)))
    steady = (t >= t_ss)[:, None]
    rmse_ss = _or_nan(jnp.sum(steady), jnp.sqrt(jnp.sum(jnp.where(steady, e1**2, 0.0))
                                                / jnp.maximum(jnp.sum(steady) * e1.shape[-1], 1)))
    return Metrics(convergence_time(t, e1, tol), rmse, iae, ise, peak, chat, obs, chat_ss,
                   rmse_ss)


def _or_nan(count, value):
    """``value``, or NaN where its window's sample ``count`` is 0 (a window
    that holds no sample has no mean)."""
    return jnp.where(count > 0, value, jnp.nan)
