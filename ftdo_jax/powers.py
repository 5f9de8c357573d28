"""Signed fractional powers, exact and singularity-free.

The paper writes ``x^p`` for vectors in eqs. (15), (21), (31) and (38); as
docs/paper-notes.md, erratum 3 says, every one of them is the elementwise signed power

    sig^p(x) = sign(x) |x|^p.

For 0 < p < 2 the derivative (and for 1 < p < 2 the second derivative) is
unbounded at x = 0, which makes reverse-mode gradients through a rollout blow
up (docs/paper-notes.md, "The singularity of α̇_v"). With ``eps > 0`` the function is
replaced on |x| < eps by the C¹ polynomial ``a·x + b·x|x|`` whose value and
slope match sig^p at |x| = eps:

    a = (2 - p) eps^(p-1),   b = (p - 1) eps^(p-2).

``eps = 0`` is the exact paper form.  Its value and every derivative JAX takes
are finite everywhere: for |x| below √(tiny) of the dtype (1.5e-154 in
float64, 1.1e-19 in float32), where the first and second derivatives would
overflow, the value and derivatives are taken as 0 (the value there is below
|x|^p, negligible; the true slope is infinite for p < 1). Use ``eps > 0`` when
gradients matter.

``eps`` is a static Python float (it selects the formula); ``p`` may be traced,
so exponents such as α1 and β1 can be differentiated.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

#: Default regularisation radius. docs/paper-notes.md measured gradients matching finite
#: differences to better than 1e-6 relative for eps in [1e-5, 1e-3].
DEFAULT_EPS = 1e-4


def _check_eps(eps: float) -> float:
    eps = float(eps)
    if not eps >= 0.0:
        from ftdo_jax.errors import ConfigError

        raise ConfigError("eps", eps, "must be a number >= 0 (0 is the exact paper form)")
    return eps


def sig_powers(x, ps: Sequence, eps: float = DEFAULT_EPS) -> tuple:
    """Several signed powers of one array, sharing ``log|x|``.

    Args:
      x: array of any shape.
      ps: exponents (Python floats or traced scalars), each > 0.
      eps: regularisation radius (static); 0 selects the exact form.

    Returns:
      A tuple ``(sig^p1(x), sig^p2(x), ...)``, each of the shape of ``x``.
    """
    eps = _check_eps(eps)
    ax = jnp.abs(x)
    s = jnp.sign(x)
    if eps == 0.0:
        floor = float(np.sqrt(np.finfo(ax.dtype).tiny)) if jnp.issubdtype(ax.dtype, jnp.floating) else 0.0
        outside = ax > floor
        safe = jnp.where(outside, ax, jnp.ones_like(ax))
    else:
        outside = ax >= eps
        safe = jnp.where(outside, ax, jnp.full_like(ax, eps))
    log_ax = jnp.log(safe)
    out = []
    for p in ps:
        exact = s * jnp.exp(p * log_ax)
        if eps == 0.0:
            inner = jnp.zeros_like(x)
        else:
            a = (2.0 - p) * eps ** (p - 1.0)
            b = (p - 1.0) * eps ** (p - 2.0)
            inner = a * x + b * x * ax
        out.append(jnp.where(outside, exact, inner))
    return tuple(out)


def sig(x, p, eps: float = DEFAULT_EPS):
    """Signed power ``sig^p(x) = sign(x)|x|^p``, elementwise (docs/paper-notes.md, erratum 3).

    Args:
      x: array of any shape.
      p: exponent > 0 (Python float or traced scalar).
      eps: regularisation radius (static); 0 is the exact paper form, > 0 the
        C¹ singularity-free variant of docs/paper-notes.md.

    Returns:
      Array of the shape of ``x``.

    Example:
      >>> float(sig(-8.0, 1.0 / 3.0, eps=0.0))
      -2.0
    """
    return sig_powers(x, (p,), eps)[0]


def slope_at_zero(p, eps: float) -> float:
    """d sig^p / dx at x = 0: ``(2-p) eps^(p-1)`` for eps > 0.

    For eps = 0 this is 0 when p > 1 and infinite when p < 1; the infinite case
    returns 0 here (the exact form's rate near 0 is not a linear rate; it
    chatters with an amplitude that shrinks with the step).
    """
    eps = _check_eps(eps)
    p = float(p)
    if eps == 0.0:
        return 1.0 if p == 1.0 else 0.0
    return (2.0 - p) * eps ** (p - 1.0)
