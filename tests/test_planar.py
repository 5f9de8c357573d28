"""The n-link planar arm (ftdo_jax.planar): dynamics from the Lagrangian by autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import (
    Gains,
    PlanarArm,
    SinusoidReference,
    TwoLinkArm,
    coriolis_matrix,
    fixed_time_bounds,
    gravity_vector,
    jacobian,
    kinetic_energy,
    mass_matrix,
    potential_energy,
    simulate,
    trajectory_metrics,
)
from ftdo_jax.arm import forward_dynamics
from ftdo_jax.cli import main
from ftdo_jax.config import arm_from_spec
from ftdo_jax.errors import ConfigError
from ftdo_jax.planar import (
    default_planar_arm,
    end_effector,
    joint_positions,
    link_kinetic_energy,
    n_perturbation_factors,
    ones_congruence,
    perturb_planar_arm,
    planar_arm_from_table,
    unforced_energy,
    validate_planar_arm,
)

rng = np.random.default_rng(7)


def _states(n, k=6):
    return [(jnp.asarray(rng.uniform(-np.pi, np.pi, n)), jnp.asarray(rng.uniform(-3, 3, n)))
            for _ in range(k)]


#: A 5-link arm unlike the default (tapered links, uniform-rod inertias).
TAPERED5 = PlanarArm(
    mass=(2.0, 1.5, 1.0, 0.7, 0.5), length=(0.35, 0.3, 0.25, 0.2, 0.15),
    com=(0.15, 0.16, 0.1, 0.12, 0.06),
    inertia=tuple(m * l * l / 12 for m, l in zip((2.0, 1.5, 1.0, 0.7, 0.5),
                                                 (0.35, 0.3, 0.25, 0.2, 0.15), strict=True)),
    g=9.81,
)
ARMS = {"wrist3": default_planar_arm(3), "wrist5": default_planar_arm(5), "tapered5": TAPERED5}


@jax.jit
def _quantities(arm, q, dq, ddq):
    """Everything the identity tests compare, jitted once per arm shape."""
    p = lambda x, v: jax.grad(link_kinetic_energy, argnums=2)(arm, x, v)  # noqa: E731
    _, dp_dt = jax.jvp(p, (q, dq), (dq, ddq))
    _, Mdot = jax.jvp(lambda x: mass_matrix(arm, x), (q,), (dq,))
    return dict(
        M=mass_matrix(arm, q), C=coriolis_matrix(arm, q, dq), G=gravity_vector(arm, q),
        J=jacobian(arm, q), V=potential_energy(arm, q), T=link_kinetic_energy(arm, q, dq),
        Mdot=Mdot, dp_dt=dp_dt, dT_dq=jax.grad(link_kinetic_energy, argnums=1)(arm, q, dq),
        dV_dq=jax.grad(lambda x: potential_energy(arm, x))(q),
        tip=end_effector(arm, q), joints=joint_positions(arm, q),
    )


@jax.jit
def _two_link_quantities(arm, q, dq):
    return dict(M=mass_matrix(arm, q), C=coriolis_matrix(arm, q, dq), G=gravity_vector(arm, q),
                J=jacobian(arm, q), V=potential_energy(arm, q), T=kinetic_energy(arm, q, dq))


# --------------------------------------------------------------------------- n = 2


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_ones_congruence_is_st_h_s(n):
    """Sᵀ h S for the lower-triangular ones S, eagerly and in the struct-of-arrays layout."""
    from ftdo_jax import soa

    h = rng.normal(size=(n, n))
    s_mat = np.tril(np.ones((n, n)))
    np.testing.assert_allclose(ones_congruence(jnp.asarray(h)), s_mat.T @ h @ s_mat,
                               rtol=1e-13, atol=1e-13)
    hb = jnp.asarray(rng.normal(size=(5, n, n)))
    out = soa.tree_unbatch(soa.soa_call(ones_congruence, soa.tree_batched(hb)), 5)
    np.testing.assert_allclose(out, np.einsum("ai,kab,bj->kij", s_mat, np.asarray(hb), s_mat),
                               rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("q,dq", _states(2, 10))
def test_two_link_equals_closed_form(q, dq):
    """The autodiff chain with TwoLinkArm's parameters is eqs. (42)–(45) to 1e-12."""
    two = TwoLinkArm(m1=1.7, m2=0.6, l1=0.4, l2=0.27, I1=0.03, I2=0.011, r1=0.21, r2=0.12, g=9.7)
    got = _quantities(PlanarArm.from_two_link(two), q, dq, jnp.zeros(2))
    want = _two_link_quantities(two, q, dq)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-12, err_msg=k)


def test_planar_2_default_is_the_paper_arm():
    assert default_planar_arm(2) == PlanarArm.from_two_link(TwoLinkArm())
    assert arm_from_spec("planar:2") == PlanarArm.from_two_link(TwoLinkArm())


# --------------------------------------------------------------------------- n = 3, 5


def _mass_matrix_from_link_jacobians(arm, q):
    """Σ m_i Jc_iᵀ Jc_i + I_i Jw_iᵀ Jw_i with explicit COM Jacobians (independent of T)."""
    n = arm.n_joints
    th = np.cumsum(np.asarray(q))
    L, r = np.asarray(arm.length), np.asarray(arm.com)
    M = np.zeros((n, n))
    for i in range(n):
        Jc = np.zeros((2, n))
        for j in range(i + 1):
            # ∂p_ci/∂q_j: every link k ≥ j up to i turns with q_j
            for k in range(j, i + 1):
                ell = r[k] if k == i else L[k]
                Jc[:, j] += ell * np.array([-np.sin(th[k]), np.cos(th[k])])
        Jw = np.zeros(n)
        Jw[: i + 1] = 1.0
        M += arm.mass[i] * Jc.T @ Jc + arm.inertia[i] * np.outer(Jw, Jw)
    return M


def _gravity_explicit(arm, q):
    n = arm.n_joints
    th = np.cumsum(np.asarray(q))
    L, r, m = np.asarray(arm.length), np.asarray(arm.com), np.asarray(arm.mass)
    G = np.zeros(n)
    for j in range(n):
        for i in range(j, n):
            dy = sum(L[k] * np.cos(th[k]) for k in range(j, i)) + r[i] * np.cos(th[i])
            G[j] += arm.g * m[i] * dy
    return G


def _jacobian_explicit(arm, q):
    th = np.cumsum(np.asarray(q))
    L = np.asarray(arm.length)
    n = arm.n_joints
    return np.stack([
        np.array([sum(-L[k] * np.sin(th[k]) for k in range(j, n)),
                  sum(L[k] * np.cos(th[k]) for k in range(j, n))])
        for j in range(n)
    ], axis=1)


CASES = [(name, q, dq) for name in ARMS for q, dq in _states(ARMS[name].n_joints, 4)]



@pytest.mark.parametrize("name,q,dq", CASES)
def test_mass_matrix_symmetric_positive_definite(name, q, dq):
    M = np.asarray(_quantities(ARMS[name], q, dq, jnp.zeros_like(q))["M"])
    np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    np.testing.assert_allclose(M, _mass_matrix_from_link_jacobians(ARMS[name], q), atol=1e-12)


@pytest.mark.parametrize("name,q,dq", CASES)
def test_mdot_minus_2c_skew(name, q, dq):
    d = _quantities(ARMS[name], q, dq, jnp.zeros_like(q))
    S = np.asarray(d["Mdot"] - 2 * d["C"])
    np.testing.assert_allclose(S, -S.T, rtol=0, atol=1e-12)
    assert np.max(np.abs(S)) > 1e-3  # not trivially zero


@pytest.mark.parametrize("name,q,dq", CASES)
def test_euler_lagrange_residual(name, q, dq):
    """M q̈ + C q̇ + G = d/dt ∂L/∂q̇ − ∂L/∂q, the latter from T and V directly."""
    ddq = jnp.asarray(rng.uniform(-5, 5, q.shape[0]))
    d = _quantities(ARMS[name], q, dq, ddq)
    lhs = d["M"] @ ddq + d["C"] @ dq + d["G"]
    rhs = d["dp_dt"] - d["dT_dq"] + d["dV_dq"]
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-11)


@pytest.mark.parametrize("name,q,dq", CASES)
def test_gravity_and_jacobian_explicit(name, q, dq):
    arm = ARMS[name]
    d = _quantities(arm, q, dq, jnp.zeros_like(q))
    np.testing.assert_allclose(d["G"], _gravity_explicit(arm, q), atol=1e-12)
    np.testing.assert_allclose(d["J"], _jacobian_explicit(arm, q), atol=1e-13)
    assert d["J"].shape == (2, arm.n_joints)
    np.testing.assert_allclose(d["tip"], d["joints"][-1])
    np.testing.assert_allclose(d["T"], 0.5 * dq @ d["M"] @ dq, rtol=1e-12)


def test_vmap_over_arms_and_jit_agree_with_loop():
    """A batch of arms (domain randomisation) under vmap∘jit equals a Python loop."""
    base = default_planar_arm(3)
    scale = jnp.asarray(rng.uniform(0.5, 1.5, (4, 3)))
    batch = PlanarArm(mass=jnp.asarray(base.mass) * scale,
                      length=jnp.broadcast_to(jnp.asarray(base.length), (4, 3)),
                      com=jnp.broadcast_to(jnp.asarray(base.com), (4, 3)),
                      inertia=jnp.asarray(base.inertia) * scale, g=jnp.full(4, base.g))
    q, dq = _states(3, 1)[0]
    tau = jnp.asarray([1.0, -0.5, 0.2])
    one = lambda a: forward_dynamics(a, q, dq, tau, jnp.array([0.2, -0.1]))  # noqa: E731
    got = jax.jit(jax.vmap(one))(batch)
    one = jax.jit(one)
    for b in range(4):
        a = base.replace(mass=batch.mass[b], inertia=batch.inertia[b])
        np.testing.assert_allclose(got[b], one(a), rtol=1e-12, atol=1e-12)
    assert batch.n_joints == 3


# --------------------------------------------------------------------------- energy


@pytest.mark.parametrize("n,dt", [(3, 5e-4), (5, 5e-4)])
def test_energy_of_unforced_arm_conserved(n, dt):
    """RK4 over 10 s: |E(t) − E(0)| ≤ 1e-8 (E(0) − V_min), V_min the arm hanging straight down.

    Released at rest 0.5 rad from hanging (alternating signs), the links swing
    and whip: at least half the motion's energy becomes kinetic at some point.
    """
    arm = default_planar_arm(n)
    hang = jnp.zeros(n).at[0].set(-jnp.pi / 2)
    q0 = hang + 0.5 * jnp.asarray([(-1.0) ** i for i in range(n)])
    _, _, T, V, div = unforced_energy(arm, q0, t_final=10.0, dt=dt, save_every=20)
    E = np.asarray(T + V)
    swing = E[0] - float(potential_energy(arm, hang))
    assert not bool(div)
    assert float(np.max(T)) > 0.5 * swing
    assert np.max(np.abs(E - E[0])) / swing < 1e-8


# --------------------------------------------------------------------------- control

#: Horizon of the closed-loop checks [s]; past T5 = 1.745 s.
T_CHECK = 2.5


def test_bfttc_ftdo_converges_within_T5_on_three_links():
    """B-FTTC + FTDO with the paper's gains on 3 joints, from several initial states."""
    arm = default_planar_arm(3)
    gains = Gains().for_joints(3)
    ref = SinusoidReference().for_joints(3)
    T5 = float(fixed_time_bounds(gains).T5)
    starts = [((0.2, 0.2, 0.2), (0.0, 0.0, 0.0)), ((-1.0, 1.2, 0.8), (1.5, -2.0, 0.5)),
              ((1.3, -0.7, -1.4), (-1.0, 1.0, 2.0)), ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))]
    tol = 1e-3
    for q0, dq0 in starts:  # one compiled rollout (the same as `ftdo simulate --arm planar:3`)
        traj = simulate(arm, gains, jnp.asarray(q0), jnp.asarray(dq0), t_final=T_CHECK)
        assert not bool(traj.diverged)
        np.testing.assert_allclose(traj.q_ref[7], ref(traj.t[7]))  # default: ref on 3 joints
        tc = float(trajectory_metrics(traj, tol=tol).convergence_time)
        assert 0 < tc <= T5, (q0, dq0, tc)
        e = np.abs(np.asarray(traj.q - traj.q_ref)).max(-1)
        assert np.all(e[np.asarray(traj.t) >= T5] < tol)


# --------------------------------------------------------------------------- gains, reference


def test_gains_for_joints():
    g = Gains().for_joints(3)
    assert g.kappa4 == (100.0, 1000.0, 1000.0)
    assert g.kappa1 == (35.0, 35.0, 35.0)
    assert (g.k0, g.alpha1, g.m, g.n) == (0.5, 0.6, 9, 13)  # scalars and statics unchanged
    assert Gains().for_joints(2) == Gains()
    assert Gains().for_joints(1).kappa4 == (100.0,)
    arr = Gains(kappa4=jnp.array([1.0, 2.0])).for_joints(4).kappa4
    np.testing.assert_array_equal(arr, [1.0, 2.0, 2.0, 2.0])
    np.testing.assert_allclose(fixed_time_bounds(g).T5, fixed_time_bounds(Gains()).T5)
    with pytest.raises(ConfigError):
        Gains().for_joints(0)


def test_reference_for_joints():
    ref = SinusoidReference().for_joints(3)
    np.testing.assert_allclose(ref(0.3), [np.sin(0.3), np.cos(0.3), np.cos(0.3)], atol=1e-15)
    assert SinusoidReference().for_joints(2) == SinusoidReference()


# --------------------------------------------------------------------------- config and CLI


def test_arm_from_spec_and_table():
    assert arm_from_spec("planar:3") == default_planar_arm(3)
    a = arm_from_spec("two_link", {"kind": "planar", "mass": [1.0, 2.0, 3.0],
                                   "length": [0.3, 0.2, 0.1]})
    assert a.n_joints == 3
    np.testing.assert_allclose(a.com, [0.15, 0.1, 0.05])
    np.testing.assert_allclose(a.inertia, [1.0 * 0.15**2, 2.0 * 0.1**2, 3.0 * 0.05**2])
    b = planar_arm_from_table("planar:4", {"mass": 0.5, "length": 0.2, "g": 0.0})
    assert b.mass == (0.5,) * 4 and b.g == 0.0


@pytest.mark.parametrize("spec,table,field", [
    ("planar", {"mass": [1.0, 1.0], "length": [0.3, 0.3, 0.2]}, "arm.length"),
    ("planar:3", {"mass": [1.0, 1.0], "length": [0.3, 0.3, 0.2]}, "arm.mass"),
    ("planar", {"mass": [1.0, -1.0], "length": [0.3, 0.3]}, "arm.mass"),
    ("planar", {"mass": [1.0, 1.0], "length": [0.3, 0.3], "inertia": [0.0, 0.1]}, "arm.inertia"),
    ("planar", {"mass": [1.0, 1.0], "length": [0.3, 0.3], "g": -9.81}, "arm.g"),
    ("planar", {"mass": [1.0, 1.0], "length": [0.3, 0.3], "spring": 2.0}, "arm.spring"),
    ("planar", {"mass": [1.0, 1.0]}, "arm.length"),
    ("planar", {}, "arm"),
    ("planar:0", {}, "arm"),
    ("planar:two", {}, "arm"),
])
def test_malformed_arm_raises_config_error(spec, table, field):
    with pytest.raises(ConfigError) as info:
        arm_from_spec(spec, table)
    assert info.value.field == field


def test_validate_planar_arm():
    validate_planar_arm(default_planar_arm(4))
    with pytest.raises(ConfigError, match="arm.com"):
        validate_planar_arm(default_planar_arm(3).replace(com=(0.1, 0.1)))


@pytest.mark.parametrize("body,field", [
    ('kind = "planar"\nmass = [1.0, 1.0]\nlength = [0.3, 0.3, 0.2]\n', "arm.length"),
    ('kind = "planar:3"\nmass = [1.0, -1.0, 0.5]\nlength = [0.3, 0.3, 0.2]\n', "arm.mass"),
])
def test_cli_malformed_arm_file_one_line_exit_2(tmp_path, capsys, body, field):
    path = tmp_path / "arm.toml"
    path.write_text("[arm]\n" + body)
    rc = main(["simulate", "--arm", str(path), "--t-final", "0.01"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"ftdo: error: {field} = "), err


def test_cli_simulate_planar_3(capsys):
    rc = main(["simulate", "--arm", "planar:3", "--t-final", str(T_CHECK), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    import json

    r = json.loads(out)
    assert r["diverged"] is False and np.isfinite(r["metrics"]["rmse"])
    assert r["metrics"]["convergence_time"] <= r["bounds"]["T5"]


def test_planar_example_command_is_registered():
    from ftdo_jax.cli import build_parser

    args = build_parser().parse_args(["planar-example", "--out", "somewhere"])
    assert args.arm == "planar:3" and args.out == "somewhere" and callable(args.func)


def test_perturbed_arm_is_scaled_arm_plus_tip_mass():
    """T and V of the merged payload equal those of the scaled arm plus a point mass at the tip."""
    arm = default_planar_arm(3)
    f = jnp.asarray(rng.uniform(0.8, 1.2, n_perturbation_factors(arm)))
    p = 0.15
    pert = perturb_planar_arm(arm, f, p)
    scaled = perturb_planar_arm(arm, f, 0.0)
    np.testing.assert_allclose(scaled.mass, np.asarray(arm.mass) * np.asarray(f[:3]))
    q, dq = _states(3, 1)[0]
    _, v_tip = jax.jvp(lambda x: end_effector(arm, x), (q,), (dq,))
    np.testing.assert_allclose(
        link_kinetic_energy(pert, q, dq), link_kinetic_energy(scaled, q, dq) + 0.5 * p * v_tip @ v_tip,
        rtol=1e-12)
    np.testing.assert_allclose(
        potential_energy(pert, q),
        potential_energy(scaled, q) + p * arm.g * end_effector(arm, q)[1], rtol=1e-12, atol=1e-14)
    ident = perturb_planar_arm(arm, jnp.ones(9), 0.0)
    for k in ("mass", "com", "inertia"):
        np.testing.assert_allclose(getattr(ident, k), getattr(arm, k), rtol=1e-15)


def test_forward_dynamics_gradient_in_arm_parameters_matches_finite_differences():
    """The arm's fields are differentiable leaves: ∂q̈/∂mass by autodiff vs central differences."""
    arm = default_planar_arm(3)
    q, dq = _states(3, 1)[0]
    tau = jnp.asarray([2.0, -1.0, 0.3])

    @jax.jit
    def ddq(mass):
        return forward_dynamics(arm.replace(mass=mass), q, dq, tau, jnp.array([0.2, 0.1]))

    m0 = jnp.asarray(arm.mass)
    jac = np.asarray(jax.jacfwd(ddq)(m0))
    h = 1e-6
    fd = np.stack([(ddq(m0.at[i].add(h)) - ddq(m0.at[i].add(-h))) / (2 * h) for i in range(3)], 1)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))
