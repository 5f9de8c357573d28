"""Signed powers: exact and singularity-free forms, finite derivatives at 0."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax.powers import sig, sig_powers, slope_at_zero

PS = [9 / 13, 2 - 9 / 13, 0.6, 2.0]


@pytest.mark.parametrize("p", PS)
def test_exact_form_matches_definition(p):
    x = np.linspace(-3, 3, 101)
    np.testing.assert_allclose(sig(jnp.asarray(x), p, eps=0.0), np.sign(x) * np.abs(x) ** p, rtol=1e-14)


def test_odd_root_for_odd_m_n():
    """With m, n odd, sig^{m/n} is the real odd root (docs/paper-notes.md, erratum 3)."""
    x = jnp.array([-8.0, -1.0, 0.0, 27.0])
    np.testing.assert_allclose(sig(x, 1 / 3, eps=0.0), np.cbrt(np.asarray(x)), atol=1e-14)


@pytest.mark.parametrize("p", PS)
@pytest.mark.parametrize("eps", [1e-4, 1e-2])
def test_regularised_equals_exact_outside_and_is_c1(p, eps):
    x = jnp.array([-2.0, -eps * 1.5, eps * 3, 1.7])
    np.testing.assert_allclose(sig(x, p, eps), sig(x, p, 0.0), rtol=1e-13)
    # value and slope continuous at |x| = eps
    for e in (eps, -eps):
        lo, hi = e * (1 - 1e-9), e * (1 + 1e-9)
        assert float(sig(lo, p, eps)) == pytest.approx(float(sig(hi, p, eps)), rel=1e-7)
        d = jax.grad(lambda z: sig(z, p, eps))
        assert float(d(lo)) == pytest.approx(float(d(hi)), rel=1e-6)
    assert float(jax.grad(lambda z: sig(z, p, eps))(0.0)) == pytest.approx(slope_at_zero(p, eps))


@pytest.mark.parametrize("eps", [0.0, 1e-4])
@pytest.mark.parametrize("p", PS)
def test_finite_everywhere_including_zero(p, eps):
    f = lambda z: sig(z, p, eps)  # noqa: E731
    for x in (0.0, 1e-300, -1e-300, 1e-5, -3.0):
        x = jnp.asarray(x)
        vals = [f(x), jax.grad(f)(x), jax.jvp(f, (x,), (1.0,))[1],
                jax.grad(lambda z: jax.jvp(f, (z,), (1.0,))[1])(x),
                jax.grad(lambda pp: sig(x, pp, eps))(jnp.asarray(p))]
        assert all(np.isfinite(float(v)) for v in vals), (x, vals)


def test_sig_powers_equals_separate_calls():
    x = jnp.linspace(-2, 2, 41)
    a, b = sig_powers(x, (0.3, 1.7), 1e-3)
    np.testing.assert_array_equal(a, sig(x, 0.3, 1e-3))
    np.testing.assert_array_equal(b, sig(x, 1.7, 1e-3))


def test_negative_eps_refused():
    from ftdo_jax import ConfigError

    with pytest.raises(ConfigError, match="eps"):
        sig(1.0, 0.5, -1.0)
