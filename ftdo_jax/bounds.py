"""Closed-form fixed-time bounds T1 … T5, eqs. (18), (25), (29), (37).

All are differentiable functions of the gains (m, n static).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ftdo_jax.gains import Gains
from ftdo_jax.tracing import is_concrete


class Bounds(NamedTuple):
    """Settling-time bounds [s]."""

    T1: float
    T2: float
    T3: float
    T4: float
    T5: float


def _lambdas(gains):
    m, n = gains.m, gains.n
    lam_hi = gains.alpha * 2.0 ** ((3 * n - m) / (2 * n))
    lam_lo = gains.beta * 2.0 ** ((m + n) / (2 * n))
    return lam_hi, lam_lo


def bound_T1(gains):
    """Eq. (18): T1 = qπ / (2√(λ1λ2)(q − p)), p = m + n, q = 2n."""
    p, q = gains.m + gains.n, 2 * gains.n
    lam1, lam2 = _lambdas(gains)
    return q * jnp.pi / (2 * jnp.sqrt(lam1 * lam2) * (q - p))


def bound_T2(gains):
    """Eq. (25): the same form as T1 with λ3 = λ1, λ4 = λ2."""
    return bound_T1(gains)


def bound_T3(gains):
    """Eq. (29): T3 = n/(n − m) · (1/α + 2^((n−m)/(2n)) / β)."""
    m, n = gains.m, gains.n
    return n / (n - m) * (1.0 / gains.alpha + 2.0 ** ((n - m) / (2 * n)) / gains.beta)


def bound_T4(gains, theta=1.0):
    """Eq. (37) with λ_min of the diagonal κ2, κ3; θ ∈ (0, 1], θ → 1 is smallest."""
    a1, b1 = gains.alpha1, gains.beta1
    k2 = jnp.min(jnp.asarray(gains.kappa2))
    k3 = jnp.min(jnp.asarray(gains.kappa3))
    return 2.0 ** ((1 - a1) / 2) / (k2 * theta * (1 - a1)) + 2.0 ** ((1 - b1) / 2) / (
        k3 * theta * (b1 - 1)
    )


def fixed_time_bounds(gains, theta=1.0) -> Bounds:
    """T1 … T5 for ``gains``; T5 = T3 + T4 (Theorem 3).

    Args:
      gains: a :class:`~ftdo_jax.gains.Gains`.
      theta: θ of Lemma 3 / eq. (37), in (0, 1]; 1 gives min T5.

    Example:
      >>> from ftdo_jax import Gains
      >>> round(float(fixed_time_bounds(Gains()).T5), 3)
      1.745
    """
    theta = float(theta) if not hasattr(theta, "shape") else theta
    if isinstance(theta, float) and not (0.0 < theta <= 1.0):
        from ftdo_jax.errors import ConfigError

        raise ConfigError("theta", theta, "must lie in (0, 1]")
    t3 = bound_T3(gains)
    t4 = bound_T4(gains, theta)
    return Bounds(bound_T1(gains), bound_T2(gains), t3, t4, t3 + t4)


def metric_windows(gains) -> tuple[float, float]:
    """(t_obs, t_ss): where the windowed metrics of :mod:`ftdo_jax.metrics`
    start for ``gains``. ``observer_rms`` is measured for t ≥ t_obs = T4 and
    the steady-state metrics (``chattering_ss``, ``rmse_ss``) for t ≥ t_ss =
    T5 of the gains' own bounds (eq. 37, Theorem 3); gains without these
    bounds (not :class:`~ftdo_jax.gains.Gains`, or traced) get (0,
    :data:`~ftdo_jax.metrics.DEFAULT_T_SS`). ``ftdo simulate`` and the study
    commands take their windows from here.

    Example:
      >>> from ftdo_jax import Gains
      >>> [round(t, 3) for t in metric_windows(Gains())]
      [0.859, 1.745]
    """
    from ftdo_jax.metrics import DEFAULT_T_SS

    if not isinstance(gains, Gains) or not is_concrete(gains):
        return 0.0, DEFAULT_T_SS
    b = fixed_time_bounds(gains)
    return float(b.T4), float(b.T5)
