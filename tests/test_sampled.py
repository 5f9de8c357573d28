"""Sampled-data control in the one rollout: the hold, the delay, the encoder,
the velocity estimates and the limit do what they model, checked against a
per-tick reference written here, and the continuous loop is untouched."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import Gains, TwoLinkArm, as_arrays, simulate
from ftdo_jax.arm import forward_dynamics
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.errors import ConfigError
from ftdo_jax.reference import as_reference
from ftdo_jax.sampled import ControlConfig

ARM = TwoLinkArm()
Q0 = jnp.array([0.3, 0.5])


def run(control, *, t_final=0.2, dt=1e-3, gains=None, **kw):
    return simulate(ARM, gains or Gains(), Q0, t_final=t_final, dt=dt, control=control, **kw)


def test_unsampled_control_is_the_continuous_loop_bit_for_bit():
    a = run(None)
    b = run(ControlConfig())
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_torque_is_held_over_each_tick_and_limited():
    per, limit = 5, 40.0
    tr = run(ControlConfig(period=per * 1e-3, torque_limit=limit))
    tau = np.asarray(tr.tau)
    k = np.arange(tau.shape[0])
    np.testing.assert_array_equal(tau, tau[k - k % per])  # zero-order hold
    assert np.abs(tau).max() <= limit and np.isclose(np.abs(tau).max(), limit)
    assert not np.array_equal(tau[per], tau[0])  # it does change at the ticks


@pytest.mark.parametrize("delay", [1, 3])
def test_delay_applies_the_torque_computed_k_ticks_earlier(delay):
    per = 2
    tr = run(ControlConfig(period=per * 1e-3, delay_ticks=delay))
    tau = np.asarray(tr.tau)
    newest = np.asarray(tr.ctrl_state.queue)[:, -1]  # the command of the latest tick
    ticks = np.arange(0, tau.shape[0], per)
    np.testing.assert_array_equal(tau[ticks[:delay]], 0.0)  # nothing computed yet
    np.testing.assert_array_equal(tau[ticks[delay:]], newest[ticks[:-delay]])


def test_the_law_sees_only_multiples_of_the_encoder_resolution():
    counts = 2**12
    tr = run(ControlConfig(period=2e-3, encoder_counts=counts, velocity="difference"))
    units = np.asarray(tr.ctrl_state.q_prev) / (2 * math.pi / counts)
    np.testing.assert_allclose(units, np.round(units), rtol=0, atol=1e-9)
    v = np.asarray(tr.ctrl_state.velocity)[2::2]  # differences of whole counts per tick
    steps = v * 2e-3 / (2 * math.pi / counts)
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-6)


def _per_tick_reference(control, gains, dt, n_ticks):
    """The sampled loop written plainly: Python over ticks, RK4 over plant steps."""
    ctrl = get_controller("bfttc_ftdo")
    ref, dist = as_reference(None), as_disturbance(None)
    T = control.period
    per = int(round(T / dt))
    delta = 2 * math.pi / control.encoder_counts
    a = 1.0 - math.exp(-2 * math.pi * control.velocity_cutoff_hz * T)
    q, dq = np.asarray(Q0, float), np.zeros(2)
    gamma = ctrl.init(gains, jnp.round(Q0 / delta) * delta, jnp.zeros(2))
    queue = [np.zeros(2)] * control.delay_ticks
    q_prev, v = None, np.zeros(2)
    qs = []
    for j in range(n_ticks):
        t = j * T
        qm = np.round(q / delta) * delta
        d = np.zeros(2) if q_prev is None else (qm - q_prev) / T
        v = v + a * (d - v) if control.velocity == "filtered" else d
        q_prev = qm
        tau_c, dgamma, _ = ctrl.law(t, jnp.asarray(qm), jnp.asarray(v), gamma, gains, ARM, ref,
                                    1e-4)
        queue.append(np.asarray(tau_c))
        tau = np.clip(queue.pop(0), -control.torque_limit, control.torque_limit)
        # anti-windup: the observer integrates the applied torque
        M = np.asarray(jax.jacfwd(lambda x: forward_dynamics(ARM, jnp.asarray(qm), jnp.zeros(2),
                                                             x) - forward_dynamics(
            ARM, jnp.asarray(qm), jnp.zeros(2), jnp.zeros(2)))(jnp.zeros(2)))
        gamma = np.asarray(gamma) + T * (np.asarray(dgamma) + M @ (tau - np.asarray(tau_c)))

        def f(s, y):
            return np.concatenate([y[2:], np.asarray(forward_dynamics(
                ARM, jnp.asarray(y[:2]), jnp.asarray(y[2:]), jnp.asarray(tau),
                dist(s)))])

        y = np.concatenate([q, dq])
        for i in range(per):
            s = t + i * dt
            k1 = f(s, y)
            k2 = f(s + dt / 2, y + dt / 2 * k1)
            k3 = f(s + dt / 2, y + dt / 2 * k2)
            k4 = f(s + dt, y + dt * k3)
            y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            qs.append(y[:2].copy())
        q, dq = y[:2], y[2:]
    return np.array(qs)


@pytest.mark.parametrize("velocity", ["difference", "filtered"])
def test_a_few_ticks_equal_a_plain_per_tick_reference(velocity):
    control = ControlConfig(period=3e-3, delay_ticks=2, encoder_counts=2**14, velocity=velocity,
                            velocity_cutoff_hz=50.0, torque_limit=30.0)
    n_ticks = 12
    tr = run(control, t_final=n_ticks * 3e-3)
    want = _per_tick_reference(control, as_arrays(Gains()), 1e-3, n_ticks)
    np.testing.assert_allclose(np.asarray(tr.q)[1:], want, rtol=0, atol=1e-12)


def test_a_tick_of_one_step_converges_to_the_continuous_loop_at_first_order():
    errs = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        cont = run(None, t_final=0.4, dt=dt)
        samp = run(ControlConfig(period=dt), t_final=0.4, dt=dt)
        errs.append(float(np.max(np.abs(np.asarray(samp.q) - np.asarray(cont.q)))))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 0.85) & (orders < 1.15)), (errs, orders)


def test_gradient_through_the_hold_matches_central_differences():
    control = ControlConfig(period=2e-3, delay_ticks=1, velocity="filtered", torque_limit=60.0)

    def cost(k1):
        g = Gains(k1=k1)
        tr = simulate(ARM, g, Q0, t_final=0.3, control=control, check_dt=False)
        return jnp.sum((tr.q - tr.q_ref) ** 2) * 1e-3

    k1 = jnp.asarray(15.0)
    grad = float(jax.grad(cost)(k1))
    h = 1e-4
    fd = (float(cost(k1 + h)) - float(cost(k1 - h))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_quantiser_gradient_is_straight_through_or_zero():
    from ftdo_jax.sampled import quantise

    x = jnp.array([0.1234, -0.9876])
    assert np.allclose(jax.grad(lambda v: jnp.sum(quantise(v, 64, "straight_through")))(x), 1.0)
    assert np.allclose(jax.grad(lambda v: jnp.sum(quantise(v, 64, "zero")))(x), 0.0)


@pytest.mark.parametrize("kw, field", [
    (dict(period=1.5e-3), "control.period"),
    (dict(period=-1e-3), "control.period"),
    (dict(period=1e-3, delay_ticks=-1), "control.delay_ticks"),
    (dict(period=1e-3, encoder_counts=1), "control.encoder_counts"),
    (dict(period=1e-3, velocity="kalman"), "control.velocity"),
    (dict(period=1e-3, torque_limit=0.0), "control.torque_limit"),
    (dict(delay_ticks=2), "control.period"),
])
def test_bad_settings_are_refused_naming_the_field(kw, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        run(ControlConfig(**kw))


def test_applied_torque_changes_only_a_controller_whose_observer_takes_it():
    """observer_torque = "applied" corrects the FTDO's rate by M⁻¹(τ_a − τ_c); a
    controller without such an observer (B-FTTC alone) runs the same either way."""
    kw = dict(period=1e-3, delay_ticks=1, torque_limit=10.0)
    runs = {(c, o): simulate(ARM, Gains(), Q0, t_final=0.05, controller=c,
                             control=ControlConfig(**kw, observer_torque=o))
            for c in ("bfttc", "bfttc_ftdo") for o in ("applied", "commanded")}
    np.testing.assert_array_equal(np.asarray(runs["bfttc", "applied"].q),
                                  np.asarray(runs["bfttc", "commanded"].q))
    assert not np.array_equal(np.asarray(runs["bfttc_ftdo", "applied"].q),
                              np.asarray(runs["bfttc_ftdo", "commanded"].q))


# --------------------------------------------------------------------------- studies


def _sampling_spec(chunk=6, block=3, control=None):
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec, StudySpec

    scen = ScenarioConfig(families=("sinusoid", "model_error", "initial_state", "sampling"),
                          sampling_period=(1e-3, 4e-3), sampling_delay=(0, 2),
                          sampling_bits=(10, 16), sampling_torque_limit=(20.0, 200.0))
    loop = LoopSpec(t_final=0.3, t_obs=0.1, t_ss=0.2, control=control)
    return StudySpec(loop=loop, scenarios=scen, n=6, seed=3, chunk=chunk, block=block)


@pytest.mark.parametrize("velocity", ["true", "filtered"])
def test_sampling_family_samples_equal_simulate_with_their_own_controller(velocity):
    """Each sample of the sampling family (its own tick, delay, encoder and limit)
    equals simulate with that sample's ControlConfig."""
    from ftdo_jax.metrics import Metrics, trajectory_metrics
    from ftdo_jax.scenarios import draw_scenarios, sampling_control, simulate_scenario
    from ftdo_jax.study import run_study

    control = ControlConfig(period=1e-3, velocity=velocity, velocity_cutoff_hz=80.0)
    spec = _sampling_spec(control=control)
    res = run_study(spec)
    scen = draw_scenarios(jax.random.PRNGKey(spec.seed), spec.n, spec.scenarios)
    steps = np.maximum(np.round(np.asarray(scen.sampling.period) / 1e-3), 1)
    assert len(set(steps.tolist())) > 1 and len(set(np.asarray(scen.sampling.delay))) > 1
    for i in range(spec.n):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], scen)
        c = sampling_control(one.sampling, 1e-3, control)
        assert c.period == steps[i] * 1e-3 and c.velocity == velocity
        traj = simulate_scenario(one, Gains(), t_final=0.3, control=control)
        m = trajectory_metrics(traj, t_obs=0.1, t_ss=0.2)
        for name in Metrics._fields:
            # the encoder's rounding may resolve a last-place difference of the two
            # layouts (sin and cos) to the other count, a 1e-9 relative effect
            np.testing.assert_allclose(res.samples[name][i], float(getattr(m, name)),
                                       rtol=1e-8, atol=1e-12, err_msg=f"sample {i}: {name}")
    lim = res.samples["sampling_torque_limit"]
    assert np.all((lim >= 20.0) & (lim <= 200.0))


def test_sampling_family_is_bit_identical_across_chunk_sizes():
    from ftdo_jax.study import run_study

    a = run_study(_sampling_spec(chunk=6, block=3)).samples
    b = run_study(_sampling_spec(chunk=3, block=3)).samples
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_families_without_sampling_draw_what_they_drew_before():
    """The sampling family has a key stream of its own: switching it on leaves
    every other family's draws alone."""
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios

    fams = ("sinusoid", "multisine", "model_error", "initial_state", "noise")
    a = draw_scenarios(jax.random.PRNGKey(1), 4, ScenarioConfig(families=fams))
    b = draw_scenarios(jax.random.PRNGKey(1), 4, ScenarioConfig(families=fams + ("sampling",)))
    assert a.sampling is None and b.sampling is not None
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b.replace(
            sampling=None, max_delay=None)), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("families, control", [
    (("sinusoid", "sampling", "noise"), ControlConfig(period=1e-3, velocity="filtered")),
    (("sinusoid", "model_error"), ControlConfig(period=2e-3, delay_ticks=1, encoder_counts=4096,
                                                velocity="difference", torque_limit=50.0)),
])
def test_sampled_studies_run_struct_of_arrays_without_fallback(families, control):
    from ftdo_jax import as_arrays, soa
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios
    from ftdo_jax.study import LoopSpec, batch_metrics

    scen = draw_scenarios(jax.random.PRNGKey(0), 4, ScenarioConfig(families=families))
    g, arm = as_arrays(Gains(), jnp.float64), as_arrays(ARM, jnp.float64)
    ref = as_arrays(as_reference(None), jnp.float64)
    with soa.count_fallbacks() as c:
        jax.make_jaxpr(lambda s: batch_metrics(s, g, arm, ref,
                                               LoopSpec(t_final=0.01, control=control)))(scen)
    assert not c, dict(c)
