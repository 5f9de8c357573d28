"""The natural logarithm as a polynomial that XLA vectorises: the signed powers' log.

Every signed power of the closed loop, sig^p(x) = sign(x)·exp(p·log|x|)
(:mod:`ftdo_jax.powers`), takes one logarithm per variable and RK4 stage: six
per stage on the two-link arm (e1, e2 and the observer's E, per joint). On the
CPU backend, XLA's float64 ``log`` is a call of the C library's scalar ``log``
per element, which does not vectorise with the surrounding arithmetic of a
batched closed loop (its time shows as ``__ieee754_log`` in ``perf``).
:func:`log` is the same function as fdlibm's ``__ieee754_log`` written in
array operations, so XLA vectorises it (under XLA's default CPU preset;
``FAST_COMPILE`` leaves it scalar, :mod:`ftdo_jax.runtime`). The
struct-of-arrays interpreter (:mod:`ftdo_jax.soa`) evaluates every float64
``log`` of a batched entry with it; per-sample code (``simulate``) keeps XLA's:

    x = 2^k·(1 + f),   √2/2 ≤ 1 + f < √2,   s = f/(2 + f),
    log x = k·ln 2 + s·(2 + R(s²)),

with fdlibm's minimax polynomial R on |s| ≤ 0.1716 (k and 1 + f come from the
bits of x; a subnormal's bits are its integer multiple of 2⁻¹⁰⁷⁴). Within three units in
the last place of NumPy's ``log`` for every positive float64 (``tests/test_logarithm.py``);
log 0 = −inf, log(+inf) = +inf, and a negative or NaN argument gives NaN.

It is one primitive, ``ftdo_log``, so that transformations see one operation:
its derivative is t/x (every order, through JAX's own ``div``), it is
elementwise under ``jax.vmap`` and in the struct-of-arrays interpreter
(:mod:`ftdo_jax.soa`), and in float64 it lowers to the polynomial, whose last
operation is the division by 2 + f. XLA's fusion copies cheap operations into
every consumer but materialises a division, so the polynomial is evaluated
once per logarithm, not once per consumer (in the closed loop each log feeds
two exponentials and, for e1, the jvp of eq. (15)). Other dtypes lower to
XLA's ``log``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.interpreters import ad, batching, mlir

try:  # jax >= 0.4.36
    from jax.extend.core import Primitive
except ImportError:  # pragma: no cover - older JAX
    from jax.core import Primitive

# fdlibm's __ieee754_log: R(z) = Lg1·z + Lg2·z² + … + Lg7·z⁷, z = s².
_LG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01,
       2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01,
       1.479819860511658591e-01)
_LN2_HI = 6.93147180369123816490e-01  # ln 2 = _LN2_HI + _LN2_LO, the first with 32 bits
_LN2_LO = 1.90821492927058770002e-10
# 1 + f in [√2/2, √2): adding this to the bits moves the exponent's boundary to √2/2.
_SHIFT = 0x3FF0000000000000 - 0x3FE6A09E00000000
_INF_BITS = 0x7FF0000000000000
_ABS_MASK = 0x7FFFFFFFFFFFFFFF
_TWO52_BITS = 0x4330000000000000  # bits of 2⁵²: 2⁵² + e from (these | e), for e < 2⁵²


def _log_f64(x):
    """log x for float64 ``x`` in array operations (module docstring)."""
    raw = lax.bitcast_convert_type(x, jnp.uint64)
    # a subnormal x is n·2⁻¹⁰⁷⁴ with n its bits: log x = log n − 1074 ln 2, and n
    # converts to float64 exactly (integer operations only: the CPU may flush
    # subnormal operands of float arithmetic to zero)
    sub = (raw >> jnp.uint64(52)) == 0
    bits = jnp.where(sub, lax.bitcast_convert_type(raw.astype(jnp.float64), jnp.uint64), raw)
    e = (bits + jnp.uint64(_SHIFT)) >> jnp.uint64(52)  # the biased exponent of x / (1 + f)
    # 1 + f: the bits of x with k taken off the exponent (modulo 2⁶⁴, exact)
    m = lax.bitcast_convert_type(bits - ((e - jnp.uint64(1023)) << jnp.uint64(52)), jnp.float64)
    k = (lax.bitcast_convert_type(e | jnp.uint64(_TWO52_BITS), jnp.float64)
         - (4503599627370496.0 + 1023.0))
    k = jnp.where(sub, k - 1074.0, k)
    f = m - 1.0
    d = 2.0 + f
    s = f / d
    z = s * s
    w = z * z
    t1 = w * (_LG[1] + w * (_LG[3] + w * _LG[5]))
    t2 = z * (_LG[0] + w * (_LG[2] + w * (_LG[4] + w * _LG[6])))
    # k ln2 + s(2 + R) = (k ln2 (2 + f) + f (2 + R)) / (2 + f): the division last
    num = (k * _LN2_HI) * d + (f * (2.0 + (t1 + t2)) + (k * _LN2_LO) * d)
    # the cases from the bits too: 0 < x < inf, ±0, +inf (sign bit set: negative or −0)
    ok = (raw > 0) & (raw < jnp.uint64(_INF_BITS))
    zero = (raw & jnp.uint64(_ABS_MASK)) == 0
    special = jnp.where(zero, -jnp.inf, jnp.where(raw == jnp.uint64(_INF_BITS), jnp.inf, jnp.nan))
    return jnp.where(ok, num, special) / jnp.where(ok, d, 1.0)


def _log_impl(x):
    if x.dtype == jnp.float64:
        return _log_f64(x)
    return lax.log(x)


log_p = Primitive("ftdo_log")
log_p.def_impl(jax.jit(_log_impl))
log_p.def_abstract_eval(lambda x: jax.core.ShapedArray(x.shape, x.dtype, weak_type=x.weak_type))
mlir.register_lowering(log_p, mlir.lower_fun(_log_impl, multiple_results=False))
ad.defjvp(log_p, lambda t, x: t / x)
batching.defvectorized(log_p)


def log(x):
    """Natural logarithm, elementwise (module docstring); a float array.

    Example:
      >>> float(log(1.0)), float(log(0.0))
      (0.0, -inf)
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return log_p.bind(x)


__all__ = ["log", "log_p"]
