"""Unconstrained parametrisation of the gains the tuner moves.

The optimisers (optax, CMA-ES, random search) work on a dict ``theta`` of
unconstrained arrays; :func:`decode` maps it to a :class:`~ftdo_jax.Gains`
that satisfies the proofs' constraints by construction:

    k0, k1, α, β, κ1 … κ4 = exp(θ)                         (all > 0)
    α1 = lo + (hi − lo) · σ(θ_α1),  (lo, hi) ⊂ (0, 1)      (optional)
    β1 = lo + (hi − lo) · σ(θ_β1),  1 < lo < hi            (optional)

σ is the logistic function. m and n are static (odd integers) and come from
the base gains; the shapes of the leaves (a scalar, or one value per joint
for the κ's) are those of the base gains.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax._pytree import as_arrays
from ftdo_jax.errors import ConfigError

#: Gains kept positive through the log map.
LOG_PARAMS = ("k0", "k1", "alpha", "beta", "kappa1", "kappa2", "kappa3", "kappa4")

#: Default intervals of the bounded exponents.
ALPHA1_RANGE = (0.1, 0.95)
BETA1_RANGE = (1.05, 3.0)


class Parametrisation(NamedTuple):
    """Which gains move and how (static; hashable).

    Attributes:
      names: the gains in ``theta``, in order.
      alpha1_range, beta1_range: the open intervals of the bounded maps.
    """

    names: tuple
    alpha1_range: tuple = ALPHA1_RANGE
    beta1_range: tuple = BETA1_RANGE


def make_parametrisation(tune_exponents: bool = False, alpha1_range=ALPHA1_RANGE,
                         beta1_range=BETA1_RANGE) -> Parametrisation:
    """The log parametrisation, plus α1 and β1 through bounded maps if asked."""
    a_lo, a_hi = (float(x) for x in alpha1_range)
    b_lo, b_hi = (float(x) for x in beta1_range)
    if not 0.0 < a_lo < a_hi < 1.0:
        raise ConfigError("tune.alpha1_range", list(alpha1_range), "must satisfy 0 < lo < hi < 1")
    if not 1.0 < b_lo < b_hi:
        raise ConfigError("tune.beta1_range", list(beta1_range), "must satisfy 1 < lo < hi")
    names = LOG_PARAMS + (("alpha1", "beta1") if tune_exponents else ())
    return Parametrisation(names, (a_lo, a_hi), (b_lo, b_hi))


def _logit(y, lo, hi):
    u = (y - lo) / (hi - lo)
    return jnp.log(u) - jnp.log1p(-u)


def _bounded(x, lo, hi):
    return lo + (hi - lo) * jax.nn.sigmoid(x)


def encode(gains, param: Parametrisation) -> dict:
    """``theta`` (unconstrained) of ``gains``; inverse of :func:`decode`.

    Raises ConfigError if a bounded exponent lies outside its interval.
    """
    g = as_arrays(gains)
    theta = {}
    for name in param.names:
        v = getattr(g, name)
        if name in LOG_PARAMS:
            theta[name] = jnp.log(v)
            continue
        lo, hi = param.alpha1_range if name == "alpha1" else param.beta1_range
        a = np.asarray(v, float)
        if np.any(a <= lo) or np.any(a >= hi):
            raise ConfigError(f"gains.{name}", a.tolist(), f"must lie in ({lo}, {hi}) to be tuned")
        theta[name] = _logit(v, lo, hi)
    return theta


def decode(theta: dict, base, param: Parametrisation):
    """The gains of ``theta``: ``base`` with the tuned leaves replaced."""
    kw = {}
    for name in param.names:
        x = theta[name]
        if name in LOG_PARAMS:
            kw[name] = jnp.exp(x)
        elif name == "alpha1":
            kw[name] = _bounded(x, *param.alpha1_range)
        else:
            kw[name] = _bounded(x, *param.beta1_range)
    return as_arrays(base).replace(**kw)


class Layout(NamedTuple):
    """How a flat vector maps back to ``theta`` (hashable, so a static jit argument).

    Attributes:
      names: the keys of ``theta`` in order (sorted).
      shapes: their shapes.
    """

    names: tuple
    shapes: tuple

    @property
    def size(self) -> int:
        return sum(int(np.prod(s)) for s in self.shapes)

    def __call__(self, x) -> dict:
        """``theta`` from a 1-D array ``x``."""
        out, i = {}, 0
        for name, shape in zip(self.names, self.shapes, strict=True):
            k = int(np.prod(shape))
            out[name] = jnp.reshape(x[i:i + k], shape)
            i += k
        return out

    def labels(self) -> list[str]:
        """A label per entry of the vector ("kappa4[1]", "k0")."""
        out = []
        for name, shape in zip(self.names, self.shapes, strict=True):
            if shape == ():
                out.append(name)
            else:
                out.extend(f"{name}[{i}]" for i in range(int(np.prod(shape))))
        return out


def flatten(theta: dict):
    """``(vector, layout)``: ``theta`` as one 1-D array, for CMA-ES and random search;
    ``layout(vector)`` gives ``theta`` back."""
    names = tuple(sorted(theta))
    shapes = tuple(tuple(np.shape(theta[n])) for n in names)
    x = jnp.concatenate([jnp.ravel(jnp.asarray(theta[n])) for n in names])
    return x, Layout(names, shapes)
