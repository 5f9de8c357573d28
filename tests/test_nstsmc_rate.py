"""NSTSMC as eq. (47) writes it (ftdo_jax/controllers/nstsmc_rate.py): the
reaching law along a rollout, convergence to a band, a continuous torque."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import TwoLinkArm, simulate
from ftdo_jax.arm import coriolis_matrix, gravity_vector, mass_matrix
from ftdo_jax.controllers import CONTROLLERS
from ftdo_jax.controllers.nstsmc import rbf_features
from ftdo_jax.controllers.nstsmc_rate import NSTSMCRateGains, validate_nstsmc_rate_gains
from ftdo_jax.errors import ConfigError

ARM = TwoLinkArm()
G = NSTSMCRateGains()
Q0 = jnp.array([0.2, 0.2])


def _sig(x, p):
    return np.sign(x) * np.abs(x) ** p


def _drift(q, dq):
    """F_m = −M⁻¹(C q̇ + G), written here independently of the controller."""
    M = mass_matrix(ARM, q)
    return -jnp.linalg.solve(M, coriolis_matrix(ARM, q, dq) @ dq + gravity_vector(ARM, q))


def test_registered_with_paper_values():
    c = CONTROLLERS["nstsmc_rate"]
    assert c.gains_type is NSTSMCRateGains and "nstsmc" in CONTROLLERS
    assert G.k1 == (100.0, 5.0) and G.k2 == (0.001, 0.001) and G.k3 == (0.15, 0.15)
    assert G.k4 == (50.0, 50.0) and (G.a, G.b, G.g, G.h) == (0.9, 0.5, 0.6, 0.2)
    assert G.gamma == 10.0 and G.nodes == 16


@pytest.mark.parametrize("kw, field", [({"k1": (100.0, -5.0)}, "gains.k1"),
                                       ({"tau0": "rest"}, "gains.tau0"),
                                       ({"compensation": "none"}, "gains.compensation"),
                                       ({"a": 1.2}, "gains.a")])
def test_validation_names_the_field(kw, field):
    with pytest.raises(ConfigError) as exc:
        validate_nstsmc_rate_gains(G.replace(**kw))
    assert exc.value.field == field


@pytest.mark.parametrize("compensation", ["model", "network"])
def test_sliding_variable_obeys_the_reaching_law_along_a_rollout(compensation):
    """ṡ2 by central differences of s2(t) equals the reaching law of the module
    docstring, ṡ2 = D (−k4 s2 − k5 sig^ρ(s2) + M⁻¹ŴᵀZ + Φ − Φ_law) + ω (1 + k2 (g/h)|s1|^{g/h−1}),
    with Φ = Ḟ_m + k1 (F_m + ω) from finite differences of F_m(t) and Φ_law the
    model part the law cancels (zero for the literal eq. (47))."""
    g = G.replace(compensation=compensation)
    dt = 2e-4
    tr = simulate(ARM, g, Q0, t_final=0.5, dt=dt, controller="nstsmc_rate", eps=0.0)
    t, q, dq, tau, om = (np.asarray(x) for x in (tr.t, tr.q, tr.dq, tr.tau, tr.omega))
    W = np.asarray(tr.ctrl_state.W)
    k1, k2, k3, k4, k5 = (np.asarray(x) for x in (g.k1, g.k2, g.k3, g.k4, g.k5))
    ab, gh = g.a / g.b, g.g / g.h
    qd = np.stack([np.sin(t), np.cos(t)], 1)
    vd = np.stack([np.cos(t), -np.sin(t)], 1)
    M = np.asarray(jax.vmap(lambda x: mass_matrix(ARM, x))(q))
    F = np.asarray(jax.vmap(_drift)(q, dq))
    acc_m = np.linalg.solve(M, tau[..., None])[..., 0] + F   # the law's q̈ (no ω)
    e, de, dde = q - qd, dq - vd, acc_m + qd                  # q̈_d = −q_d
    s1, ds1 = de + k1 * e, dde + k1 * de
    s2 = s1 + k2 * _sig(s1, gh) + k3 * _sig(ds1, ab)
    Z = np.asarray(jax.vmap(lambda x, v: rbf_features(x, v, g))(q, dq))
    net = np.linalg.solve(M, np.sum(W * Z, -1)[..., None])[..., 0]
    phi = np.gradient(F, dt, axis=0) + k1 * (F + om)
    if compensation == "model":   # Φ_law = Ḟ_m along (q̇, q̈_m) + k1 F_m = Φ − (∂F_m/∂q̇) ω − k1 ω
        jv_om = np.asarray(jax.vmap(lambda x, v, w: jax.jvp(lambda u: _drift(x, u), (v,), (w,))[1])(
            q, dq, om))
        phi = jv_om + k1 * om
    D = k3 * ab * np.abs(ds1) ** (ab - 1.0)
    rhs = D * (-k4 * s2 - k5 * _sig(s2, g.rho) + net + phi) + om * (1 + k2 * gh * np.abs(s1) ** (gh - 1))
    lhs = np.gradient(s2, dt, axis=0)
    late = (t >= 0.05) & (t <= 0.49)
    rel = np.abs(lhs - rhs)[late] / (1.0 + np.abs(rhs)[late])
    assert np.median(rel) < 1e-3 and np.quantile(rel, 0.95) < 1e-2
    # the check can fail: without the reaching term the identity is far off
    wrong = D * (net + phi) + om
    rel_wrong = np.abs(lhs - wrong)[late] / (1.0 + np.abs(wrong)[late])
    assert np.median(rel_wrong) > 0.1


def test_tracking_error_enters_a_band_on_the_paper_case():
    """From eq. (46) under the paper's force: |e| falls from [0.2, 0.8] rad to
    under 0.1 rad per joint (joint 1 under 0.02 rad) for t in [2, 3] s; the rate
    reading does not reach the 1e-3 rad of the static one (docs/reproduce.md)."""
    tr = simulate(ARM, G, Q0, t_final=3.0, controller="nstsmc_rate", eps=0.0)
    assert not bool(tr.diverged)
    t, e = np.asarray(tr.t), np.abs(np.asarray(tr.q - tr.q_ref))
    late = np.max(e[t >= 2.0], axis=0)
    assert np.all(late < 0.1) and late[0] < 0.02


def test_torque_state_is_continuous():
    """τ(0) = G(q(0)), and the per-step change of τ shrinks with the step (τ is
    integrated), while the static reading's first-step change does not."""
    def steps(controller, gains, dt):
        tr = simulate(ARM, gains, Q0, t_final=0.02, dt=dt, controller=controller, eps=0.0)
        tau = np.asarray(tr.tau)
        return tau, np.max(np.abs(np.diff(tau, axis=0)), axis=0)

    tau, jump = steps("nstsmc_rate", G, 1e-3)
    _, jump_half = steps("nstsmc_rate", G, 5e-4)
    np.testing.assert_allclose(tau[0], np.asarray(gravity_vector(ARM, Q0)), rtol=1e-12)
    assert np.all(jump_half < 0.7 * jump)
    _, static_jump = steps("nstsmc", None, 1e-3)
    _, static_jump_half = steps("nstsmc", None, 5e-4)
    assert static_jump_half[0] > 0.7 * static_jump[0]


def test_runs_on_three_joints_and_in_a_study():
    from ftdo_jax.planar import default_planar_arm
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec, StudySpec, run_study

    g = G.for_joints(3)
    assert np.shape(g.k1) == (3,) and g.k1[2] == 5.0
    tr = simulate(default_planar_arm(3), g, jnp.full(3, 0.2), t_final=0.2, controller="nstsmc_rate")
    assert not bool(tr.diverged) and tr.ctrl_state.W.shape[1:] == (3, 16)
    spec = StudySpec(loop=LoopSpec(controller="nstsmc_rate", t_final=0.2),
                     scenarios=ScenarioConfig(families=("initial_state",)), n=2, seed=0, chunk=2)
    res = run_study(spec)
    assert not np.any(res.samples["diverged"])
    assert np.all(np.isfinite(res.samples["rmse"]))
