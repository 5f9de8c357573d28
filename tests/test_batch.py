"""The batched struct-of-arrays rollout equals ``simulate`` one sample at a time (float64),
and struct-of-arrays evaluation equals ``vmap`` for every controller and arm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import (
    Gains,
    SinusoidForce,
    SinusoidReference,
    TwoLinkArm,
    simulate,
    trajectory_metrics,
)
from ftdo_jax._pytree import as_arrays
from ftdo_jax.batch import batch_rollout, make_batch_rollout
from ftdo_jax.errors import ConfigError
from ftdo_jax.reference import as_reference

T = 0.1
Q0 = np.array([[0.2, 0.2], [0.5, -0.3], [-1.0, 1.5]])
TOL = 1e-10


def _simulate_batch(q0, *, gains_list=None, controller="bfttc_ftdo", eps=1e-4, model=None,
                    q_bound=100.0, t_final=T):
    """simulate, one sample at a time (the straightforward reference)."""
    gains_list = gains_list or [Gains()] * len(q0)
    return [simulate(TwoLinkArm(), g, q, t_final=t_final, controller=controller, eps=eps,
                     model=model, q_bound=q_bound, check_dt=False)
            for g, q in zip(gains_list, q0, strict=True)]


def _assert_equal(res, trajs, tol=TOL, observer=True):
    for i, tr in enumerate(trajs):
        np.testing.assert_allclose(res.q[i], tr.q[-1], rtol=0, atol=tol)
        np.testing.assert_allclose(res.dq[i], tr.dq[-1], rtol=0, atol=tol)
        if observer:
            np.testing.assert_allclose(res.ctrl[i], tr.ctrl_state[-1], rtol=0, atol=tol)
        assert bool(res.diverged[i]) == bool(tr.diverged)
        np.testing.assert_allclose(float(res.t_diverged[i]), float(tr.t_diverged), rtol=1e-12)
        np.testing.assert_allclose(float(res.ise[i]), float(trajectory_metrics(tr).ise),
                                   rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("model_is_plant", [True, False])
def test_equals_simulate_paper_case(model_is_plant):
    """Both the M·M⁻¹-cancelled form and the full form equal simulate to 1e-10."""
    res = batch_rollout(TwoLinkArm(), Gains(), Q0, t_final=T, model_is_plant=model_is_plant,
                       model=None if model_is_plant else TwoLinkArm())
    _assert_equal(res, _simulate_batch(Q0))


def test_equals_simulate_with_model_error_and_no_observer():
    model = TwoLinkArm(m2=1.1, I2=0.025)
    res = batch_rollout(TwoLinkArm(), Gains(), Q0, t_final=T, model=model)
    _assert_equal(res, _simulate_batch(Q0, model=model))
    res = batch_rollout(TwoLinkArm(), Gains(), Q0, t_final=T, controller="bfttc")
    _assert_equal(res, _simulate_batch(Q0, controller="bfttc"), observer=False)
    assert res.ctrl == ()


def test_equals_simulate_exact_powers():
    res = batch_rollout(TwoLinkArm(), Gains(), Q0, t_final=T, eps=0.0)
    _assert_equal(res, _simulate_batch(Q0, eps=0.0))


def test_batched_gains_equal_per_sample_simulate():
    gl = [Gains(), Gains(k1=10.0, kappa4=(50.0, 500.0)), Gains(alpha=10.0, beta1=1.5)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[as_arrays(g, jnp.float64) for g in gl])
    res = batch_rollout(TwoLinkArm(), stacked, Q0, t_final=T, batched=("gains",))
    _assert_equal(res, _simulate_batch(Q0, gains_list=gl))


def test_batched_arm_model_and_reference_equal_per_sample_simulate():
    """Per-sample plant, model and reference (a study's draws) against simulate."""
    arms = [TwoLinkArm(), TwoLinkArm(m2=1.0), TwoLinkArm(l1=0.4, g=9.7)]
    models = [TwoLinkArm(), TwoLinkArm(m2=0.9), TwoLinkArm(I1=0.07)]
    refs = [SinusoidReference(), SinusoidReference(amplitude=(0.5, 1.0)),
            SinusoidReference(frequency=(2.0, 0.5), offset=(0.1, -0.2))]
    stack = lambda xs: jax.tree_util.tree_map(  # noqa: E731
        lambda *v: jnp.stack(v), *[as_arrays(x, jnp.float64) for x in xs])
    res = batch_rollout(stack(arms), Gains(), Q0, t_final=T, model=stack(models),
                       reference=stack(refs), batched=("arm", "model", "reference"))
    trajs = [simulate(a, Gains(), q, t_final=T, model=m, reference=r, check_dt=False)
             for a, m, r, q in zip(arms, models, refs, Q0, strict=True)]
    _assert_equal(res, trajs)


def test_divergence_freeze_matches_simulate():
    """|q| > q_bound freezes the state at the same step as simulate's rollout."""
    q0 = np.array([[0.2, 0.2], [0.2, 0.9]])
    with pytest.warns(RuntimeWarning):
        trajs = _simulate_batch(q0, q_bound=0.91)
    res = batch_rollout(TwoLinkArm(), Gains(), q0, t_final=T, q_bound=0.91)
    assert bool(np.any(res.diverged))
    _assert_equal(res, trajs)


@pytest.mark.slow
def test_gradient_matches_simulate_gradient():
    """Reverse mode through the fast rollout (with and without checkpointing)
    equals the gradient of the same cost computed from simulate."""
    t_final, n = 0.02, 20
    arm = as_arrays(TwoLinkArm(), jnp.float64)
    ref, dist = as_arrays(SinusoidReference(), jnp.float64), as_arrays(SinusoidForce(), jnp.float64)
    q0 = jnp.asarray(Q0)

    def slow_cost(g):
        def one(q):
            return trajectory_metrics(simulate(TwoLinkArm(), g, q, t_final=t_final, check_dt=False)).ise

        return jnp.mean(jax.vmap(one)(q0))

    g0 = as_arrays(Gains(), jnp.float64)
    want = jax.jit(jax.grad(slow_cost))(g0)
    for ck in (False, True):
        run = make_batch_rollout(dt=1e-3, n_steps=n, model_is_plant=True, checkpoint=ck)
        got = jax.jit(jax.grad(
            lambda g, run=run: jnp.mean(run(arm, arm, g, ref, dist, q0, jnp.zeros_like(q0)).ise)))(g0)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-14)


def test_bad_input_is_config_error():
    with pytest.raises(ConfigError):
        batch_rollout(TwoLinkArm(), Gains(), Q0, t_final=T, controller="nope")
    with pytest.raises(ConfigError):
        batch_rollout(TwoLinkArm(), Gains(), np.zeros((3, 3)), t_final=T)
    with pytest.raises(ConfigError):
        batch_rollout(TwoLinkArm(), Gains(), Q0, t_final=T, batched=("nope",))


@pytest.mark.parametrize("controller", ["ctpd", "nstsmc", "nstsmc_rate"])
def test_other_controllers_equal_simulate(controller):
    from ftdo_jax.controllers import get_controller

    res = batch_rollout(TwoLinkArm(), None, Q0, t_final=0.05, controller=controller)
    trajs = [simulate(TwoLinkArm(), get_controller(controller).gains_type(), q, t_final=0.05,
                      controller=controller, check_dt=False) for q in Q0]
    for i, tr in enumerate(trajs):
        np.testing.assert_allclose(res.q[i], tr.q[-1], rtol=0, atol=TOL)
        np.testing.assert_allclose(res.dq[i], tr.dq[-1], rtol=0, atol=TOL)


def test_planar_three_links_equal_simulate():
    from ftdo_jax.planar import default_planar_arm

    arm = default_planar_arm(3)
    gains = Gains().for_joints(3)
    q0 = np.array([[0.2, 0.1, -0.1], [0.5, -0.3, 0.2]])
    res = batch_rollout(arm, gains, q0, t_final=0.05)
    for i, q in enumerate(q0):
        tr = simulate(arm, gains, q, t_final=0.05, check_dt=False)
        np.testing.assert_allclose(res.q[i], tr.q[-1], rtol=0, atol=TOL)
        np.testing.assert_allclose(res.ctrl[i], tr.ctrl_state[-1], rtol=0, atol=TOL)


def test_layouts_agree_for_the_study_and_the_objective():
    """The one rollout in either layout (struct of arrays, vmap) gives the study's
    metrics and the tuner's terms to rounding, divergence included."""
    from ftdo_jax.tune.objective import ObjectiveConfig, batch_terms

    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios
    from ftdo_jax.study import LoopSpec, batch_metrics

    cfg = ScenarioConfig(families=("sinusoid", "model_error", "initial_state", "noise"))
    scen = draw_scenarios(jax.random.PRNGKey(4), 6, cfg)
    gains = as_arrays(Gains(), jnp.float64)
    arm, ref = as_arrays(TwoLinkArm(), jnp.float64), as_arrays(as_reference(None), jnp.float64)
    spec = LoopSpec(t_final=0.2, t_obs=0.05, t_ss=0.1, q_bound=0.95)
    got = {lay: jax.jit(lambda s, lay=lay: batch_metrics(s, gains, arm, ref, spec, layout=lay))(
        scen) for lay in ("soa", "vmap")}
    assert bool(np.any(got["soa"]["diverged"]))  # the tight bound stops some samples
    for k in got["soa"]:
        np.testing.assert_allclose(got["vmap"][k], got["soa"][k], rtol=1e-11, atol=1e-13,
                                   err_msg=k)
    ocfg = ObjectiveConfig(t_final=0.2)
    terms = {lay: jax.jit(lambda s, lay=lay: batch_terms(gains, s, ocfg, layout=lay))(scen)
             for lay in ("soa", "vmap")}
    for a, b in zip(terms["soa"], terms["vmap"], strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-11, atol=1e-13)


def test_objective_freezes_a_diverged_rollout_and_counts_it():
    """The tuner's rollouts get the one rollout's divergence freeze: a diverged
    scenario keeps finite terms, costs +inf and counts in n_bad."""
    from ftdo_jax.tune.objective import ObjectiveConfig, batch_terms, breakdown, per_scenario_cost

    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios

    scen = draw_scenarios(jax.random.PRNGKey(4), 6, ScenarioConfig())
    gains = as_arrays(Gains(), jnp.float64)
    cfg = ObjectiveConfig(t_final=0.2, q_bound=0.95)
    terms = jax.jit(lambda s: batch_terms(gains, s, cfg))(scen)
    div = np.asarray(terms.diverged)
    assert div.any() and not div.all()
    assert all(np.isfinite(np.asarray(x)).all() for x in terms[:-1])
    per = np.asarray(per_scenario_cost(terms, cfg))
    np.testing.assert_array_equal(np.isinf(per), div)
    assert int(jax.jit(lambda s: breakdown(gains, s, cfg).n_bad)(scen)) == div.sum()
