"""Performance metrics of a trajectory.

All integrals use the rectangle rule over the recorded samples (spacing h),
so the online accumulators of a study can reproduce them exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

DEFAULT_TOL = 1e-3  # rad


class Metrics(NamedTuple):
    """Scalar metrics of one rollout.

    Attributes:
      convergence_time: the last sample time at which max_j |e1_j| > tol [s];
        0 if never, +inf if the error still exceeds tol at the final sample.
      rmse: √(mean over samples and joints of e1²) [rad].
      iae: ∫ Σ_j |e1_j| dt [rad s].
      ise: ∫ ‖e1‖² dt [rad² s].
      peak_torque: max over samples and joints of |τ| [N m].
      chattering: Σ_k Σ_j |τ_{k+1} − τ_k| / t_final, mean |Δτ| per second [N m/s].
      observer_rms: √(mean over samples with t ≥ t_obs, and joints, of
        (ω̂ − ω)²) [rad/s²].
    """

    convergence_time: float
    rmse: float
    iae: float
    ise: float
    peak_torque: float
    chattering: float
    observer_rms: float


def convergence_time(t, e1, tol=DEFAULT_TOL):
    """Last time max_j |e1_j| exceeds ``tol``; 0 if never, +inf at the end."""
    over = jnp.max(jnp.abs(e1), axis=-1) > tol
    idx = jnp.arange(t.shape[0])
    last = jnp.max(jnp.where(over, idx, -1))
    tc = jnp.where(last < 0, 0.0, t[jnp.maximum(last, 0)])
    return jnp.where(last == t.shape[0] - 1, jnp.inf, tc)


def trajectory_metrics(traj, tol=DEFAULT_TOL, t_obs=0.0) -> Metrics:
    """The :class:`Metrics` of a :class:`~ftdo_jax.simulate.Trajectory`.

    Args:
      traj: a trajectory (time-leading arrays).
      tol: convergence tolerance on max_j |e1_j| [rad].
      t_obs: observer error is measured on samples with t ≥ t_obs (e.g. T4).
    """
    t = traj.t
    h = t[1] - t[0]
    e1 = traj.q - traj.q_ref
    rect = slice(0, -1)  # samples 0 … N−1 weigh h each
    iae = h * jnp.sum(jnp.abs(e1[rect]))
    ise = h * jnp.sum(e1[rect] ** 2)
    rmse = jnp.sqrt(jnp.mean(e1**2))
    peak = jnp.max(jnp.abs(traj.tau))
    chat = jnp.sum(jnp.abs(jnp.diff(traj.tau, axis=0))) / (t[-1] - t[0])
    mask = (t >= t_obs)[:, None]
    err2 = jnp.where(mask, (traj.omega_hat - traj.omega) ** 2, 0.0)
    count = jnp.maximum(jnp.sum(mask) * traj.omega.shape[-1], 1)
    obs = jnp.sqrt(jnp.sum(err2) / count)
    return Metrics(convergence_time(t, e1, tol), rmse, iae, ise, peak, chat, obs)
