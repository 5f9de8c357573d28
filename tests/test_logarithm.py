"""ftdo_jax.logarithm.log against NumPy's log, its derivatives, transformations and edge cases."""

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax import soa
from ftdo_jax.logarithm import log

ULPS = 3  # the bound the module docstring states


def _reference(x):
    """NumPy's log, subnormals from their integer multiple n of 2⁻¹⁰⁷⁴ in long
    double: a library loaded with fast math (the C reference) may have set the
    CPU to treat subnormal operands as zero in this process."""
    x = np.asarray(x, np.float64)
    ref = np.log(x)
    sub = x < np.finfo(np.float64).tiny
    n = x[sub].view(np.uint64).astype(np.longdouble)
    ref[sub] = (np.log(n) - 1074 * np.log(np.longdouble(2))).astype(np.float64)
    return ref


def _ulps(x):
    y = np.asarray(jax.jit(log)(jnp.asarray(x)))
    ref = _reference(x)
    exact = ref == 0.0  # log 1: exactly 0 (its spacing is subnormal)
    assert (y[exact] == 0.0).all()
    return np.abs(y[~exact] - ref[~exact]) / np.spacing(np.abs(ref[~exact]))


def test_within_three_ulps_of_numpy_over_every_binade():
    rng = np.random.default_rng(0)
    # uniform over the bit patterns of the positive finite floats: every binade
    # alike, the subnormals included
    bits = rng.integers(1, 0x7FF0000000000000, size=400_000, dtype=np.int64)
    # the powers of two, the smallest subnormal and normal and their neighbours, the
    # largest float: all from their bits (arithmetic may flush subnormals to zero)
    k = np.arange(-1074, 1024)
    pow2 = np.where(k < -1022, np.left_shift(1, np.maximum(k + 1074, 0)),
                    np.left_shift(k + 1023, 52))
    edges = [1, 2, 0x000FFFFFFFFFFFFF, 0x0010000000000000, 0x0010000000000001, 0x7FEFFFFFFFFFFFFF]
    x = np.concatenate([bits, pow2, edges]).astype(np.int64).view(np.float64)
    u = _ulps(x)
    assert u.max() <= ULPS, u.max()


def test_near_one_and_near_the_reduction_boundary():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(0.5, 2.0, 400_000), np.sqrt(0.5) * (1 + np.linspace(-1e-6, 1e-6, 2001)),
                        np.sqrt(2.0) * (1 + np.linspace(-1e-6, 1e-6, 2001))])
    x = x[x != 1.0]
    u = _ulps(x)
    assert u.max() <= ULPS, u.max()
    assert float(log(1.0)) == 0.0
    tiny = np.array([1 + 2 ** -52, 1 - 2 ** -53, 1 + 1e-10])
    np.testing.assert_allclose(np.asarray(log(tiny)), np.log1p(tiny - 1), rtol=4e-16)


def test_zero_infinity_negative_and_nan():
    x = jnp.asarray([0.0, -0.0, np.inf, -1.0, -np.inf, np.nan, -5e-324])
    y = np.asarray(jax.jit(log)(x))
    assert y[0] == -np.inf and y[1] == -np.inf and y[2] == np.inf
    assert np.isnan(y[3:]).all()


def test_derivatives_are_those_of_log():
    x = jnp.asarray(np.geomspace(1e-3, 1e3, 17))
    g = jax.vmap(jax.grad(log))(x)
    np.testing.assert_allclose(np.asarray(g), 1 / np.asarray(x), rtol=1e-15)
    h = jax.vmap(jax.grad(jax.grad(log)))(x)
    np.testing.assert_allclose(np.asarray(h), -1 / np.asarray(x) ** 2, rtol=1e-15)
    _, t = jax.jvp(log, (x,), (jnp.ones_like(x),))
    np.testing.assert_allclose(np.asarray(t), 1 / np.asarray(x), rtol=1e-15)
    # finite differences of the polynomial itself agree with its derivative
    x0, h0 = 1.7, 1e-6
    fd = (float(log(x0 + h0)) - float(log(x0 - h0))) / (2 * h0)
    assert abs(fd - 1 / x0) < 1e-9


def test_jit_vmap_soa_and_eager_agree_bit_for_bit():
    x = jnp.asarray(np.random.default_rng(2).uniform(1e-4, 50.0, (64, 3)))
    eager = np.asarray(log(x))
    np.testing.assert_array_equal(np.asarray(jax.jit(log)(x)), eager)
    np.testing.assert_array_equal(np.asarray(jax.vmap(log)(x)), eager)
    out = soa.soa_call(lambda v: log(v) * 2.0, soa.tree_batched(x))
    np.testing.assert_array_equal(np.asarray(soa.tree_unbatch(out)), 2.0 * eager)


def test_float32_uses_xlas_log_and_integers_become_floats():
    x = jnp.asarray([1, 2, 10, 1000], jnp.float32)
    y = log(x)
    assert y.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(y), np.asarray(jnp.log(x)))
    i = jnp.asarray([1, 2, 10, 1000], jnp.int32)
    yi = log(i)
    assert jnp.issubdtype(yi.dtype, jnp.floating)
    np.testing.assert_array_equal(np.asarray(yi), np.asarray(log(i.astype(yi.dtype))))
