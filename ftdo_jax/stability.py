"""RK4's stability limit for the closed loop's gains.

Near zero error the closed loop is linear with rates ρ_i(g); fixed-step RK4
is stable on the negative real axis for |λ dt| ≤ :data:`RK4_REAL_STABILITY`,
so a step is stable when max_i ρ_i · dt ≤ 2.785. One definition of the rates,
:func:`loop_rates`, serves both the input checks (concrete values, NumPy,
float64) and the tuner's stability penalty (traced values, ``jax.numpy``,
differentiable).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains
from ftdo_jax.powers import slope_at_zero
from ftdo_jax.tracing import is_concrete

#: RK4's stability limit on the negative real axis: |λ dt| ≤ 2.785.
RK4_REAL_STABILITY = 2.785


def _slope(p, eps: float, xp):
    """The regularised signed power's slope at 0 (:func:`ftdo_jax.powers.slope_at_zero`),
    for a traced exponent ``p`` too."""
    if xp is np:
        return slope_at_zero(float(p), eps)
    if eps == 0:
        return jnp.where(p == 1.0, 1.0, 0.0)
    return (2.0 - p) * eps ** (p - 1.0)


def loop_rates(gains, eps: float, xp=jnp):
    """The linear rates [1/s] of the closed loop near zero error (a 1-D array).

    Observer, per joint: κ1 + κ4 + κ2·s(α1) + κ3·s(β1) (α1 at its largest,
    β1 at its smallest); the two control loops: k0 (resp. k1) + α·s(2 − m/n)
    + β·s(m/n), where s(p) is the regularised signed power's slope at 0.

    ``xp``: ``jax.numpy`` (the default; differentiable, traced values allowed)
    or ``numpy`` (concrete values in float64, as the input checks use).
    """
    g = gains
    mn = g.m / g.n

    def arr(v):
        return np.asarray(v, float) if xp is np else jnp.asarray(v)

    obs = (arr(g.kappa1) + arr(g.kappa4)
           + arr(g.kappa2) * _slope(xp.max(arr(g.alpha1)), eps, xp)
           + arr(g.kappa3) * _slope(xp.min(arr(g.beta1)), eps, xp))
    ctl = (xp.stack([xp.max(arr(g.k0)), xp.max(arr(g.k1))])
           + xp.max(arr(g.alpha)) * _slope(2 - mn, eps, xp)
           + xp.max(arr(g.beta)) * _slope(mn, eps, xp))
    return xp.concatenate([xp.ravel(obs), ctl])


def fastest_rate(gains, eps: float) -> float:
    """The fastest linear rate [1/s] of the closed loop near zero error: the
    largest of :func:`loop_rates` (concrete gains)."""
    return float(np.max(loop_rates(gains, eps, np)))


def max_stable_dt(gains, eps: float) -> float:
    """Largest RK4 step stable for the fastest rate of ``gains``."""
    return RK4_REAL_STABILITY / fastest_rate(gains, eps)


def check_stable_dt(gains, dt: float, eps: float, name: str = "dt") -> None:
    """Refuse a step beyond RK4's stability limit for these gains.

    Only concrete :class:`~ftdo_jax.gains.Gains` are checked (other gains
    types have no rate formula here; traced gains have no values).
    """
    if not isinstance(gains, Gains) or not is_concrete(gains):
        return
    dt_max = max_stable_dt(gains, eps)
    if dt > dt_max:
        raise ConfigError(name, dt, f"too large for RK4 stability with these gains and eps = "
                          f"{eps}: the fastest rate is {fastest_rate(gains, eps):.4g}/s, use "
                          f"dt <= {dt_max:.3g}")
