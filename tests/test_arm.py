"""Structural identities of the two-link dynamics, eqs. (42)–(45)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import (
    TwoLinkArm,
    coriolis_matrix,
    gravity_vector,
    jacobian,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from ftdo_jax.arm import forward_dynamics
from ftdo_jax.closed_loop import LoopState
from ftdo_jax.integrate import rk4_step

ARM = TwoLinkArm()
rng = np.random.default_rng(0)
STATES = [(rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3, 3, 2)) for _ in range(10)]


def test_table1_defaults():
    assert (ARM.m1, ARM.m2, ARM.l1, ARM.l2) == (2.0, 0.85, 0.35, 0.31)
    assert ARM.I1 == pytest.approx(ARM.m1 * ARM.r1**2)  # docs/paper-notes.md: r_i = l_i / 2
    assert ARM.I2 == pytest.approx(ARM.m2 * ARM.r2**2)


@pytest.mark.parametrize("q,dq", STATES)
def test_mass_matrix_symmetric_positive_definite(q, dq):
    M = np.asarray(mass_matrix(ARM, jnp.asarray(q)))
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(M) > 0)


@pytest.mark.parametrize("q,dq", STATES)
def test_mdot_minus_2c_skew(q, dq):
    q, dq = jnp.asarray(q), jnp.asarray(dq)
    _, Mdot = jax.jvp(lambda x: mass_matrix(ARM, x), (q,), (dq,))
    S = np.asarray(Mdot - 2 * coriolis_matrix(ARM, q, dq))
    np.testing.assert_allclose(S, -S.T, atol=1e-13)


@pytest.mark.parametrize("q,dq", STATES)
def test_coriolis_from_christoffel(q, dq):
    """C q̇ equals Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q (Euler–Lagrange)."""
    q, dq = jnp.asarray(q), jnp.asarray(dq)
    _, Mdot = jax.jvp(lambda x: mass_matrix(ARM, x), (q,), (dq,))
    dTdq = jax.grad(lambda x: kinetic_energy(ARM, x, dq))(q)
    np.testing.assert_allclose(coriolis_matrix(ARM, q, dq) @ dq, Mdot @ dq - dTdq, atol=1e-12)


@pytest.mark.parametrize("q,dq", STATES)
def test_gravity_is_gradient_of_potential(q, dq):
    """Catches the eq. (44) misprint (m1 r2 instead of m1 r1)."""
    q = jnp.asarray(q)
    np.testing.assert_allclose(gravity_vector(ARM, q), jax.grad(lambda x: potential_energy(ARM, x))(q),
                               atol=1e-12)


@pytest.mark.parametrize("q,dq", STATES)
def test_jacobian_of_tip_position(q, dq):
    def tip(x):
        return jnp.stack([ARM.l1 * jnp.cos(x[0]) + ARM.l2 * jnp.cos(x[0] + x[1]),
                          ARM.l1 * jnp.sin(x[0]) + ARM.l2 * jnp.sin(x[0] + x[1])])

    q = jnp.asarray(q)
    np.testing.assert_allclose(jacobian(ARM, q), jax.jacfwd(tip)(q), atol=1e-14)


def test_mass_matrix_from_kinetic_energy_of_links():
    """M from the links' COM velocities and rotation rates (independent formula)."""
    q = jnp.array([0.3, -0.7])

    def T(dq):
        a1, a12 = q[0], q[0] + q[1]
        v1 = ARM.r1 * dq[0] * jnp.array([-jnp.sin(a1), jnp.cos(a1)])
        v2 = ARM.l1 * dq[0] * jnp.array([-jnp.sin(a1), jnp.cos(a1)]) + ARM.r2 * (dq[0] + dq[1]) * jnp.array(
            [-jnp.sin(a12), jnp.cos(a12)])
        return 0.5 * (ARM.m1 * v1 @ v1 + ARM.m2 * v2 @ v2 + ARM.I1 * dq[0] ** 2
                      + ARM.I2 * (dq[0] + dq[1]) ** 2)

    np.testing.assert_allclose(mass_matrix(ARM, q), jax.hessian(T)(jnp.zeros(2)), atol=1e-14)


def test_unforced_arm_conserves_energy():
    """T + V drifts by under 1e-8 relative over 10 s (RK4, dt = 1e-3)."""

    def f(t, y, args):
        ddq = forward_dynamics(ARM, y.q, y.dq, jnp.zeros(2))
        return LoopState(y.dq, ddq, ()), None

    def energy(y):
        return kinetic_energy(ARM, y.q, y.dq) + potential_energy(ARM, y.q)

    @jax.jit
    def run(y0):
        def body(y, k):
            y, _ = rk4_step(f, k * 1e-3, y, 1e-3, None)
            return y, energy(y)

        return jax.lax.scan(body, y0, jnp.arange(10_000))[1]

    y0 = LoopState(jnp.array([0.4, -0.3]), jnp.array([1.0, -2.0]), ())
    e = np.asarray(run(y0))
    e0 = float(energy(y0))
    assert np.max(np.abs(e - e0)) / abs(e0) < 1e-8


def test_solve_small_equals_linalg_solve_for_spd_matrices():
    """The unrolled elimination (n <= 8) and Cramer's rule (n = 2) against LAPACK."""
    from ftdo_jax.arm import solve_small

    for n in (2, 3, 4, 6, 8):
        rng = np.random.default_rng(n)
        a = rng.standard_normal((n, n))
        m = a @ a.T + n * np.eye(n)
        b = rng.standard_normal(n)
        np.testing.assert_allclose(solve_small(jnp.asarray(m), jnp.asarray(b)),
                                   np.linalg.solve(m, b), rtol=1e-12, atol=1e-12)
