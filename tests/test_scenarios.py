"""Scenario families: pure functions of the key, physical model error, wrappers, bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import ConfigError, Gains, MultiSineForce, SinusoidForce, TwoLinkArm, simulate
from ftdo_jax.config import load_toml
from ftdo_jax.scenarios import (
    FAMILIES,
    NoisyGains,
    ScenarioConfig,
    ScenarioForce,
    draw_scenarios,
    measurement_noise,
    perturb_arm,
    simulate_scenario,
    with_measurement_noise,
    with_saturation,
)

KEY = jax.random.PRNGKey(3)
ALL = ScenarioConfig(families=tuple(f for f in FAMILIES if f != "step"))


def _take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _equal(a, b):
    return all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda x, y: bool(np.array_equal(np.asarray(x), np.asarray(y))), a, b)))


def test_sample_i_depends_only_on_its_index():
    big = draw_scenarios(KEY, 9, ALL)
    part = draw_scenarios(KEY, 3, ALL, start=5)
    assert _equal(_take(big, slice(5, 8)), part)
    assert not _equal(_take(big, 0), _take(big, 1))
    assert not _equal(draw_scenarios(jax.random.PRNGKey(4), 2, ALL), _take(big, slice(0, 2)))


def test_switching_a_family_leaves_the_others_draws_alone():
    a = draw_scenarios(KEY, 4, ScenarioConfig(families=("initial_state", "model_error")))
    b = draw_scenarios(KEY, 4, ScenarioConfig(families=("initial_state", "model_error",
                                                        "multisine", "noise")))
    assert _equal((a.q0, a.dq0, a.plant), (b.q0, b.dq0, b.plant))
    assert np.all(np.asarray(a.disturbance.ms_amplitude) == 0)
    assert np.any(np.asarray(b.disturbance.ms_amplitude) != 0)


def test_draws_lie_in_their_ranges():
    cfg = ScenarioConfig(families=ALL.families, model_error_percent=10.0, payload_mass=(0.0, 0.0),
                         q0_low=(-0.5, 0.0), q0_high=(0.5, 0.1))
    s = draw_scenarios(KEY, 200, cfg)
    nom = TwoLinkArm()
    for name in ("m1", "m2", "I1", "I2", "r1", "r2"):
        ratio = np.asarray(getattr(s.plant, name)) / getattr(nom, name)
        assert np.all(np.abs(ratio - 1) <= 0.1 + 1e-12), name
        assert ratio.std() > 0.03  # actually spread over ±10 %
    for name in ("l1", "l2", "g"):
        assert np.all(np.asarray(getattr(s.plant, name)) == getattr(nom, name))
    q0 = np.asarray(s.q0)
    assert np.all((q0 >= [-0.5, 0.0]) & (q0 <= [0.5, 0.1]))
    a = np.asarray(s.disturbance.sin_amplitude)
    assert np.all((a >= 0) & (a <= 0.4))
    on, off = np.asarray(s.disturbance.step_on), np.asarray(s.disturbance.step_off)
    assert np.all((on >= 0.5) & (on <= 5.0) & (off - on >= 0.1 - 1e-12) & (off - on <= 1.0 + 1e-12))


def test_payload_is_a_point_mass_at_the_tip():
    arm, mp = TwoLinkArm(), 0.3
    p = perturb_arm(arm, jnp.ones(6), mp)
    assert math.isclose(float(p.m2), arm.m2 + mp)
    # first and second moments of link 2 about joint 2 are those of the union
    assert math.isclose(float(p.m2 * p.r2), arm.m2 * arm.r2 + mp * arm.l2, rel_tol=1e-12)
    assert math.isclose(float(p.I2 + p.m2 * p.r2**2), arm.I2 + arm.m2 * arm.r2**2 + mp * arm.l2**2,
                        rel_tol=1e-12)
    assert float(p.m1) == arm.m1 and float(p.I1) == arm.I1


def test_force_is_the_sum_of_its_parts():
    s = _take(draw_scenarios(KEY, 1, ScenarioConfig(families=("sinusoid", "multisine", "pulse"))), 0)
    d = s.disturbance
    sin = SinusoidForce(d.sin_amplitude, d.sin_frequency, d.sin_phase)
    ms = MultiSineForce(d.ms_amplitude, d.ms_frequency, d.ms_phase)
    for t in np.linspace(0.0, 7.0, 57):
        on = float(d.step_on) <= t < float(d.step_off)
        want = sin(t) + ms(t) + (np.asarray(d.step_value) if on else 0.0)
        np.testing.assert_allclose(d(t), want, rtol=1e-13, atol=1e-15)
    assert ScenarioForce()(1.3).shape == (2,) and not np.any(np.asarray(ScenarioForce()(1.3)))


def test_plain_scenario_equals_simulate_with_the_same_plant_and_force():
    s = _take(draw_scenarios(KEY, 2, ScenarioConfig(families=("sinusoid", "model_error",
                                                               "initial_state"))), 1)
    a = simulate_scenario(s, Gains(), t_final=0.2)
    b = simulate(s.plant, Gains(), s.q0, s.dq0, t_final=0.2, disturbance=s.disturbance,
                 model=TwoLinkArm())
    np.testing.assert_array_equal(a.q, b.q)


def test_noise_is_piecewise_constant_per_step_and_seeded():
    g = NoisyGains(Gains(), jax.random.key(1), 0.1, 0.2, 1e-3)
    q, dq = jnp.zeros(2), jnp.zeros(2)
    n0 = measurement_noise(jnp.asarray(0.0), q, dq, g)
    n_mid = measurement_noise(jnp.asarray(0.5e-3), q, dq, g)
    n1 = measurement_noise(jnp.asarray(3 * 1e-3), q, dq, g)  # k·dt in floating point -> step k
    n1b = measurement_noise(jnp.asarray(3.5e-3), q, dq, g)
    assert _equal(n0, n_mid) and _equal(n1, n1b) and not _equal(n0, n1)
    g2 = NoisyGains(Gains(), jax.random.key(2), 0.1, 0.2, 1e-3)
    assert not _equal(n0, measurement_noise(jnp.asarray(0.0), q, dq, g2))
    zs = np.stack([np.asarray(measurement_noise(jnp.asarray(k * 1e-3), q, dq, g)[1])
                   for k in range(400)])
    assert 0.15 < zs.std() < 0.25  # sigma_dq = 0.2


def test_wrappers_reduce_to_the_controller_and_do_their_job():
    s = _take(draw_scenarios(KEY, 1, ScenarioConfig(families=("sinusoid", "initial_state"))), 0)
    base = simulate_scenario(s, Gains(), t_final=0.3)
    quiet = simulate(s.plant, NoisyGains(Gains(), jax.random.key(0), 0.0, 0.0, 1e-3), s.q0, s.dq0,
                     t_final=0.3, controller=with_measurement_noise("bfttc_ftdo"),
                     disturbance=s.disturbance, model=TwoLinkArm())
    np.testing.assert_array_equal(base.q, quiet.q)
    noisy = simulate_scenario(s.replace(noisy=True, noise_q=jnp.asarray(1e-3),
                                        noise_dq=jnp.asarray(1e-2)), Gains(), t_final=0.3)
    assert not np.array_equal(base.q, noisy.q)
    assert np.max(np.abs(np.asarray(base.q - noisy.q))) < 0.05  # a perturbation, not a blow-up
    cap = 0.25 * float(np.max(np.abs(base.tau)))
    sat = simulate_scenario(s.replace(saturated=True, tau_max=jnp.asarray(cap)), Gains(),
                            t_final=0.3)
    assert float(np.max(np.abs(sat.tau))) <= cap + 1e-12
    assert with_saturation("bfttc") is with_saturation("bfttc")  # cached: jit reuses it


@pytest.mark.parametrize("kw", [
    {"families": ("sinusoid", "gusts")},
    {"model_error_percent": 100.0},
    {"model_error_percent": -1.0},
    {"q0_low": (0.5, 0.0), "q0_high": (0.0, 1.0)},
    {"dq0_low": 1.0, "dq0_high": 0.0},
    {"sin_amplitude": (0.5, 0.1)},
    {"tau_max": 0.0},
    {"families": ("step", "pulse")},
])
def test_bad_config_raises(kw):
    with pytest.raises(ConfigError):
        ScenarioConfig(**kw)


def test_bad_n_and_from_dict(tmp_path):
    with pytest.raises(ConfigError):
        draw_scenarios(KEY, -1)
    with pytest.raises(ConfigError, match="unknown key"):
        ScenarioConfig.from_dict({"familes": ["sinusoid"]})
    f = tmp_path / "s.toml"
    f.write_text('[scenarios]\nfamilies = ["step", "payload"]\npayload_mass = [0.1, 0.2]\n')
    cfg = ScenarioConfig.from_dict(load_toml(f)["scenarios"])
    assert cfg.families == ("step", "payload") and cfg.payload_mass == (0.1, 0.2)


def test_planar_arm_scenarios_with_model_error():
    """The defaults fit any joint count; a PlanarArm plant is scaled link by link."""
    from ftdo_jax.planar import default_planar_arm

    arm = default_planar_arm(3)
    cfg = ScenarioConfig(families=("sinusoid", "model_error", "initial_state"))
    s = draw_scenarios(jax.random.PRNGKey(3), 5, cfg, arm)
    assert s.q0.shape == (5, 3) and s.dq0.shape == (5, 3)
    assert np.all(np.abs(np.asarray(s.q0)) <= 1.0)
    ratio = np.asarray(s.plant.mass) / np.asarray(arm.mass)
    assert ratio.shape == (5, 3)
    assert np.all((ratio >= 0.8 - 1e-12) & (ratio <= 1.2 + 1e-12)) and np.ptp(ratio) > 0
