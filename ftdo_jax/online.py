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
    observer_rms     = √(Σ_{t_k ≥ t_obs} Σ_j (ω̂ − ω)² / count)
    chattering_ss    = Σ_{t_{k−1} ≥ t_ss} Σ_j |τ_k − τ_{k−1}| / (h · count_ss)
    rmse_ss          = √(Σ_{t_k ≥ t_ss} Σ_j e1² / count)

(each of the last three NaN when its count is 0: a window that holds no sample)

Three further sums serve the tuner's objective (``tune/objective.py``): Σ_{k<N} ‖τ‖²,
the log-sum-exp of |τ|/T over every sample (a smooth peak torque) and
Σ_{k<N} σ(log(max_j |e1_j| / tol) / s) (a smooth convergence time). Each sum is
kept only when asked for (``init_accumulator(..., fields=...)``); an absent
one is ``None`` and costs nothing per step. :func:`metrics_recorder` and
:func:`sums_recorder` plug the accumulator into :func:`ftdo_jax.integrate.rollout`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ftdo_jax.integrate import Recorder
from ftdo_jax.metrics import DEFAULT_T_SS, Metrics


class Accumulator(NamedTuple):
    """Running sums of one rollout (all () except ``prev_tau`` (n,)); a sum
    that was not asked for is ``None``.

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
      ss_sq, ss_sq_count: Σ Σ_j e1² and the number of terms over the samples
        with t_k ≥ t_ss.
      ss_ise: Σ Σ_j e1² over the samples with t_k ≥ t_ss and k < N (the
        rectangle rule of a steady-state ISE; the tuner's objective).
      tau_sq: Σ_{k<N} Σ_j τ².
      lse: log Σ_{k≤N} Σ_j exp(|τ|/T) (−inf before any sample).
      soft_out: Σ_{k<N} σ(log(max_j |e1_j| / tol) / s).
    """

    last_over: Any = None
    sum_abs: Any = None
    sum_sq: Any = None
    sum_sq_all: Any = None
    peak: Any = None
    chatter: Any = None
    prev_tau: Any = None
    obs_sum: Any = None
    obs_count: Any = None
    ss_chatter: Any = None
    ss_count: Any = None
    prev_in_ss: Any = None
    ss_sq: Any = None
    ss_sq_count: Any = None
    ss_ise: Any = None
    tau_sq: Any = None
    lse: Any = None
    soft_out: Any = None


#: The sums :func:`finalize` needs for :class:`~ftdo_jax.metrics.Metrics`.
METRIC_SUMS = ("last_over", "sum_abs", "sum_sq", "sum_sq_all", "peak", "chatter", "prev_tau",
               "obs_sum", "obs_count", "ss_chatter", "ss_count", "prev_in_ss", "ss_sq",
               "ss_sq_count")
#: Sums that need τ of the previous sample.
_NEEDS_PREV = ("chatter", "ss_chatter")


def init_accumulator(n_joints: int, dtype, fields=METRIC_SUMS) -> Accumulator:
    """Empty sums for a rollout with ``n_joints`` joints (only ``fields``)."""
    unknown = set(fields) - set(Accumulator._fields)
    if unknown:
        raise ValueError(f"init_accumulator: unknown sums {sorted(unknown)}")
    fields = set(fields)
    if fields & set(_NEEDS_PREV):
        fields.add("prev_tau")
    if "ss_chatter" in fields:
        fields.update(("ss_count", "prev_in_ss"))
    if "obs_sum" in fields:
        fields.add("obs_count")
    if "ss_sq" in fields:
        fields.add("ss_sq_count")
    z = jnp.zeros((), dtype)
    zi = jnp.zeros((), jnp.int32)
    empty = {"last_over": jnp.asarray(-1, jnp.int32), "prev_tau": jnp.zeros(n_joints, dtype),
             "obs_count": zi, "ss_count": zi, "ss_sq_count": zi, "prev_in_ss": jnp.asarray(False),
             "lse": jnp.asarray(-jnp.inf, dtype)}
    return Accumulator(**{f: empty.get(f, z) for f in Accumulator._fields if f in fields})


def accumulate(acc: Accumulator, k, t, e1, tau, omega, omega_hat, *, tol, t_obs,
               last=False, t_ss=DEFAULT_T_SS, temperature=None, sharpness=None) -> Accumulator:
    """Add sample k (time t) to the sums present in ``acc``.

    Args:
      acc: the sums up to sample k − 1.
      k: () int sample index; t: () its time.
      e1: (n,) tracking error q − q_d; tau, omega, omega_hat: (n,).
      tol: convergence tolerance [rad]; t_obs: observer-error window start [s].
      t_ss: start of the steady-state chattering window [s] (default
        :data:`~ftdo_jax.metrics.DEFAULT_T_SS`).
      last: True for the final sample N (a bool or a traced () bool): it
        enters rmse, peak, chattering, convergence, observer error and the
        smooth peak, not iae/ise, Σ τ² or the smooth convergence time.
      temperature: T of the smooth peak (``lse``) [N m].
      sharpness: s of the smooth convergence time (``soft_out``).
    """
    new = {}
    has = lambda name: getattr(acc, name) is not None  # noqa: E731
    first = k == 0
    if has("last_over") or has("soft_out"):
        err = jnp.max(jnp.abs(e1))
    if has("last_over"):
        new["last_over"] = jnp.where(err > tol, jnp.asarray(k, jnp.int32), acc.last_over)
    if has("sum_abs"):
        new["sum_abs"] = jnp.where(last, acc.sum_abs, acc.sum_abs + jnp.sum(jnp.abs(e1)))
    if has("sum_sq") or has("sum_sq_all"):
        a_sq = jnp.sum(e1**2)
    if has("sum_sq"):
        new["sum_sq"] = jnp.where(last, acc.sum_sq, acc.sum_sq + a_sq)
    if has("sum_sq_all"):
        new["sum_sq_all"] = acc.sum_sq_all + a_sq
    if has("peak"):
        new["peak"] = jnp.maximum(acc.peak, jnp.max(jnp.abs(tau)))
    if has("prev_tau"):
        dtau = jnp.where(first, 0.0, jnp.sum(jnp.abs(tau - acc.prev_tau)))
        new["prev_tau"] = tau
    if has("chatter"):
        new["chatter"] = acc.chatter + dtau
    if has("obs_sum"):
        in_obs = t >= t_obs
        new["obs_sum"] = acc.obs_sum + jnp.where(in_obs, jnp.sum((omega_hat - omega) ** 2), 0.0)
        new["obs_count"] = acc.obs_count + jnp.where(in_obs, e1.shape[-1], 0).astype(jnp.int32)
    if has("ss_chatter"):
        ss_step = jnp.logical_and(jnp.logical_not(first), acc.prev_in_ss)
        new["ss_chatter"] = acc.ss_chatter + jnp.where(ss_step, dtau, 0.0)
        new["ss_count"] = acc.ss_count + ss_step.astype(jnp.int32)
        new["prev_in_ss"] = jnp.asarray(t >= t_ss)
    if has("ss_sq") or has("ss_ise"):
        a_ss = jnp.sum(e1**2)
        in_ss = t >= t_ss
    if has("ss_sq"):
        new["ss_sq"] = acc.ss_sq + jnp.where(in_ss, a_ss, 0.0)
        new["ss_sq_count"] = acc.ss_sq_count + jnp.where(in_ss, e1.shape[-1], 0).astype(jnp.int32)
    if has("ss_ise"):
        new["ss_ise"] = acc.ss_ise + jnp.where(jnp.logical_and(in_ss, jnp.logical_not(last)),
                                               a_ss, 0.0)
    if has("tau_sq"):
        new["tau_sq"] = jnp.where(last, acc.tau_sq, acc.tau_sq + jnp.sum(tau**2))
    if has("lse"):
        # log(e^a + e^b) written out (jnp.logaddexp is a custom_jvp call, which the
        # struct-of-arrays layout runs whole); a = −inf before the first sample
        b = jax.nn.logsumexp(jnp.abs(tau) / temperature)
        m = jnp.maximum(acc.lse, b)
        new["lse"] = m + jnp.log(jnp.exp(acc.lse - m) + jnp.exp(b - m))
    if has("soft_out"):
        z = (jnp.log(jnp.maximum(err, jnp.finfo(err.dtype).tiny)) - math.log(tol)) / sharpness
        new["soft_out"] = jnp.where(last, acc.soft_out, acc.soft_out + jax.nn.sigmoid(z))
    return acc._replace(**new)


def finalize(acc: Accumulator, *, n_samples: int, h: float, n_joints: int) -> Metrics:
    """The :class:`Metrics` of a rollout with samples k = 0 … ``n_samples`` − 1
    (N = n_samples − 1) spaced ``h`` (``acc`` holds :data:`METRIC_SUMS`)."""
    dtype = acc.sum_sq.dtype
    N = n_samples - 1
    t_last = jnp.asarray(N, dtype) * jnp.asarray(h, dtype)
    tc = jnp.where(acc.last_over < 0, 0.0, jnp.maximum(acc.last_over, 0).astype(dtype) * h)
    tc = jnp.where(acc.last_over == N, jnp.inf, tc)
    rmse = jnp.sqrt(acc.sum_sq_all / (n_samples * n_joints))
    obs = jnp.sqrt(acc.obs_sum / jnp.maximum(acc.obs_count, 1))
    # a window that holds no sample has no mean: NaN (metrics.empty_windows)
    nan_if_empty = lambda count, v: jnp.where(count > 0, v, jnp.nan)  # noqa: E731
    return Metrics(
        convergence_time=tc, rmse=rmse, iae=h * acc.sum_abs, ise=h * acc.sum_sq,
        peak_torque=acc.peak, chattering=acc.chatter / t_last,
        observer_rms=nan_if_empty(acc.obs_count, obs),
        chattering_ss=nan_if_empty(acc.ss_count, acc.ss_chatter
                                   / (jnp.maximum(acc.ss_count, 1).astype(dtype) * h)),
        rmse_ss=nan_if_empty(acc.ss_sq_count, jnp.sqrt(acc.ss_sq / jnp.maximum(acc.ss_sq_count, 1))),
    )


def sums_recorder(n_joints: int, dtype, fields, finish, **settings) -> Recorder:
    """A :class:`~ftdo_jax.integrate.Recorder` of the closed loop's sums.

    Args:
      n_joints, dtype: of the rollout.
      fields: which sums of :class:`Accumulator` to keep.
      finish: ``finish(acc, n_steps) -> result``.
      **settings: the keyword arguments of :func:`accumulate` (``tol``,
        ``t_obs``, ``t_ss``, ``temperature``, ``sharpness``); traced values allowed.
    """
    settings.setdefault("tol", 0.0)
    settings.setdefault("t_obs", 0.0)

    def init(y0):
        return init_accumulator(n_joints, dtype, fields)

    def update(acc, s):
        return accumulate(acc, s.k, s.t, s.y.q - s.out.q_ref, s.out.tau, s.out.omega,
                          s.out.omega_hat, last=s.last, **settings)

    return Recorder(init, update, finish)


def metrics_recorder(n_joints: int, dtype, *, h: float, tol, t_obs, t_ss) -> Recorder:
    """The :class:`Metrics` of the closed loop, online (samples 0 … N, spacing ``h``):
    the study engine's recorder."""

    def finish(acc, n_steps):
        return finalize(acc, n_samples=n_steps + 1, h=h, n_joints=n_joints)

    return sums_recorder(n_joints, dtype, METRIC_SUMS, finish, tol=tol, t_obs=t_obs, t_ss=t_ss)
