"""Online accumulators of the metrics of :mod:`ftdo_jax.metrics`.

A study cannot keep trajectories (memory O(batch × steps)); instead the scan
carry holds an :class:`Accumulator` per sample, updated once per recorded
sample k = 0 … N (t_k = k h), and :func:`finalize` turns it into the same
:class:`~ftdo_jax.metrics.Metrics` that :func:`~ftdo_jax.metrics.trajectory_metrics`
computes from the full trajectory (same definitions, same rectangle rule; the
sums run in time order instead of XLA's reduction order, so the two agree to
rounding, ~1e-12 relative in float64):

    convergence_time = t_K, K the last k with max_j |e1_j| > tol
                       (0 if none, +inf if K = N)
    rmse             = √(Σ_{k≤N} Σ_j e1² / ((N+1) n))
    iae, ise         = h Σ_{k<N} Σ_j |e1|,   h Σ_{k<N} ‖e1‖²
    peak_torque      = max_{k≤N, j} |τ|
    chattering       = Σ_{1≤k≤N} Σ_j |τ_k − τ_{k−1}| / t_N
    observer_rms     = √(Σ_{t_k ≥ t_obs} Σ_j (ω̂ − ω)² / max(count, 1))
    chattering_ss    = Σ_{t_{k−1} ≥ t_ss} Σ_j |τ_k − τ_{k−1}| / (h · max(count_ss, 1))
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from ftdo_jax.metrics import DEFAULT_T_SS, Metrics


class Accumulator(NamedTuple):
    """Running sums of one rollout (all () except ``prev_tau`` (n,)).

    Attributes:
      last_over: index of the last sample with max_j |e1_j| > tol (−1: none).
      sum_abs, sum_sq: Σ_{k<N} Σ_j |e1| and Σ_{k<N} Σ_j e1² (the final sample
        is added to ``sum_sq_all`` only).
      sum_sq_all: Σ_{k≤N} Σ_j e1².
      peak: max |τ| so far.
      chatter: Σ_j |τ_k − τ_{k−1}| summed so far.
      prev_tau: τ of the previous sample.
      obs_sum, obs_count: Σ (ω̂ − ω)² and the number of terms with t_k ≥ t_obs.
      ss_chatter, ss_count: Σ_j |τ_k − τ_{k−1}| summed over the steps that
        start at t_{k−1} ≥ t_ss, and their number.
      prev_in_ss: whether the previous sample's time was ≥ t_ss.
    """

    last_over: Any
    sum_abs: Any
    sum_sq: Any
    sum_sq_all: Any
    peak: Any
    chatter: Any
    prev_tau: Any
    obs_sum: Any
    obs_count: Any
    ss_chatter: Any
    ss_count: Any
    prev_in_ss: Any


def init_accumulator(n_joints: int, dtype) -> Accumulator:
    """Empty sums for a rollout with ``n_joints`` joints."""
    z = jnp.zeros((), dtype)
    zi = jnp.zeros((), jnp.int32)
    return Accumulator(jnp.asarray(-1, jnp.int32), z, z, z, z, z, jnp.zeros(n_joints, dtype),
                       z, zi, z, zi, jnp.asarray(False))


def accumulate(acc: Accumulator, k, t, e1, tau, omega, omega_hat, *, tol, t_obs,
               last=False, t_ss=DEFAULT_T_SS) -> Accumulator:
    """Add sample k (time t) to ``acc``.

    Args:
      acc: the sums up to sample k − 1.
      k: () int sample index; t: () its time.
      e1: (n,) tracking error q − q_d; tau, omega, omega_hat: (n,).
      tol: convergence tolerance [rad]; t_obs: observer-error window start [s].
      t_ss: start of the steady-state chattering window [s] (default
        :data:`~ftdo_jax.metrics.DEFAULT_T_SS`).
      last: True for the final sample N (a bool or a traced () bool): it
        enters rmse, peak, chattering, convergence and observer error, not
        iae/ise.
    """
    over = jnp.max(jnp.abs(e1)) > tol
    a_abs = jnp.sum(jnp.abs(e1))
    a_sq = jnp.sum(e1**2)
    first = k == 0
    dtau = jnp.where(first, 0.0, jnp.sum(jnp.abs(tau - acc.prev_tau)))
    in_obs = t >= t_obs
    ss_step = jnp.logical_and(jnp.logical_not(first), acc.prev_in_ss)
    return Accumulator(
        last_over=jnp.where(over, jnp.asarray(k, jnp.int32), acc.last_over),
        sum_abs=jnp.where(last, acc.sum_abs, acc.sum_abs + a_abs),
        sum_sq=jnp.where(last, acc.sum_sq, acc.sum_sq + a_sq),
        sum_sq_all=acc.sum_sq_all + a_sq,
        peak=jnp.maximum(acc.peak, jnp.max(jnp.abs(tau))),
        chatter=acc.chatter + dtau,
        prev_tau=tau,
        obs_sum=acc.obs_sum + jnp.where(in_obs, jnp.sum((omega_hat - omega) ** 2), 0.0),
        obs_count=acc.obs_count + jnp.where(in_obs, e1.shape[-1], 0).astype(jnp.int32),
        ss_chatter=acc.ss_chatter + jnp.where(ss_step, dtau, 0.0),
        ss_count=acc.ss_count + ss_step.astype(jnp.int32),
        prev_in_ss=jnp.asarray(t >= t_ss),
    )


def finalize(acc: Accumulator, *, n_samples: int, h: float, n_joints: int) -> Metrics:
    """The :class:`Metrics` of a rollout with samples k = 0 … ``n_samples`` − 1
    (N = n_samples − 1) spaced ``h``."""
    dtype = acc.sum_sq.dtype
    N = n_samples - 1
    t_last = jnp.asarray(N, dtype) * jnp.asarray(h, dtype)
    tc = jnp.where(acc.last_over < 0, 0.0, jnp.maximum(acc.last_over, 0).astype(dtype) * h)
    tc = jnp.where(acc.last_over == N, jnp.inf, tc)
    rmse = jnp.sqrt(acc.sum_sq_all / (n_samples * n_joints))
    obs = jnp.sqrt(acc.obs_sum / jnp.maximum(acc.obs_count, 1))
    return Metrics(
        convergence_time=tc, rmse=rmse, iae=h * acc.sum_abs, ise=h * acc.sum_sq,
        peak_torque=acc.peak, chattering=acc.chatter / t_last, observer_rms=obs,
        chattering_ss=acc.ss_chatter / (jnp.maximum(acc.ss_count, 1).astype(dtype) * h),
    )
