"""sin and cos together, as polynomials that XLA vectorises: the batched layout's trig.

The arm's dynamics need sin and cos of every joint angle at every RK4 stage.
On the CPU backend, XLA's float64 ``sin`` and ``cos`` are calls that do not
vectorise with the surrounding arithmetic of a batched closed loop, where the
same values from the polynomials below fuse into the surrounding loop
(``ftdo bench --trig`` measures both side by side; docs/performance.md). The
struct-of-arrays interpreter (:mod:`ftdo_jax.soa`) therefore evaluates every
float64 ``sin`` and ``cos`` of a batched entry with :func:`sincos`, both
from one evaluation; per-sample code (``simulate``) keeps XLA's, which
compiles faster. :func:`sincos` follows fdlibm's ``__kernel_sin`` and
``__kernel_cos``:

    x = k·π/2 + r,   k = ⌊2x/π + ½⌋,   |r| ≤ π/4,
    sin r ≈ r + r³ S(r²),   cos r ≈ 1 − r²/2 + r⁴ C(r²),

with π/2 split into three 33-bit parts, so that k·π/2 is exact for
|k| < 2²⁰, and the quadrant k mod 4 choosing ±sin r or ±cos r. In float64
the absolute error is at most one unit in the last place of 1 (2.2e-16) for
|x| ≤ 10⁶ rad (``tests/test_trig.py``); beyond, it grows with |x| (a joint
angle that large has long counted as diverged). Non-finite angles give NaN.
Every operation is differentiable (k has zero derivative), so ``jax.grad``
and ``jax.jvp`` see the polynomials' derivatives: cos and −sin to 1e-15, the
second derivatives to 1e-13. Other dtypes use ``jnp.sin`` and ``jnp.cos``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

# fdlibm's minimax coefficients of sin and cos on [−π/4, π/4].
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
_INV_PIO2 = 6.36619772367581382433e-01
# π/2 = _PIO2_1 + _PIO2_2 + _PIO2_3 + O(1e-31), the first two 33 bits each.
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624871116645580e-21


def _horner(z, coeffs):
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = c + z * acc
    return acc


def sincos(x):
    """``(sin x, cos x)``, elementwise, from one range reduction (module docstring).

    Args:
      x: array of any shape (radians).

    Returns:
      Two arrays of the shape and dtype of ``x``.

    Example:
      >>> s, c = sincos(jnp.asarray(0.5, jnp.float64))
    """
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        return jnp.sin(x), jnp.cos(x)
    # the nearest integer; floor (not round, which XLA's CPU backend does not fuse)
    k = jnp.floor(lax.stop_gradient(x) * _INV_PIO2 + 0.5)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    z = r * r
    sin_r = r + r * z * _horner(z, _S)
    half = 0.5 * z
    w = 1.0 - half
    cos_r = w + (((1.0 - w) - half) + z * z * _horner(z, _C))
    quadrant = k - 4.0 * jnp.floor(0.25 * k)  # k mod 4, exactly
    swap = (quadrant == 1.0) | (quadrant == 3.0)
    s = jnp.where(swap, cos_r, sin_r)
    c = jnp.where(swap, sin_r, cos_r)
    s = jnp.where(quadrant >= 2.0, -s, s)
    c = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -c, c)
    return s, c


__all__ = ["sincos"]
