"""Fixed-time bounds, eqs. (18), (25), (29), (37), against the paper's numbers."""

import jax
import numpy as np
import pytest

from ftdo_jax import ConfigError, Gains, fixed_time_bounds


def test_paper_numbers():
    b = fixed_time_bounds(Gains())
    assert float(b.T1) == pytest.approx(0.5105, abs=5e-4)  # docs/paper-notes.md: 0.51 s
    assert float(b.T2) == pytest.approx(float(b.T1))
    assert float(b.T3) == pytest.approx(0.886, abs=5e-4)
    assert float(b.T4) == pytest.approx(0.859, abs=5e-4)
    assert float(b.T5) == pytest.approx(1.745, abs=5e-4)


def test_T3_formula_from_lemma2():
    """Eq. (29) equals 1/(λ5(v−1)) + 1/(λ6(1−σ)) with λ5 = 2α, λ6 = β 2^σ."""
    g = Gains(alpha=7.0, beta=3.0, m=5, n=11)
    v, s = (3 * g.n - g.m) / (2 * g.n), (g.m + g.n) / (2 * g.n)
    lam5, lam6 = 2 * g.alpha, g.beta * 2**s
    assert float(fixed_time_bounds(g).T3) == pytest.approx(1 / (lam5 * (v - 1)) + 1 / (lam6 * (1 - s)))


def test_theta_and_min_kappa():
    g = Gains(kappa2=(4.0, 8.0), kappa3=(6.0, 5.0))
    b1, bh = fixed_time_bounds(g), fixed_time_bounds(g, theta=0.5)
    assert float(bh.T4) == pytest.approx(2 * float(b1.T4))
    assert float(b1.T4) == pytest.approx(float(fixed_time_bounds(Gains()).T4))  # λ_min = 4, 5
    with pytest.raises(ConfigError, match="theta"):
        fixed_time_bounds(g, theta=1.5)


def test_bounds_differentiable():
    g = Gains().replace(alpha=20.0, beta=5.0)
    d = jax.grad(lambda a: fixed_time_bounds(g.replace(alpha=a)).T5)(20.0)
    m, n = g.m, g.n
    assert float(d) == pytest.approx(-n / (n - m) / 20.0**2)
    assert np.isfinite(float(d))
