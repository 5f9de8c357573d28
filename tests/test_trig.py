"""ftdo_jax.trig.sincos against NumPy's sin and cos, its derivatives, and its edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax.trig import sincos

ULP1 = np.spacing(1.0)


def _max_abs_err(x):
    s, c = jax.jit(sincos)(jnp.asarray(x))
    return (float(np.max(np.abs(np.asarray(s) - np.sin(x)))),
            float(np.max(np.abs(np.asarray(c) - np.cos(x)))))


@pytest.mark.parametrize("bound", [4.0, 200.0, 1e6])
def test_sin_and_cos_within_one_ulp_of_numpy(bound):
    x = np.random.default_rng(0).uniform(-bound, bound, 200_000)
    err_s, err_c = _max_abs_err(x)
    assert err_s <= ULP1 and err_c <= ULP1, (err_s, err_c)


def test_every_quadrant_boundary_and_multiples_of_half_pi():
    k = np.arange(-4000, 4001)
    x = np.concatenate([k * np.pi / 2, np.nextafter(k * np.pi / 2, np.inf),
                        np.nextafter(k * np.pi / 2, -np.inf), k * np.pi / 4, [0.0, -0.0]])
    err_s, err_c = _max_abs_err(x)
    assert err_s <= ULP1 and err_c <= ULP1, (err_s, err_c)


def test_small_angles_keep_relative_accuracy():
    x = np.geomspace(1e-300, 1e-2, 1000)
    s, c = jax.jit(sincos)(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(s), np.sin(x), rtol=2e-16, atol=0)
    np.testing.assert_array_equal(np.asarray(c)[x < 1e-9], 1.0)


def test_non_finite_angles_give_nan():
    s, c = sincos(jnp.asarray([np.inf, -np.inf, np.nan]))
    assert np.all(np.isnan(np.asarray(s))) and np.all(np.isnan(np.asarray(c)))


def test_derivatives_are_cos_and_minus_sin():
    x = jnp.asarray(np.random.default_rng(1).uniform(-20.0, 20.0, 500))
    ds = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: sincos(v)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(dc, -np.sin(x), rtol=0, atol=1e-15)
    # the second derivative of a minimax polynomial is less accurate than its value
    d2 = jax.vmap(jax.grad(jax.grad(lambda v: sincos(v)[0])))(x)
    np.testing.assert_allclose(d2, -np.sin(x), rtol=0, atol=1e-13)


def test_float32_is_jax_sin_and_cos():
    x = jnp.linspace(-3.0, 3.0, 101, dtype=jnp.float32)
    s, c = sincos(x)
    assert s.dtype == jnp.float32
    np.testing.assert_array_equal(s, jnp.sin(x))
    np.testing.assert_array_equal(c, jnp.cos(x))
