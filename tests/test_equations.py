"""Every equation the library implements, against an independent NumPy transcription.

Each test evaluates a library function at random inputs (several seeds, random
gains within their allowed ranges, errors of both signs) and compares it with
the paper's formula written out here in NumPy, from the paper's text and
docs/paper-notes.md, not from the library's code. Tolerance 1e-12 relative
(float64, tests/conftest.py), except where a test says otherwise.

Equations: sig^p (erratum 3) and its C¹ regularisation; eqs. (13), (15) and
its time derivative, (19), (21), (38) of B-FTTC; (30), (31) of the FTDO;
(42)–(45) of the two-link arm with erratum 1, and eq. (8); the planar chain's
M, C, G, J from its Lagrangian; (10); the bounds (18), (25), (29), (37); the
metrics and their online accumulators; the computed-torque PD law; the two
readings of eq. (47) (ftdo_jax/controllers/nstsmc.py, nstsmc_rate.py).

docs/mutation.md reports a mutation run over the equation modules with this
module as its test command.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import bounds, metrics, observer, online
from ftdo_jax.arm import (
    TwoLinkArm,
    bias,
    coriolis_matrix,
    forward_dynamics,
    gravity_vector,
    inverse_dynamics,
    jacobian,
    kinetic_energy,
    mass_matrix,
    matvec,
    potential_energy,
    solve_small,
    two_link_coriolis_entries,
    two_link_gravity_entries,
    two_link_jacobian_entries,
    two_link_mass_entries,
)
from ftdo_jax.controllers import bfttc, ctpd, nstsmc, nstsmc_rate
from ftdo_jax.disturbance import lumped_uncertainty
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains
from ftdo_jax.planar import (
    PlanarArm,
    com_positions,
    default_planar_arm,
    end_effector,
    joint_positions,
    link_angles,
    link_kinetic_energy,
    n_perturbation_factors,
    perturb_planar_arm,
)
from ftdo_jax.powers import sig, sig_powers, slope_at_zero
from ftdo_jax.simulate import Trajectory

SEEDS = [0, 1, 2, 3]
RTOL = 1e-12
#: (m, n): positive odd integers, m < n
MN = [(1, 3), (3, 5), (5, 7), (7, 11), (9, 13), (11, 13)]


def close(actual, expected, rtol=RTOL):
    expected = np.asarray(expected, dtype=float)
    scale = max(1.0, float(np.max(np.abs(expected)))) if expected.size else 1.0
    np.testing.assert_allclose(np.asarray(actual, dtype=float), expected, rtol=rtol,
                               atol=rtol * scale)


# --------------------------------------------------------------------------- transcriptions


def np_sig(x, p):
    """sig^p(x) = sign(x) |x|^p (erratum 3)."""
    x = np.asarray(x, dtype=float)
    return np.sign(x) * np.abs(x) ** p


def np_sig_eps(x, p, eps):
    """sig^p with the C¹ polynomial a x + b x|x| on |x| < eps (eps = 0: exact)."""
    x = np.asarray(x, dtype=float)
    if eps == 0.0:
        return np_sig(x, p)
    a, b = (2 - p) * eps ** (p - 1), (p - 1) * eps ** (p - 2)
    return np.where(np.abs(x) >= eps, np_sig(x, p), a * x + b * x * np.abs(x))


def np_dsig(x, p):
    """d sig^p / dx = p |x|^(p−1) (x ≠ 0)."""
    return p * np.abs(np.asarray(x, dtype=float)) ** (p - 1.0)


def np_arm_params(rng):
    """Random physical parameters of a two-link arm; r1 ≠ r2 so erratum 1 matters."""
    return dict(m1=rng.uniform(0.5, 3.0), m2=rng.uniform(0.3, 2.0), l1=rng.uniform(0.2, 0.6),
                l2=rng.uniform(0.2, 0.6), I1=rng.uniform(0.01, 0.1), I2=rng.uniform(0.01, 0.1),
                r1=rng.uniform(0.05, 0.2), r2=rng.uniform(0.21, 0.3), g=rng.uniform(5.0, 12.0))


def np_M(P, q):
    """Eq. (42)."""
    c2 = np.cos(q[1])
    m11 = P["m1"] * P["r1"] ** 2 + P["m2"] * (P["l1"] ** 2 + P["r2"] ** 2
                                              + 2 * P["l1"] * P["r2"] * c2) + P["I1"] + P["I2"]
    m12 = P["m2"] * (P["r2"] ** 2 + P["l1"] * P["r2"] * c2) + P["I2"]
    m22 = P["m2"] * P["r2"] ** 2 + P["I2"]
    return np.array([[m11, m12], [m12, m22]])


def np_C(P, q, dq):
    """Eq. (43)."""
    s2 = np.sin(q[1])
    k = P["m2"] * P["l1"] * P["r2"]
    return np.array([[-k * dq[1] * s2, -k * (dq[0] + dq[1]) * s2], [k * dq[0] * s2, 0.0]])


def np_G(P, q):
    """Eq. (44) with erratum 1: (m1 r1 + m2 l1) g cos q1, not m1 r2."""
    g = P["g"]
    g2 = P["m2"] * P["r2"] * g * np.cos(q[0] + q[1])
    return np.array([(P["m1"] * P["r1"] + P["m2"] * P["l1"]) * g * np.cos(q[0]) + g2, g2])


def np_J(P, q):
    """Eq. (45)."""
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    return np.array([[-(P["l1"] * s1 + P["l2"] * s12), -P["l2"] * s12],
                     [P["l1"] * c1 + P["l2"] * c12, P["l2"] * c12]])


def np_V(P, q):
    """Potential energy whose gradient is the corrected eq. (44)."""
    return P["g"] * (P["m1"] * P["r1"] * np.sin(q[0])
                     + P["m2"] * (P["l1"] * np.sin(q[0]) + P["r2"] * np.sin(q[0] + q[1])))


def np_Mdot(P, q, dq):
    """dM/dt along q̇ (differentiating eq. (42) by hand)."""
    d = -P["m2"] * P["l1"] * P["r2"] * np.sin(q[1]) * dq[1]
    return np.array([[2 * d, d], [d, 0.0]])


def np_Cv_rate(P, q, v, a):
    """d/dt [C(q, v) v] along q̇ = v, v̇ = a; C(q, v) v = [−h(2 v1 v2 + v2²), h v1²]."""
    k = P["m2"] * P["l1"] * P["r2"]
    h, hd = k * np.sin(q[1]), k * np.cos(q[1]) * v[1]
    return np.array([-hd * (2 * v[0] * v[1] + v[1] ** 2)
                     - h * (2 * a[0] * v[1] + 2 * v[0] * a[1] + 2 * v[1] * a[1]),
                     hd * v[0] ** 2 + 2 * h * v[0] * a[0]])


def np_Gdot(P, q, dq):
    g = P["g"]
    a = (P["m1"] * P["r1"] + P["m2"] * P["l1"]) * g
    b = P["m2"] * P["r2"] * g
    s12 = np.sin(q[0] + q[1])
    g2 = -b * s12 * (dq[0] + dq[1])
    return np.array([-a * np.sin(q[0]) * dq[0] + g2, g2])


def rand_gains(rng, n_joints=2):
    m, n = MN[rng.integers(len(MN))]
    vec = lambda lo, hi: jnp.asarray(rng.uniform(lo, hi, n_joints))  # noqa: E731
    return Gains(k0=rng.uniform(0.1, 3.0), k1=rng.uniform(1.0, 30.0),
                 alpha=rng.uniform(1.0, 30.0), beta=rng.uniform(0.5, 10.0),
                 kappa1=vec(1.0, 50.0), kappa2=vec(0.5, 10.0), kappa3=vec(0.5, 10.0),
                 kappa4=vec(1.0, 1000.0), alpha1=rng.uniform(0.2, 0.9),
                 beta1=rng.uniform(1.2, 3.0), m=m, n=n)


def g_np(gains):
    """The gains as NumPy arrays (one value per joint where per joint)."""
    return {k: np.asarray(getattr(gains, k), dtype=float)
            for k in ("k0", "k1", "alpha", "beta", "kappa1", "kappa2", "kappa3", "kappa4",
                      "alpha1", "beta1")}


def rand_reference(rng, n_joints=2):
    """q_d(t) = o + A sin(w t + φ) and its first three derivatives, in NumPy."""
    A, w = rng.uniform(0.2, 1.5, n_joints), rng.uniform(0.3, 3.0, n_joints)
    ph, o = rng.uniform(-np.pi, np.pi, n_joints), rng.uniform(-0.5, 0.5, n_joints)

    def ref(t):
        return jnp.asarray(o) + jnp.asarray(A) * jnp.sin(jnp.asarray(w) * t + jnp.asarray(ph))

    def jets(t):
        x = w * t + ph
        return (o + A * np.sin(x), A * w * np.cos(x), -A * w**2 * np.sin(x),
                -A * w**3 * np.cos(x))

    return ref, jets


def signed(rng, n, lo=0.05, hi=2.0):
    """n values with |x| in [lo, hi] and random signs (at least one negative)."""
    x = rng.uniform(lo, hi, n) * rng.choice([-1.0, 1.0], n)
    x[0] = -abs(x[0])
    return x


# --------------------------------------------------------------------------- signed powers


@pytest.mark.parametrize("seed", SEEDS)
def test_sig_exact_is_signed_power(seed):
    rng = np.random.default_rng(seed)
    x = signed(rng, 7, 1e-3, 5.0)
    ps = rng.uniform(0.1, 3.0, 3)
    for p in ps:
        close(sig(jnp.asarray(x), p, eps=0.0), np_sig(x, p))
    for got, p in zip(sig_powers(jnp.asarray(x), tuple(ps), 0.0), ps, strict=True):
        close(got, np_sig(x, p))


@pytest.mark.parametrize("seed", SEEDS)
def test_sig_regularised_polynomial_inside_exact_outside(seed):
    """|x| < eps: a x + b x|x|, a = (2 − p) eps^(p−1), b = (p − 1) eps^(p−2); else sig^p."""
    rng = np.random.default_rng(seed)
    eps = 10.0 ** rng.uniform(-4, -1)
    p = rng.uniform(0.2, 2.5)
    inside = signed(rng, 5, 0.01 * eps, 0.99 * eps)
    outside = signed(rng, 5, 1.01 * eps, 3.0)
    x = np.concatenate([inside, outside, [eps, -eps, 0.0]])
    a = (2 - p) * eps ** (p - 1)
    b = (p - 1) * eps ** (p - 2)
    want = np.where(np.abs(x) >= eps, np_sig(x, p), a * x + b * x * np.abs(x))
    close(sig(jnp.asarray(x), p, eps), want)
    # its slope: a + 2 b |x| inside, p |x|^(p−1) outside
    d = jax.vmap(jax.grad(lambda s: sig(s, p, eps)))(jnp.asarray(x[:-1]))
    dwant = np.where(np.abs(x[:-1]) >= eps, np_dsig(x[:-1], p), a + 2 * b * np.abs(x[:-1]))
    close(d, dwant, rtol=1e-10)
    assert float(slope_at_zero(p, eps)) == pytest.approx(a, rel=1e-14)


def test_sig_exact_floor_and_slope_at_zero():
    """eps = 0: value 0 below √tiny of the dtype (and at 0), finite slopes there."""
    tiny = float(np.sqrt(np.finfo(np.float64).tiny))
    x = jnp.asarray([0.0, 0.5 * tiny, -0.5 * tiny, 4.0 * tiny])
    got = np.asarray(sig(x, 0.7, eps=0.0))
    assert got[0] == 0.0 and got[1] == 0.0 and got[2] == 0.0
    close(got[3], np_sig(4.0 * tiny, 0.7))
    d = jax.vmap(jax.grad(lambda s: sig(s, 0.7, eps=0.0)))(x[:3])
    assert np.all(np.asarray(d) == 0.0)
    assert slope_at_zero(1.0, 0.0) == 1.0
    assert slope_at_zero(0.7, 0.0) == 0.0 and slope_at_zero(1.5, 0.0) == 0.0


@pytest.mark.parametrize("eps", [-1e-3, float("nan")])
def test_sig_refuses_bad_eps(eps):
    with pytest.raises(ConfigError, match="eps"):
        sig(jnp.ones(2), 0.5, eps)
    with pytest.raises(ConfigError, match="eps"):
        slope_at_zero(0.5, eps)


# --------------------------------------------------------------------------- two-link arm


@pytest.mark.parametrize("seed", SEEDS)
def test_two_link_arm_eqs_42_to_45(seed):
    rng = np.random.default_rng(seed)
    P = np_arm_params(rng)
    arm = TwoLinkArm(**P)
    for _ in range(3):
        q, dq = signed(rng, 2, 0.05, 3.0), signed(rng, 2, 0.05, 3.0)
        close(mass_matrix(arm, jnp.asarray(q)), np_M(P, q))
        close(coriolis_matrix(arm, jnp.asarray(q), jnp.asarray(dq)), np_C(P, q, dq))
        close(gravity_vector(arm, jnp.asarray(q)), np_G(P, q))
        close(jacobian(arm, jnp.asarray(q)), np_J(P, q))
        close(potential_energy(arm, jnp.asarray(q)), np_V(P, q))
        close(kinetic_energy(arm, jnp.asarray(q), jnp.asarray(dq)), 0.5 * dq @ np_M(P, q) @ dq)
        # entries of a batch of states (a pair of equally shaped arrays)
        qb = rng.uniform(-3, 3, (2, 4))
        dqb = rng.uniform(-3, 3, (2, 4))
        m11, m12, m22 = two_link_mass_entries(arm, jnp.asarray(qb))
        c11, c12, c21, c22 = two_link_coriolis_entries(arm, jnp.asarray(qb), jnp.asarray(dqb))
        g1, g2 = two_link_gravity_entries(arm, jnp.asarray(qb))
        j11, j12, j21, j22 = two_link_jacobian_entries(arm, jnp.asarray(qb))
        for k in range(4):
            close([[m11[k], m12[k]], [m12[k], m22[k]]], np_M(P, qb[:, k]))
            close([[c11[k], c12[k]], [c21[k], c22[k]]], np_C(P, qb[:, k], dqb[:, k]))
            close([g1[k], g2[k]], np_G(P, qb[:, k]))
            close([[j11[k], j12[k]], [j21[k], j22[k]]], np_J(P, qb[:, k]))


@pytest.mark.parametrize("seed", SEEDS)
def test_gravity_is_gradient_of_potential_erratum_1(seed):
    """G = ∇V holds only with m1 r1 in eq. (44); with r1 ≠ r2 the paper's m1 r2 fails."""
    rng = np.random.default_rng(seed)
    P = np_arm_params(rng)
    q = signed(rng, 2, 0.05, 3.0)
    grad = jax.grad(lambda x: potential_energy(TwoLinkArm(**P), x))(jnp.asarray(q))
    close(gravity_vector(TwoLinkArm(**P), jnp.asarray(q)), grad)
    paper = np_G(P, q) + np.array([P["m1"] * (P["r2"] - P["r1"]) * P["g"] * np.cos(q[0]), 0.0])
    assert not np.allclose(np.asarray(grad), paper, rtol=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
def test_eq_8_forward_and_inverse_dynamics(seed):
    """q̈ = M⁻¹(τ − C q̇ − G − Jᵀ f) and τ = M q̈ + C q̇ + G."""
    rng = np.random.default_rng(seed)
    P = np_arm_params(rng)
    arm = TwoLinkArm(**P)
    q, dq, tau, f = (signed(rng, 2, 0.1, 3.0) for _ in range(4))
    Mi = np.linalg.inv(np_M(P, q))
    rhs = tau - np_C(P, q, dq) @ dq - np_G(P, q)
    close(forward_dynamics(arm, *map(jnp.asarray, (q, dq, tau))), Mi @ rhs)
    close(forward_dynamics(arm, *map(jnp.asarray, (q, dq, tau, f))),
          Mi @ (rhs - np_J(P, q).T @ f))
    acc = signed(rng, 2, 0.1, 3.0)
    close(inverse_dynamics(arm, *map(jnp.asarray, (q, dq, acc))),
          np_M(P, q) @ acc + np_C(P, q, dq) @ dq + np_G(P, q))
    # eq. (10): ω = −M⁻¹ Jᵀ f
    close(lumped_uncertainty(arm, jnp.asarray(q), jnp.asarray(f)), -Mi @ np_J(P, q).T @ f)


class _OwnBiasArm(TwoLinkArm):
    """A two-link arm whose type registers its own bias (as the spatial arm does):
    C q̇ + G plus a term of its own, so that a path that forms the bias from C and
    G instead of calling :func:`ftdo_jax.arm.bias` gives other numbers."""


@bias.register
def _(arm: _OwnBiasArm, q, dq):
    P = {k: float(getattr(arm, k)) for k in ("m1", "m2", "l1", "l2", "I1", "I2", "r1", "r2",
                                              "g")}
    q, dq = np.asarray(q), np.asarray(dq)
    return jnp.asarray(np_C(P, q, dq) @ dq + np_G(P, q) + np.array([0.3, -0.7]) * q)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_eq_8_with_an_arm_of_its_own_bias(seed):
    """An arm type that registers :func:`ftdo_jax.arm.bias` has eq. (8) formed with
    it, q̈ = M⁻¹(τ − bias − Jᵀ f) and τ = M q̈ + bias; the others do not."""
    from ftdo_jax.arm import has_own_bias

    rng = np.random.default_rng(seed)
    P = np_arm_params(rng)
    arm = _OwnBiasArm(**P)
    assert has_own_bias(arm) and not has_own_bias(TwoLinkArm(**P))
    q, dq, tau, f, acc = (signed(rng, 2, 0.1, 3.0) for _ in range(5))
    b = np_C(P, q, dq) @ dq + np_G(P, q) + np.array([0.3, -0.7]) * q
    Mi = np.linalg.inv(np_M(P, q))
    close(forward_dynamics(arm, *map(jnp.asarray, (q, dq, tau))), Mi @ (tau - b))
    close(forward_dynamics(arm, *map(jnp.asarray, (q, dq, tau, f))),
          Mi @ (tau - b - np_J(P, q).T @ f))
    close(inverse_dynamics(arm, *map(jnp.asarray, (q, dq, acc))), np_M(P, q) @ acc + b)


@pytest.mark.parametrize("n", [1, 3])
def test_planar_arm_optional_com_and_inertia(n):
    """docs/planar.md: com defaults to mid-length and inertia to m·com² (a point
    mass at the centre of mass); given values are kept; tuples, lists and arrays
    alike; one link too."""
    rng = np.random.default_rng(n)
    m, L = rng.uniform(0.5, 2.0, n), rng.uniform(0.2, 0.5, n)
    for kind in (tuple, list, jnp.asarray):
        arm = PlanarArm(mass=kind(m.tolist()), length=kind(L.tolist()))
        close(arm.com, L / 2)
        close(arm.inertia, m * (L / 2) ** 2)
    c = rng.uniform(0.05, 0.2, n)
    arm = PlanarArm(mass=tuple(m), length=tuple(L), com=tuple(c))
    close(arm.com, c)
    close(arm.inertia, m * c**2)
    arm = PlanarArm(mass=tuple(m), length=tuple(L), com=tuple(c), inertia=tuple(2 * c))
    close(arm.inertia, 2 * c)


def test_planar_float32_keeps_float32():
    """A float32 chain gives float32 M and joint positions (a float32 rollout)."""
    arm = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), default_planar_arm(3))
    q = jnp.asarray([0.1, -0.3, 0.5], jnp.float32)
    assert mass_matrix(arm, q).dtype == jnp.float32
    assert joint_positions(arm, q).dtype == jnp.float32


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 9])
def test_matvec_and_solve_small(n):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(n, n))
    m = a @ a.T + n * np.eye(n)
    b = rng.normal(size=n)
    close(matvec(jnp.asarray(m), jnp.asarray(b)), m @ b)
    close(solve_small(jnp.asarray(m), jnp.asarray(b)), np.linalg.solve(m, b), rtol=1e-11)
    # a non-symmetric 2×2 (Cramer's rule uses both off-diagonal entries)
    m2 = np.array([[2.0, 0.3], [-0.7, 1.5]])
    close(solve_small(jnp.asarray(m2), jnp.asarray([0.4, -1.1])),
          np.linalg.solve(m2, [0.4, -1.1]))


def test_matvec_wide_and_vector():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(3, 9))
    x = rng.normal(size=9)
    close(matvec(jnp.asarray(a), jnp.asarray(x)), a @ x)
    v = rng.normal(size=4)
    close(matvec(jnp.asarray(v), jnp.asarray(v)), v @ v)


# --------------------------------------------------------------------------- planar chain


def np_planar(mass, length, com, inertia, g, q, dq):
    """M, C, G, J, V, T of a planar chain from its links' Jacobians (not the library's
    closed form): p_ci = Σ_{a<i} l_a u(θ_a) + r_i u(θ_i), θ = S q."""
    n = len(mass)
    S = np.tril(np.ones((n, n)))
    th = S @ q
    u = np.stack([np.cos(th), np.sin(th)])      # (2, n)
    du = np.stack([-np.sin(th), np.cos(th)])    # u'(θ)
    coef = np.zeros((n, n))                      # coef[i, a]: lever of angle a on com i
    for i in range(n):
        coef[i, :i] = length[:i]
        coef[i, i] = com[i]
    A = [du * coef[i] for i in range(n)]         # ∂p_ci/∂θ, (2, n)
    M = sum(mass[i] * S.T @ A[i].T @ A[i] @ S + inertia[i] * np.outer(S[i], S[i])
            for i in range(n))
    # ∂M/∂q_k by differentiating A_i: ∂A_i/∂θ_c has the one column −coef[i, c] u(θ_c)
    dM_dth = []
    for c in range(n):
        d = np.zeros((n, n))
        for i in range(n):
            dA = np.zeros((2, n))
            dA[:, c] = -coef[i, c] * u[:, c]
            d += mass[i] * S.T @ (dA.T @ A[i] + A[i].T @ dA) @ S
        dM_dth.append(d)
    dM = [sum(dM_dth[c] * S[c, k] for c in range(n)) for k in range(n)]  # ∂M/∂q_k
    C = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            C[i, j] = sum(0.5 * (dM[k][i, j] + dM[j][i, k] - dM[i][j, k]) * dq[k]
                          for k in range(n))
    G = g * sum(mass[i] * (A[i] @ S)[1] for i in range(n))
    J = (du * np.asarray(length)) @ S
    pc = np.stack([sum(coef[i, a] * u[:, a] for a in range(n)) for i in range(n)])
    V = g * np.sum(np.asarray(mass) * pc[:, 1])
    T = 0.5 * dq @ M @ dq
    return M, C, G, J, V, T, pc


def rand_planar(rng, n):
    mass = rng.uniform(0.2, 2.0, n)
    length = rng.uniform(0.1, 0.5, n)
    com = length * rng.uniform(0.2, 0.8, n)
    inertia = rng.uniform(0.005, 0.1, n)
    return mass, length, com, inertia, rng.uniform(5.0, 12.0)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("seed", [0, 1])
def test_planar_chain_from_lagrangian(n, seed):
    rng = np.random.default_rng(seed + 10 * n)
    mass, length, com, inertia, g = rand_planar(rng, n)
    arm = PlanarArm(mass=tuple(mass), length=tuple(length), com=tuple(com),
                    inertia=tuple(inertia), g=g)
    q, dq = signed(rng, n, 0.05, 3.0), signed(rng, n, 0.05, 3.0)
    M, C, G, J, V, T, pc = np_planar(mass, length, com, inertia, g, q, dq)
    qj, dqj = jnp.asarray(q), jnp.asarray(dq)
    close(mass_matrix(arm, qj), M)
    close(coriolis_matrix(arm, qj, dqj), C)
    close(gravity_vector(arm, qj), G)
    close(jacobian(arm, qj), J)
    close(potential_energy(arm, qj), V)
    close(link_kinetic_energy(arm, qj, dqj), T)
    close(com_positions(arm, qj), pc)
    close(link_angles(qj), np.cumsum(q))
    th = np.cumsum(q)
    joints = np.concatenate([[[0.0, 0.0]], np.cumsum(
        np.asarray(length)[:, None] * np.stack([np.cos(th), np.sin(th)], -1), axis=0)])
    close(joint_positions(arm, qj), joints)
    close(end_effector(arm, qj), joints[-1])


@pytest.mark.parametrize("seed", SEEDS)
def test_planar_two_links_equal_eqs_42_to_45(seed):
    rng = np.random.default_rng(seed)
    P = np_arm_params(rng)
    arm = PlanarArm.from_two_link(TwoLinkArm(**P))
    q, dq = signed(rng, 2, 0.05, 3.0), signed(rng, 2, 0.05, 3.0)
    close(mass_matrix(arm, jnp.asarray(q)), np_M(P, q))
    close(coriolis_matrix(arm, jnp.asarray(q), jnp.asarray(dq)), np_C(P, q, dq))
    close(gravity_vector(arm, jnp.asarray(q)), np_G(P, q))
    close(jacobian(arm, jnp.asarray(q)), np_J(P, q))


@pytest.mark.parametrize("seed", [0, 1])
def test_planar_payload_and_scaling(seed):
    """Scaled links plus a point payload at the tip: mass, centre of mass and
    inertia (parallel-axis rule) of the last link."""
    rng = np.random.default_rng(seed)
    n = 3
    mass, length, com, inertia, g = rand_planar(rng, n)
    arm = PlanarArm(mass=tuple(mass), length=tuple(length), com=tuple(com),
                    inertia=tuple(inertia), g=g)
    f = rng.uniform(0.5, 1.5, 3 * n)
    pay = rng.uniform(0.1, 1.0)
    out = perturb_planar_arm(arm, jnp.asarray(f), pay)
    m, i_, r = mass * f[:n], inertia * f[n:2 * n], com * f[2 * n:]
    m_last = m[-1] + pay
    r_last = (m[-1] * r[-1] + pay * length[-1]) / m_last
    i_last = i_[-1] + m[-1] * (r[-1] - r_last) ** 2 + pay * (length[-1] - r_last) ** 2
    close(out.mass, np.r_[m[:-1], m_last])
    close(out.com, np.r_[r[:-1], r_last])
    close(out.inertia, np.r_[i_[:-1], i_last])
    close(out.length, length)
    assert n_perturbation_factors(arm) == 3 * n


def test_default_planar_arm_links():
    two = TwoLinkArm()
    arm = default_planar_arm(4)
    close(arm.mass, [two.m1, two.m2, 0.30, 0.30])
    close(arm.length, [two.l1, two.l2, 0.10, 0.10])
    close(arm.com, [two.r1, two.r2, 0.05, 0.05])
    close(arm.inertia, [two.I1, two.I2, 0.30 * 0.05**2, 0.30 * 0.05**2])
    one = default_planar_arm(1)
    close(one.mass, [two.m1])
    assert one.g == two.g


# --------------------------------------------------------------------------- B-FTTC


def np_kinematic(gn, mn, e1, vd):
    """Eq. (15): α_v = v_d − α sig^{2−m/n}(e1) − β sig^{m/n}(e1) − k0 e1."""
    return vd - gn["alpha"] * np_sig(e1, 2 - mn) - gn["beta"] * np_sig(e1, mn) - gn["k0"] * e1


def np_kinematic_rate(gn, mn, e1, de1, ad):
    """d/dt of eq. (15): a_d − [α (2 − m/n)|e1|^{1−m/n} + β (m/n)|e1|^{m/n−1} + k0] ė1."""
    return ad - (gn["alpha"] * np_dsig(e1, 2 - mn) + gn["beta"] * np_dsig(e1, mn)
                 + gn["k0"]) * de1


def np_bracket(gn, mn, e2, dalpha, omega_hat):
    """Bracket of eqs. (21)/(38): −k1 e2 − α sig^{2−m/n}(e2) − β sig^{m/n}(e2) + α̇_v − ω̂."""
    return (-gn["k1"] * e2 - gn["alpha"] * np_sig(e2, 2 - mn) - gn["beta"] * np_sig(e2, mn)
            + dalpha - omega_hat)


def np_omega_hat(gn, E):
    """Eq. (31): κ1 E + κ2 sig^{α1}(E) + κ3 sig^{β1}(E) + κ4 tanh(E)."""
    return (gn["kappa1"] * E + gn["kappa2"] * np_sig(E, gn["alpha1"])
            + gn["kappa3"] * np_sig(E, gn["beta1"]) + gn["kappa4"] * np.tanh(E))


def kinematic_case(seed):
    """Random gains (and their NumPy values, m/n), a reference, a time and its jets."""
    rng = np.random.default_rng(seed)
    gains = rand_gains(rng)
    ref, jets = rand_reference(rng)
    t = rng.uniform(0.0, 10.0)
    return rng, gains, g_np(gains), gains.m / gains.n, ref, t, jets(t)


@pytest.mark.parametrize("eps", [0.0, 1e-4])
@pytest.mark.parametrize("seed", SEEDS)
def test_bfttc_eqs_13_15_19(seed, eps):
    rng, gains, gn, mn, ref, t, (qd, vd, ad, _) = kinematic_case(seed)
    e1 = signed(rng, 2, 0.01, 1.5)
    de1 = signed(rng, 2, 0.01, 3.0)
    q, dq = qd + e1, vd + de1
    tj, qj, dqj = jnp.asarray(t), jnp.asarray(q), jnp.asarray(dq)
    close(bfttc.tracking_error(tj, qj, ref), e1)
    close(bfttc.kinematic_law(tj, qj, gains, ref, eps), np_kinematic(gn, mn, e1, vd))
    a_v, da_v = bfttc.kinematic_law_and_rate(tj, qj, dqj, gains, ref, eps)
    close(a_v, np_kinematic(gn, mn, e1, vd))
    close(da_v, np_kinematic_rate(gn, mn, e1, de1, ad), rtol=1e-10)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_bfttc_eq_15_inside_the_regularisation_band(seed):
    """eq. (15) with an entry of e1 inside |x| < eps = 0.05: the law's powers take the
    eps it is given (the C¹ form of docs/paper-notes.md, erratum 3)."""
    rng, gains, gn, mn, ref, t, (qd, vd, _, _) = kinematic_case(seed)
    e1 = np.array([0.02, -0.6]) * rng.uniform(0.5, 1.0)
    want = (vd - gn["alpha"] * np_sig_eps(e1, 2 - mn, 0.05)
            - gn["beta"] * np_sig_eps(e1, mn, 0.05) - gn["k0"] * e1)
    close(bfttc.kinematic_law(jnp.asarray(t), jnp.asarray(qd + e1), gains, ref, 0.05), want)


@pytest.mark.parametrize("eps", [0.0, 0.05])
@pytest.mark.parametrize("seed", SEEDS)
def test_bfttc_torque_eqs_21_38(seed, eps):
    """e2 has one entry inside |x| < 1e-4 (the default eps) and, for eps = 0.05, one
    inside |x| < eps: the law must use the eps it is given."""
    rng = np.random.default_rng(seed)
    gains = rand_gains(rng)
    gn, mn = g_np(gains), gains.m / gains.n
    P = np_arm_params(rng)
    arm = TwoLinkArm(**P)
    q, dq = signed(rng, 2, 0.05, 2.0), signed(rng, 2, 0.05, 2.0)
    e2 = np.array([-rng.uniform(1e-6, 5e-5), rng.uniform(0.01, 0.04)])
    dalpha, wh = signed(rng, 2), signed(rng, 2)
    acc = (-gn["k1"] * e2 - gn["alpha"] * np_sig_eps(e2, 2 - mn, eps)
           - gn["beta"] * np_sig_eps(e2, mn, eps) + dalpha - wh)
    args = tuple(map(jnp.asarray, (e2, dalpha, wh)))
    close(bfttc.backstepping_acceleration(*args, gains, eps), acc)
    close(bfttc.backstepping_torque(arm, jnp.asarray(q), jnp.asarray(dq), *args, gains, eps),
          np_M(P, q) @ acc + np_C(P, q, dq) @ dq + np_G(P, q))


@pytest.mark.parametrize("seed", SEEDS)
def test_bfttc_laws_compose_the_equations(seed):
    """BFTTC: eq. (21) (ω̂ = 0); BFTTC_FTDO: eq. (38) with ω̂ of eq. (31), Γ̇ of eq. (31)."""
    rng = np.random.default_rng(seed)
    gains = rand_gains(rng)
    gn, mn = g_np(gains), gains.m / gains.n
    P = np_arm_params(rng)
    arm = TwoLinkArm(**P)
    ref, jets = rand_reference(rng)
    t = rng.uniform(0.0, 10.0)
    qd, vd, ad, _ = jets(t)
    e1, de1 = signed(rng, 2, 0.01, 1.5), signed(rng, 2, 0.01, 3.0)
    q, dq = qd + e1, vd + de1
    E = signed(rng, 2, 0.01, 2.0)
    gamma = dq - E
    a_v = np_kinematic(gn, mn, e1, vd)
    da_v = np_kinematic_rate(gn, mn, e1, de1, ad)
    e2 = dq - a_v
    Mq, Cq, Gq = np_M(P, q), np_C(P, q, dq), np_G(P, q)
    tj, qj, dqj = jnp.asarray(t), jnp.asarray(q), jnp.asarray(dq)

    acc0 = np_bracket(gn, mn, e2, da_v, 0.0)
    tau, dc, wh = bfttc.BFTTC.law(tj, qj, dqj, bfttc.BFTTC.init(gains, qj, dqj), gains, arm,
                                  ref, 0.0)
    close(tau, Mq @ acc0 + Cq @ dq + Gq, rtol=1e-10)
    close(wh, np.zeros(2))
    assert dc == ()
    a, _, _ = bfttc.BFTTC.accel(tj, qj, dqj, (), gains, arm, ref, 0.0)
    close(a, acc0, rtol=1e-10)

    omega_hat = np_omega_hat(gn, E)
    acc = np_bracket(gn, mn, e2, da_v, omega_hat)
    tau, dgamma, wh = bfttc.BFTTC_FTDO.law(tj, qj, dqj, jnp.asarray(gamma), gains, arm, ref, 0.0)
    close(wh, omega_hat)
    close(tau, Mq @ acc + Cq @ dq + Gq, rtol=1e-10)
    # Γ̇ = M⁻¹(τ − C v − G) + ω̂ of eq. (31), at the τ of eq. (38)
    close(dgamma, np.linalg.solve(Mq, Mq @ acc) + omega_hat, rtol=1e-10)
    a, dg2, _ = bfttc.BFTTC_FTDO.accel(tj, qj, dqj, jnp.asarray(gamma), gains, arm, ref, 0.0)
    close(a, acc, rtol=1e-10)
    close(dg2, acc + omega_hat, rtol=1e-10)
    close(bfttc.BFTTC_FTDO.init(gains, qj, dqj), dq)
    dtau = signed(rng, 2)
    close(bfttc.BFTTC_FTDO.torque_feedback(jnp.asarray(dgamma), arm, qj, jnp.asarray(dtau)),
          acc + omega_hat + np.linalg.solve(Mq, dtau), rtol=1e-10)


# --------------------------------------------------------------------------- FTDO


@pytest.mark.parametrize("eps", [0.0, 1e-4])
@pytest.mark.parametrize("seed", SEEDS)
def test_ftdo_eqs_30_31(seed, eps):
    rng = np.random.default_rng(seed)
    gains = rand_gains(rng)
    gn = g_np(gains)
    P = np_arm_params(rng)
    arm = TwoLinkArm(**P)
    v, gamma = signed(rng, 2, 0.05, 3.0), signed(rng, 2, 0.05, 3.0)
    E = v - gamma
    close(observer.observer_error(jnp.asarray(v), jnp.asarray(gamma)), E)
    # |E| up to 3: tanh(E) and E differ (κ4 tanh(E), not κ4 E)
    E = signed(rng, 2, 0.3, 3.0)
    close(observer.observer_estimate(jnp.asarray(E), gains, eps), np_omega_hat(gn, E))
    # inside the regularisation band the observer's powers take its eps (0.05 here)
    Es = signed(rng, 2, 0.001, 0.04)
    want = (gn["kappa1"] * Es + gn["kappa2"] * np_sig_eps(Es, gn["alpha1"], 0.05)
            + gn["kappa3"] * np_sig_eps(Es, gn["beta1"], 0.05) + gn["kappa4"] * np.tanh(Es))
    close(observer.observer_estimate(jnp.asarray(Es), gains, 0.05), want)
    q, tau = signed(rng, 2, 0.05, 3.0), signed(rng, 2, 0.5, 5.0)
    nom = np.linalg.solve(np_M(P, q), tau - np_C(P, q, v) @ v - np_G(P, q))
    close(observer.nominal_acceleration(arm, jnp.asarray(q), jnp.asarray(v), jnp.asarray(tau)),
          nom)
    wh = np_omega_hat(gn, E)
    close(observer.observer_rate(jnp.asarray(nom), jnp.asarray(wh)), nom + wh)
    close(observer.observer_init(jnp.asarray(v)), v)


# --------------------------------------------------------------------------- bounds


def np_bounds(gn, m, n, theta):
    """Eqs. (18), (25), (29), (37); T5 = T3 + T4."""
    lam1 = gn["alpha"] * 2.0 ** ((3 * n - m) / (2 * n))
    lam2 = gn["beta"] * 2.0 ** ((m + n) / (2 * n))
    p, q = m + n, 2 * n
    T1 = q * math.pi / (2 * math.sqrt(lam1 * lam2) * (q - p))
    T3 = n / (n - m) * (1 / gn["alpha"] + 2.0 ** ((n - m) / (2 * n)) / gn["beta"])
    a1, b1 = gn["alpha1"], gn["beta1"]
    k2, k3 = np.min(gn["kappa2"]), np.min(gn["kappa3"])
    T4 = (2.0 ** ((1 - a1) / 2) / (k2 * theta * (1 - a1))
          + 2.0 ** ((1 - b1) / 2) / (k3 * theta * (b1 - 1)))
    return T1, T1, T3, T4, T3 + T4


@pytest.mark.parametrize("seed", SEEDS)
def test_bounds_eqs_18_25_29_37(seed):
    rng = np.random.default_rng(seed)
    gains = rand_gains(rng)
    theta = rng.uniform(0.1, 1.0)
    want = np_bounds(g_np(gains), gains.m, gains.n, theta)
    got = bounds.fixed_time_bounds(gains, theta)
    close(list(got), list(want))
    close(bounds.bound_T1(gains), want[0])
    close(bounds.bound_T2(gains), want[1])
    close(bounds.bound_T3(gains), want[2])
    close(bounds.bound_T4(gains, theta), want[3])
    close(bounds.bound_T4(gains), np_bounds(g_np(gains), gains.m, gains.n, 1.0)[3])
    close(bounds.fixed_time_bounds(gains).T5, np_bounds(g_np(gains), gains.m, gains.n, 1.0)[4])
    # a traced θ goes through unchecked
    close(jax.jit(lambda th: bounds.fixed_time_bounds(gains, th).T4)(theta), want[3])


def test_bounds_paper_numbers():
    """docs/paper-notes.md: T1 = 0.51 s, T3 = 0.886 s, T4 = 0.859 s, T5 = 1.745 s."""
    b = bounds.fixed_time_bounds(Gains())
    assert round(float(b.T1), 2) == 0.51
    assert round(float(b.T3), 3) == 0.886
    assert round(float(b.T4), 3) == 0.859
    assert round(float(b.T5), 3) == 1.745


@pytest.mark.parametrize("theta", [0.0, -0.5, 1.0 + 1e-9])
def test_bounds_refuse_theta_outside_0_1(theta):
    with pytest.raises(ConfigError, match="theta"):
        bounds.fixed_time_bounds(Gains(), theta)


# --------------------------------------------------------------------------- metrics


def rand_signals(rng, N=24, n=2):
    h = rng.uniform(0.001, 0.05)
    t = np.arange(N + 1) * h
    q_ref = rng.normal(size=(N + 1, n))
    e1 = rng.normal(scale=0.01, size=(N + 1, n)) * np.exp(-np.arange(N + 1) / N)[:, None]
    tau = rng.normal(scale=5.0, size=(N + 1, n))
    omega = rng.normal(size=(N + 1, n))
    omega_hat = omega + rng.normal(scale=0.1, size=(N + 1, n))
    return h, t, q_ref, e1, tau, omega, omega_hat


def np_metrics(h, t, e1, tau, omega, omega_hat, tol, t_obs, t_ss):
    """The metrics as docs and the Metrics docstring define them (rectangle rule)."""
    over = np.max(np.abs(e1), axis=1) > tol
    idx = np.nonzero(over)[0]
    if idx.size == 0:
        tc = 0.0
    elif idx[-1] == len(t) - 1:
        tc = np.inf
    else:
        tc = t[idx[-1]]
    dtau = np.sum(np.abs(np.diff(tau, axis=0)), axis=1)
    ss = t[:-1] >= t_ss
    obs = t >= t_obs
    steady = t >= t_ss
    return dict(
        convergence_time=tc,
        rmse=np.sqrt(np.mean(e1**2)),
        iae=h * np.sum(np.abs(e1[:-1])),
        ise=h * np.sum(e1[:-1] ** 2),
        peak_torque=np.max(np.abs(tau)),
        chattering=np.sum(dtau) / (t[-1] - t[0]),
        observer_rms=np.sqrt(np.mean((omega_hat - omega)[obs] ** 2)),
        chattering_ss=np.sum(dtau[ss]) / (np.sum(ss) * h),
        rmse_ss=np.sqrt(np.mean(e1[steady] ** 2)),
    )


def metric_settings(rng, t, e1, case):
    """tol such that the last sample over it is inside (case 0), none (1), the last (2);
    windows that start between samples and hold several of them."""
    err = np.max(np.abs(e1), axis=1)
    tol = {0: float(np.sort(err)[-3]) * 0.999 if err[-1] < np.sort(err)[-3] * 0.999 else
           float(err[-1]) * 1.0001, 1: float(err.max()) * 1.01, 2: float(err[-1]) * 0.5}[case]
    N = len(t) - 1
    h = t[1] - t[0]
    t_obs = (rng.integers(1, N // 2) + 0.5) * h
    t_ss = (rng.integers(1, N // 2) + 0.5) * h
    return tol, t_obs, t_ss


@pytest.mark.parametrize("case", [0, 1, 2])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trajectory_metrics(seed, case):
    rng = np.random.default_rng(seed)
    h, t, q_ref, e1, tau, omega, omega_hat = rand_signals(rng)
    if case == 2:
        e1[-1] = 0.05
    tol, t_obs, t_ss = metric_settings(rng, t, e1, case)
    traj = Trajectory(t=jnp.asarray(t), q=jnp.asarray(q_ref + e1), dq=jnp.zeros_like(q_ref),
                      q_ref=jnp.asarray(q_ref), tau=jnp.asarray(tau), omega=jnp.asarray(omega),
                      omega_hat=jnp.asarray(omega_hat), ctrl_state=(),
                      diverged=jnp.asarray(False), t_diverged=jnp.asarray(jnp.inf))
    got = metrics.trajectory_metrics(traj, tol=tol, t_obs=t_obs, t_ss=t_ss)._asdict()
    want = np_metrics(h, t, e1, tau, omega, omega_hat, tol, t_obs, t_ss)
    assert set(got) == set(want)
    for k, v in want.items():
        close(got[k], v, rtol=1e-11)
    close(metrics.convergence_time(jnp.asarray(t), jnp.asarray(e1), tol),
          want["convergence_time"])


@pytest.mark.parametrize("case", [0, 1, 2])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_online_accumulators(seed, case):
    """accumulate over samples 0 … N, then finalize: the same metrics, and the
    tuner's extra sums (Σ τ², log-sum-exp of |τ|/T, Σ σ(log(max|e1|/tol)/s), ss ISE)."""
    rng = np.random.default_rng(seed)
    h, t, q_ref, e1, tau, omega, omega_hat = rand_signals(rng, N=16)
    if case == 2:
        e1[-1] = 0.05
    tol, t_obs, t_ss = metric_settings(rng, t, e1, case)
    T, s = rng.uniform(1.0, 10.0), rng.uniform(0.1, 1.0)
    N = len(t) - 1
    acc = online.init_accumulator(2, jnp.float64, fields=online.Accumulator._fields)
    for k in range(N + 1):
        acc = online.accumulate(acc, k, t[k], jnp.asarray(e1[k]), jnp.asarray(tau[k]),
                                jnp.asarray(omega[k]), jnp.asarray(omega_hat[k]), tol=tol,
                                t_obs=t_obs, last=k == N, t_ss=t_ss, temperature=T,
                                sharpness=s)
    got = online.finalize(acc, n_samples=N + 1, h=h, n_joints=2)._asdict()
    want = np_metrics(h, t, e1, tau, omega, omega_hat, tol, t_obs, t_ss)
    for k, v in want.items():
        close(got[k], v, rtol=1e-11)
    close(acc.tau_sq, np.sum(tau[:-1] ** 2))
    close(acc.lse, np.log(np.sum(np.exp(np.abs(tau) / T))))
    err = np.max(np.abs(e1[:-1]), axis=1)
    close(acc.soft_out, np.sum(1 / (1 + np.exp(-(np.log(err) - np.log(tol)) / s))))
    close(acc.ss_ise, np.sum(e1[:-1][t[:-1] >= t_ss] ** 2))
    # a partial accumulator keeps only what was asked for (and what that needs)
    part = online.init_accumulator(2, jnp.float64, fields=("ss_chatter",))
    assert part.prev_tau is not None and part.ss_count is not None and part.sum_sq is None


@pytest.mark.parametrize("seed", [0, 1])
def test_metric_edges_ties_and_one_sample_windows(seed):
    """The metrics at their edges, in the library and online: an error exactly at
    tol is not over it ("exceeds"), windows that start exactly on a sample include
    it, a window of one sample has a value (not NaN), only the first sample over
    tol gives its time, the time axis need not start at 0."""
    rng = np.random.default_rng(seed)
    h, t, _, e1, tau, omega, omega_hat = rand_signals(rng, N=12)
    t = t + rng.uniform(0.5, 2.0)  # t_0 > 0
    N = len(t) - 1
    zero = np.zeros_like(e1)  # q_ref = 0: e1 = q exactly, so a tie stays a tie
    tie, first = e1.copy(), e1.copy()
    tol_tie = 0.5 * float(np.max(np.abs(e1)))
    tie[0], tie[N - 3], tie[N - 2:] = 2 * tol_tie, [tol_tie, 0.0], 0.1 * tol_tie
    tol_first = float(np.max(np.abs(e1[1:]))) * 1.0001
    first[0] = 2 * tol_first
    # (errors, tol, t_obs, t_ss): one-sample observer window, one-step chattering
    # window; windows that start exactly on a sample
    for e, tol, t_obs, t_ss in [(tie, tol_tie, t[N], t[N - 1]),
                                (first, tol_first, t[3], t[5])]:
        want = np_metrics(h, t, e, tau, omega, omega_hat, tol, t_obs, t_ss)
        assert np.isfinite(want["observer_rms"]) and np.isfinite(want["chattering_ss"])
        close(metrics.convergence_time(jnp.asarray(t), jnp.asarray(e), tol),
              want["convergence_time"])
        traj = Trajectory(t=jnp.asarray(t), q=jnp.asarray(e), dq=jnp.asarray(zero),
                          q_ref=jnp.asarray(zero), tau=jnp.asarray(tau),
                          omega=jnp.asarray(omega), omega_hat=jnp.asarray(omega_hat),
                          ctrl_state=(), diverged=jnp.asarray(False),
                          t_diverged=jnp.asarray(jnp.inf))
        got = metrics.trajectory_metrics(traj, tol=tol, t_obs=t_obs, t_ss=t_ss)._asdict()
        for k, v in want.items():
            close(got[k], v, rtol=1e-11)
        # online, on times counted from 0 (as the rollout counts them)
        s = t - t[0]
        want = np_metrics(h, s, e, tau, omega, omega_hat, tol, s[N] if t_obs == t[N] else s[3],
                          s[N - 1] if t_ss == t[N - 1] else s[5])
        acc = online.init_accumulator(2, jnp.float64)
        for k in range(N + 1):
            acc = online.accumulate(acc, k, s[k], jnp.asarray(e[k]), jnp.asarray(tau[k]),
                                    jnp.asarray(omega[k]), jnp.asarray(omega_hat[k]), tol=tol,
                                    t_obs=t_obs - t[0], last=k == N, t_ss=t_ss - t[0])
        got = online.finalize(acc, n_samples=N + 1, h=h, n_joints=2)._asdict()
        for k, v in want.items():
            close(got[k], v, rtol=1e-11)


def test_trajectory_metrics_defaults_and_jit():
    """t_obs defaults to 0 (every sample), and the function runs under jit (no
    concrete check of a traced t)."""
    rng = np.random.default_rng(5)
    h, t, q_ref, e1, tau, omega, omega_hat = rand_signals(rng)
    traj = Trajectory(t=jnp.asarray(t), q=jnp.asarray(q_ref + e1), dq=jnp.zeros_like(q_ref),
                      q_ref=jnp.asarray(q_ref), tau=jnp.asarray(tau), omega=jnp.asarray(omega),
                      omega_hat=jnp.asarray(omega_hat), ctrl_state=(),
                      diverged=jnp.asarray(False), t_diverged=jnp.asarray(jnp.inf))
    want = np_metrics(h, t, e1, tau, omega, omega_hat, metrics.DEFAULT_TOL, 0.0, 0.2)
    close(metrics.trajectory_metrics(traj, t_ss=0.2).observer_rms, want["observer_rms"])
    got = jax.jit(lambda tr: metrics.trajectory_metrics(tr, tol=1e-3, t_obs=0.1, t_ss=0.2))(traj)
    close(got.ise, np_metrics(h, t, e1, tau, omega, omega_hat, 1e-3, 0.1, 0.2)["ise"])


def test_accumulate_each_sum_alone_and_its_dtypes():
    """Each sum kept alone equals the same sum kept with all others; ``last``
    defaults to False; no sum changes dtype (a scan carry)."""
    rng = np.random.default_rng(7)
    h, t, q_ref, e1, tau, omega, omega_hat = rand_signals(rng, N=8)
    N = len(t) - 1
    kw = dict(tol=float(np.median(np.abs(e1))), t_obs=t[2], t_ss=t[3], temperature=3.0,
              sharpness=0.5)

    def run(fields, last=True):
        acc = online.init_accumulator(2, jnp.float64, fields=fields)
        for k in range(N + 1):
            new = online.accumulate(acc, k, t[k], jnp.asarray(e1[k]), jnp.asarray(tau[k]),
                                    jnp.asarray(omega[k]), jnp.asarray(omega_hat[k]),
                                    **({"last": k == N} if last or k == N else {}), **kw)
            for a, b in zip(acc, new, strict=True):
                assert (a is None) == (b is None) and (a is None or a.dtype == b.dtype)
            acc = new
        return acc

    assert online.init_accumulator(2, jnp.float64, fields=("sum_sq",)).prev_tau is None
    full = run(online.Accumulator._fields)
    helpers = {"prev_tau", "obs_count", "ss_count", "prev_in_ss", "ss_sq_count"}  # kept with
    for f in set(online.Accumulator._fields) - helpers:  # the sum that needs them
        close(getattr(run((f,)), f), getattr(full, f))
    for a, b in zip(run(online.Accumulator._fields, last=False), full, strict=True):
        close(a, b)


def test_accumulator_float32_and_one_joint_windows():
    """A float32 accumulator stays float32 (a scan carry), the floor of the smooth
    convergence time included (an error of exactly 0); on one joint, windows of one
    sample give that sample's value."""
    f32 = jnp.float32
    acc = online.init_accumulator(1, f32, fields=online.Accumulator._fields)
    kw = dict(tol=1e-3, t_obs=0.2, t_ss=0.2, temperature=2.0, sharpness=0.5)
    samples = [(0.0, 0.3, 1.0, 0.5), (0.1, 0.0, -2.0, 0.25), (0.2, 0.02, 3.0, -1.5)]
    for k, (t, e, tau, dw) in enumerate(samples):
        new = online.accumulate(acc, k, jnp.asarray(t, f32), jnp.asarray([e], f32),
                                jnp.asarray([tau], f32), jnp.zeros(1, f32),
                                jnp.asarray([dw], f32), last=k == 2, **kw)
        for a, b in zip(acc, new, strict=True):
            assert a is None or (a.dtype == b.dtype and (a.dtype != jnp.float64)), a
        acc = new
    m = online.finalize(acc, n_samples=3, h=0.1, n_joints=1)
    close(m.observer_rms, 1.5, rtol=1e-6)  # one sample in the window: |ω̂ − ω| there
    close(m.rmse_ss, 0.02, rtol=1e-6)
    assert m.ise.dtype == f32


class _Y(NamedTuple):
    q: jax.Array
    dq: jax.Array


class _Out(NamedTuple):
    q_ref: jax.Array
    tau: jax.Array
    omega: jax.Array
    omega_hat: jax.Array


def _toy_field(t, y, args):
    """A damped oscillator tracking sin t, with a torque, ω and ω̂ to record."""
    q_ref = jnp.stack([jnp.sin(t), jnp.cos(t)])
    tau = -4.0 * (y.q - q_ref) - y.dq
    omega = jnp.stack([jnp.sin(3 * t), t])
    return _Y(y.dq, tau), _Out(q_ref, tau, omega, omega + 0.1 * y.q)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_recorders_equal_the_metrics_of_the_trajectory(dtype):
    """The study's online recorder (and the tuner's sums recorder with its
    defaults) over a rollout equal the metrics of the same rollout's saved
    trajectory, in the rollout's dtype."""
    from ftdo_jax.integrate import rollout, trajectory_recorder

    dt, n = 0.01, 60
    y0 = _Y(jnp.asarray([0.3, -0.2], dtype), jnp.zeros(2, dtype))
    run = lambda rec: rollout(_toy_field, y0, None, dt=dt, n_steps=n, recorder=rec,  # noqa: E731
                              include_final=True)
    ys, outs = run(trajectory_recorder()).saved
    t = np.arange(n + 1) * dt
    e1 = np.asarray(ys.q - outs.q_ref, float)
    tol, t_obs, t_ss = float(np.max(np.abs(e1[n // 2]))), 0.105, 0.205
    want = np_metrics(dt, t, e1, np.asarray(outs.tau, float), np.asarray(outs.omega, float),
                      np.asarray(outs.omega_hat, float), tol, t_obs, t_ss)
    rtol = 1e-11 if dtype == jnp.float64 else 1e-4
    got = run(online.metrics_recorder(2, dtype, h=dt, tol=tol, t_obs=t_obs, t_ss=t_ss)).record
    for k, v in want.items():
        assert getattr(got, k).dtype == dtype, k
        close(getattr(got, k), v, rtol=rtol)
    want0 = np_metrics(dt, t, e1, np.asarray(outs.tau, float), np.asarray(outs.omega, float),
                       np.asarray(outs.omega_hat, float), 0.0, 0.0, t_ss)
    sums = run(online.sums_recorder(2, dtype, ("last_over", "obs_sum", "sum_sq"),
                                    lambda acc, n_steps: acc)).record
    assert sums.peak is None and sums.sum_sq.dtype == dtype
    close(sums.last_over, n if np.isinf(want0["convergence_time"]) else
          round(want0["convergence_time"] / dt))
    close(np.sqrt(sums.obs_sum / (2 * (n + 1))), want0["observer_rms"], rtol=rtol)
    close(dt * sums.sum_sq, want0["ise"], rtol=rtol)


def test_init_accumulator_refuses_unknown_sums():
    with pytest.raises(ValueError, match="nonsense"):
        online.init_accumulator(2, jnp.float64, fields=("nonsense",))


# --------------------------------------------------------------------------- computed-torque PD


@pytest.mark.parametrize("seed", SEEDS)
def test_ctpd_law(seed):
    """τ = M(q̈_d − k_d ė − k_p e) + C q̇ + G."""
    rng = np.random.default_rng(seed)
    P = np_arm_params(rng)
    ref, jets = rand_reference(rng)
    t = rng.uniform(0, 10)
    qd, vd, ad, _ = jets(t)
    q, dq = signed(rng, 2, 0.05, 2.0), signed(rng, 2, 0.05, 2.0)
    kp, kd = rng.uniform(1, 200), rng.uniform(1, 50)
    gains = ctpd.PDGains(kp=kp, kd=kd)
    tau, dc, wh = ctpd.CTPD.law(jnp.asarray(t), jnp.asarray(q), jnp.asarray(dq),
                                ctpd.CTPD.init(gains, q, dq), gains, TwoLinkArm(**P), ref, 0.0)
    acc = ad - kd * (dq - vd) - kp * (q - qd)
    close(tau, np_M(P, q) @ acc + np_C(P, q, dq) @ dq + np_G(P, q), rtol=1e-10)
    close(wh, np.zeros(2))
    assert dc == ()


# --------------------------------------------------------------------------- NSTSMC (eq. 47)


def rand_nstsmc(rng, cls=nstsmc.NSTSMCGains, **extra):
    vec = lambda lo, hi: jnp.asarray(rng.uniform(lo, hi, 2))  # noqa: E731
    b, h = rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.4)
    ab = rng.uniform(1.1, 1.9)
    gh = ab + rng.uniform(0.2, 1.5)
    return cls(k2=vec(0.001, 0.1), k3=vec(0.05, 0.5), k4=vec(5.0, 60.0), k5=vec(1.0, 10.0),
               rho=rng.uniform(0.1, 0.9), a=ab * b, b=b, g=gh * h, h=h,
               gamma=rng.uniform(1.0, 20.0), sigma=rng.uniform(0.001, 0.1),
               rbf_span=rng.uniform(0.5, 2.0), rbf_width=rng.uniform(0.5, 2.0),
               nodes=int(rng.choice([9, 16])), **extra)


def ns_np(gains):
    return {k: np.asarray(getattr(gains, k), dtype=float)
            for k in ("k2", "k3", "k4", "k5", "rho", "a", "b", "g", "h", "gamma", "sigma",
                      "rbf_span", "rbf_width")}


def np_surface(G, e, de):
    """(S): s = e + k2 sig^{g/h}(e) + k3 sig^{a/b}(ė)."""
    return e + G["k2"] * np_sig(e, G["g"] / G["h"]) + G["k3"] * np_sig(de, G["a"] / G["b"])


def np_veq(G, e, de):
    """The two M k3⁻¹ terms of eq. (47), per unit M."""
    ab, gh = G["a"] / G["b"], G["g"] / G["h"]
    p = np_sig(de, 2 - ab)
    return (-(G["b"] / G["a"]) / G["k3"] * p
            - (G["b"] * G["g"]) / (G["a"] * G["h"]) / G["k3"] * G["k2"]
            * np.abs(e) ** (gh - 1) * p)


def np_vr(G, s):
    """Reaching term of eq. (47): −k4 s − k5 sig^ρ(s)."""
    return -G["k4"] * s - G["k5"] * np_sig(s, G["rho"])


def np_rbf(G, nodes, q, dq):
    side = int(round(math.sqrt(nodes)))
    axis = np.linspace(-1, 1, side) * G["rbf_span"]
    c = np.array([(axis[i], axis[j]) for i in range(side) for j in range(side)])
    Z = np.array([[math.exp(-((q[k] - ci[0]) ** 2 + (dq[k] - ci[1]) ** 2) / G["rbf_width"] ** 2)
                   for ci in c] for k in range(len(q))])
    return c, Z


@pytest.mark.parametrize("seed", SEEDS)
def test_nstsmc_terms(seed):
    rng = np.random.default_rng(seed)
    gains = rand_nstsmc(rng)
    G = ns_np(gains)
    e, de = signed(rng, 2, 0.01, 1.0), signed(rng, 2, 0.01, 2.0)
    ej, dej = jnp.asarray(e), jnp.asarray(de)
    s = np_surface(G, e, de)
    close(nstsmc.sliding_surface(ej, dej, gains, 0.0), s)
    close(nstsmc.equivalent_acceleration(ej, dej, gains, 0.0), np_veq(G, e, de))
    close(nstsmc.reaching_acceleration(jnp.asarray(s), gains, 0.0), np_vr(G, s))
    ab = G["a"] / G["b"]
    D = G["k3"] * ab * np.abs(de) ** (ab - 1)
    close(nstsmc.surface_gain(dej, gains, 0.0), D)
    q, dq = signed(rng, 2, 0.05, 2.0), signed(rng, 2, 0.05, 2.0)
    c, Z = np_rbf(G, gains.nodes, q, dq)
    close(nstsmc.rbf_centres(gains), c)
    close(nstsmc.rbf_features(jnp.asarray(q), jnp.asarray(dq), gains), Z)
    W = rng.normal(size=(2, gains.nodes))
    close(nstsmc.weight_rate(jnp.asarray(W), jnp.asarray(Z), jnp.asarray(s), jnp.asarray(D),
                             gains), G["gamma"] * ((D * s)[:, None] * Z - G["sigma"] * W))


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_nstsmc_terms_inside_the_regularisation_band(seed):
    """The terms of eq. (47) with entries inside |x| < eps = 0.05: each signed power
    takes the eps it is given."""
    rng = np.random.default_rng(seed)
    gains = rand_nstsmc(rng)
    G = ns_np(gains)
    eps = 0.05
    e, de = np.array([0.02, -0.5]), np.array([-0.01, 0.8])
    ej, dej = jnp.asarray(e), jnp.asarray(de)
    sg = lambda x, p: np_sig_eps(x, p, eps)  # noqa: E731
    ab, gh = G["a"] / G["b"], G["g"] / G["h"]
    s = e + G["k2"] * sg(e, gh) + G["k3"] * sg(de, ab)
    close(nstsmc.sliding_surface(ej, dej, gains, eps), s)
    p = sg(de, 2 - ab)
    close(nstsmc.equivalent_acceleration(ej, dej, gains, eps),
          -(G["b"] / G["a"]) / G["k3"] * p
          - (G["b"] * G["g"]) / (G["a"] * G["h"]) / G["k3"] * G["k2"] * sg(np.abs(e), gh - 1) * p)
    sj = np.array([0.03, -0.4])
    close(nstsmc.reaching_acceleration(jnp.asarray(sj), gains, eps),
          -G["k4"] * sj - G["k5"] * sg(sj, G["rho"]))
    close(nstsmc.surface_gain(dej, gains, eps), G["k3"] * ab * sg(np.abs(de), ab - 1))


@pytest.mark.parametrize("cls", [nstsmc.NSTSMC, nstsmc_rate.NSTSMC_RATE])
def test_nstsmc_states_take_the_dtype_of_the_state(cls):
    """The controllers' initial states have the dtype of q0 (a float32 rollout keeps
    float32 carries)."""
    gains = rand_nstsmc(np.random.default_rng(0), nstsmc.NSTSMCGains if cls is nstsmc.NSTSMC
                        else nstsmc_rate.NSTSMCRateGains)
    q0 = jnp.asarray([0.1, -0.2], jnp.float32)
    state = cls.init(gains, q0, jnp.zeros_like(q0))
    for leaf in jax.tree_util.tree_leaves(state):
        assert leaf.dtype == jnp.float32


@pytest.mark.parametrize("seed", SEEDS)
def test_nstsmc_law(seed):
    """τ = M (q̈_d + v_eq + v_r − ŴᵀZ) + C q̇ + G, Ŵ̇ = Γ (D s Z − σ Ŵ)."""
    rng = np.random.default_rng(seed)
    gains = rand_nstsmc(rng)
    G = ns_np(gains)
    P = np_arm_params(rng)
    ref, jets = rand_reference(rng)
    t = rng.uniform(0, 10)
    qd, vd, ad, _ = jets(t)
    e, de = signed(rng, 2, 0.01, 1.0), signed(rng, 2, 0.01, 2.0)
    q, dq = qd + e, vd + de
    W = rng.normal(size=(2, gains.nodes))
    W0 = nstsmc.NSTSMC.init(gains, jnp.asarray(q), jnp.asarray(dq))
    assert W0.shape == (2, gains.nodes) and not np.any(np.asarray(W0))
    tau, dW, wh = nstsmc.NSTSMC.law(jnp.asarray(t), jnp.asarray(q), jnp.asarray(dq),
                                    jnp.asarray(W), gains, TwoLinkArm(**P), ref, 0.0)
    s = np_surface(G, e, de)
    _, Z = np_rbf(G, gains.nodes, q, dq)
    omega_hat = np.sum(W * Z, axis=1)
    acc = ad + np_veq(G, e, de) + np_vr(G, s) - omega_hat
    close(tau, np_M(P, q) @ acc + np_C(P, q, dq) @ dq + np_G(P, q), rtol=1e-10)
    close(wh, omega_hat)
    ab = G["a"] / G["b"]
    D = G["k3"] * ab * np.abs(de) ** (ab - 1)
    close(dW, G["gamma"] * ((D * s)[:, None] * Z - G["sigma"] * W), rtol=1e-10)


@pytest.mark.parametrize("tau0", ["gravity", "zero"])
@pytest.mark.parametrize("compensation", ["model", "network"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nstsmc_rate_law(seed, compensation, tau0):
    """τ̇ of eq. (47) as ftdo_jax/controllers/nstsmc_rate.py reads it, term by term."""
    rng = np.random.default_rng(seed)
    gains = rand_nstsmc(rng, nstsmc_rate.NSTSMCRateGains,
                        k1=jnp.asarray(rng.uniform(1.0, 100.0, 2)),
                        tau0=tau0, compensation=compensation)
    G = ns_np(gains)
    k1 = np.asarray(gains.k1)
    P = np_arm_params(rng)
    arm = TwoLinkArm(**P)
    ref, jets = rand_reference(rng)
    t = rng.uniform(0, 10)
    qd, vd, ad, jd = jets(t)
    q, dq = qd + signed(rng, 2, 0.01, 0.5), vd + signed(rng, 2, 0.01, 1.0)
    q0 = signed(rng, 2, 0.05, 1.0)
    dtau_state = signed(rng, 2, 0.1, 3.0)
    W = rng.normal(size=(2, gains.nodes))
    state = nstsmc_rate.RateState(jnp.asarray(dtau_state), jnp.asarray(W), jnp.asarray(q0))
    out_tau, dstate, wh = nstsmc_rate.NSTSMC_RATE.law(jnp.asarray(t), jnp.asarray(q),
                                                       jnp.asarray(dq), state, gains, arm, ref,
                                                       0.0)
    tau = (np_G(P, q0) if tau0 == "gravity" else 0.0) + dtau_state
    Mq, Cq, Gq = np_M(P, q), np_C(P, q, dq), np_G(P, q)
    y = np.linalg.solve(Mq, tau)
    e, de = q - qd, dq - vd
    ddq_m = np.linalg.solve(Mq, tau - Cq @ dq - Gq)
    s1, ds1 = de + k1 * e, (ddq_m - ad) + k1 * de
    s2 = np_surface(G, s1, ds1)
    _, Z = np_rbf(G, gains.nodes, q, dq)
    net = np.sum(W * Z, axis=1)
    if compensation == "model":
        # Φ_m = Ḟ_m + k1 F_m, F_m = −M⁻¹(C q̇ + G), Ḟ_m along (q̇, q̈_m)
        b = Cq @ dq + Gq
        F = -np.linalg.solve(Mq, b)
        db = np_Cv_rate(P, q, dq, ddq_m) + np_Gdot(P, q, dq)
        Mi = np.linalg.inv(Mq)
        dF = Mi @ np_Mdot(P, q, dq) @ Mi @ b - Mi @ db
        net = net - Mq @ (dF + k1 * F)
    dtau = (Mq @ (jd + k1 * ad - k1 * y + np_veq(G, s1, ds1) + np_vr(G, s2))
            + np_Mdot(P, q, dq) @ y + net)
    close(out_tau, tau)
    close(dstate.dtau, dtau, rtol=1e-10)
    close(dstate.W, -G["gamma"] * (s2[:, None] * Z + G["sigma"] * W), rtol=1e-10)
    close(dstate.q0, np.zeros(2))
    close(wh, np.zeros(2))
    # pieces by themselves
    close(nstsmc_rate.filtered_error(jnp.asarray(e), jnp.asarray(de), jnp.asarray(k1)), s1)
    jets_got = nstsmc_rate.reference_jets(ref, jnp.asarray(t))
    for a, b in zip(jets_got, (qd, vd, ad, jd), strict=True):
        close(a, b, rtol=1e-11)
    close(nstsmc_rate.mass_rate_term(arm, jnp.asarray(q), jnp.asarray(dq), jnp.asarray(y)),
          np_Mdot(P, q, dq) @ y)
    close(nstsmc_rate.model_drift(arm, jnp.asarray(q), jnp.asarray(dq)),
          -np.linalg.solve(Mq, Cq @ dq + Gq))
    init = nstsmc_rate.NSTSMC_RATE.init(gains, jnp.asarray(q0), jnp.asarray(dq))
    close(init.dtau, np.zeros(2))
    close(init.q0, q0)
    assert init.W.shape == (2, gains.nodes) and not np.any(np.asarray(init.W))


def test_nstsmc_validation_bounds_of_the_exponents():
    """(S) needs 1 < a/b < 2 and g/h > a/b; Γ, k_i > 0; σ ≥ 0; nodes a square ≥ 4."""
    ok = nstsmc.NSTSMCGains()
    assert nstsmc.validate_nstsmc_gains(ok) is ok
    bad = [dict(a=0.5), dict(a=1.0), dict(a=0.49), dict(g=0.9 / 0.5 * 0.2),
           dict(sigma=-0.1), dict(k4=(50.0, 0.0)), dict(nodes=15), dict(nodes=1),
           dict(nodes=True), dict(gamma=float("nan")), dict(rbf_width=-1.0)]
    import dataclasses

    for kw in bad:
        with pytest.raises(ConfigError):
            nstsmc.validate_nstsmc_gains(dataclasses.replace(ok, **kw))
    nstsmc.validate_nstsmc_gains(dataclasses.replace(ok, sigma=0.0))
    r = nstsmc_rate.NSTSMCRateGains()
    assert nstsmc_rate.validate_nstsmc_rate_gains(r) is r
    for kw in [dict(k1=(100.0, 0.0)), dict(tau0="x"), dict(compensation="x"), dict(a=1.0)]:
        with pytest.raises(ConfigError):
            nstsmc_rate.validate_nstsmc_rate_gains(dataclasses.replace(r, **kw))


def test_refusals_name_the_value_and_what_is_allowed():
    """The equation modules' own refusals name the field, the value and the range."""
    for n in (0, -2, True, 2.0):
        with pytest.raises(ConfigError) as exc:
            default_planar_arm(n)
        assert (exc.value.field, exc.value.value) == ("arm", f"planar:{n}")
        assert "integer >= 1" in str(exc.value.allowed)
    with pytest.raises(ConfigError) as exc:
        sig(jnp.asarray([0.5]), 0.5, -1.0)
    assert exc.value.value == -1.0 and ">= 0" in str(exc.value.allowed)
    with pytest.raises(ConfigError) as exc:
        bounds.fixed_time_bounds(Gains(), theta=1.5)
    assert exc.value.value == 1.5 and "(0, 1]" in str(exc.value.allowed)
