"""The closed loop: SciPy agreement, vmap/jit, equation identities, convergence."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ftdo_jax import (
    ConstantForce,
    Gains,
    LoopArgs,
    LoopState,
    SinusoidForce,
    SinusoidReference,
    TwoLinkArm,
    fixed_time_bounds,
    get_controller,
    make_vector_field,
    runtime,
    simulate,
    trajectory_metrics,
)
from ftdo_jax.controllers.bfttc import kinematic_law

ARM, GAINS = TwoLinkArm(), Gains()
BOUNDS = fixed_time_bounds(GAINS)


@pytest.fixture(scope="module")
def paper_runs():
    """Case 1: q0 = 0.2, 0.4, 0.6 (both joints), 5 s, vmapped in one call."""
    q0s = jnp.array([[0.2, 0.2], [0.4, 0.4], [0.6, 0.6]])
    run = jax.vmap(lambda q0: simulate(ARM, GAINS, q0, t_final=5.0))
    return run(q0s)


def test_agrees_with_scipy_dop853():
    """RK4 (dt = 1 ms) against DOP853 (rtol 1e-10) on the same vector field, 1 s."""
    ctrl = get_controller("bfttc_ftdo")
    f = make_vector_field(ctrl, 1e-4)
    gains = GAINS.replace(**{k: jnp.asarray(getattr(GAINS, k), float) for k in
                             ("kappa1", "kappa2", "kappa3", "kappa4")})
    args = LoopArgs(ARM, ARM, gains, SinusoidReference(), SinusoidForce())

    @jax.jit
    def rhs(t, x):
        dy, _ = f(t, LoopState(x[:2], x[2:4], x[4:]), args)
        return jnp.concatenate([dy.q, dy.dq, dy.ctrl])

    x0 = np.array([0.2, 0.2, 0.0, 0.0, 0.0, 0.0])
    ts = np.linspace(0, 1, 1001)
    sol = solve_ivp(lambda t, x: np.asarray(rhs(t, jnp.asarray(x))), (0, 1), x0, method="DOP853",
                    rtol=1e-10, atol=1e-12, t_eval=ts)
    assert sol.success
    traj = simulate(ARM, GAINS, jnp.array([0.2, 0.2]), t_final=1.0)
    np.testing.assert_allclose(traj.q, sol.y[:2].T, atol=1e-6)
    np.testing.assert_allclose(traj.dq, sol.y[2:4].T, atol=1e-4)


def test_converges_before_T5_and_observer_after_T4(paper_runs):
    m = jax.vmap(lambda tr: trajectory_metrics(tr, t_obs=float(BOUNDS.T4)))(paper_runs)
    assert not np.any(paper_runs.diverged)
    assert np.all(np.asarray(m.convergence_time) < float(BOUNDS.T5))
    assert np.all(np.asarray(m.observer_rms) < 1e-2)
    # the estimate itself, not only its RMS, after T4
    late = np.asarray(paper_runs.t[0]) >= float(BOUNDS.T4)
    err = np.abs(np.asarray(paper_runs.omega_hat - paper_runs.omega))[:, late]
    assert err.max() < 1e-2


def test_omega_is_paper_uncertainty(paper_runs):
    """ω recorded = −M⁻¹Jᵀf (eq. 10) when the model is the plant."""
    from ftdo_jax import lumped_uncertainty

    tr = jax.tree_util.tree_map(lambda x: x[0], paper_runs)
    k = np.arange(0, 5001, 500)
    om = jax.vmap(lambda q, t: lumped_uncertainty(ARM, q, SinusoidForce()(t)))(tr.q[k], tr.t[k])
    np.testing.assert_allclose(tr.omega[k], om, atol=1e-12)


def test_observer_error_dynamics_eq32(paper_runs):
    """Ė = ω − ω̂ along the rollout (eq. 32), by central differences."""
    tr = jax.tree_util.tree_map(lambda x: x[0], paper_runs)
    E = np.asarray(tr.dq - tr.ctrl_state)
    dt = float(tr.t[1] - tr.t[0])
    dE = (E[2:] - E[:-2]) / (2 * dt)
    rhs = np.asarray(tr.omega - tr.omega_hat)[1:-1]
    k = slice(200, None)  # after the first fast transient
    np.testing.assert_allclose(dE[k], rhs[k], atol=2e-3)
    assert np.all(E[0] == 0)  # Γ(0) = q̇(0)


def test_e2_dynamics_eq22_with_compensation(paper_runs):
    """ė2 = −k1 e2 − α sig^{2−m/n}(e2) − β sig^{m/n}(e2) + ω − ω̂ (eqs. 20, 38)."""
    from ftdo_jax.powers import sig

    tr = jax.tree_util.tree_map(lambda x: x[0], paper_runs)
    av = jax.vmap(lambda t, q: kinematic_law(t, q, jax.tree_util.tree_map(jnp.asarray, GAINS),
                                             SinusoidReference(), 1e-4))(tr.t, tr.q)
    e2 = np.asarray(tr.dq - av)
    dt = float(tr.t[1] - tr.t[0])
    de2 = (e2[2:] - e2[:-2]) / (2 * dt)
    mn = GAINS.mn
    x = jnp.asarray(e2[1:-1])
    rhs = (-GAINS.k1 * x - GAINS.alpha * sig(x, 2 - mn) - GAINS.beta * sig(x, mn)
           + np.asarray(tr.omega - tr.omega_hat)[1:-1])
    k = slice(300, None)
    np.testing.assert_allclose(de2[k], rhs[k], atol=5e-3)


def test_alpha_v_dot_is_time_derivative(paper_runs):
    """α̇_v used by the controller equals d/dt α_v(t, q(t)) along (1, q̇)."""
    from ftdo_jax.controllers.bfttc import kinematic_law_and_rate

    tr = jax.tree_util.tree_map(lambda x: x[0], paper_runs)
    g = jax.tree_util.tree_map(jnp.asarray, GAINS)
    ref = SinusoidReference()
    k = np.arange(0, 600, 7)  # the transient, where the fractional terms matter
    t, q, dq = tr.t[k], tr.q[k], tr.dq[k]
    _, dav = jax.vmap(lambda t, q, dq: kinematic_law_and_rate(t, q, dq, g, ref, 1e-4))(t, q, dq)
    h = 1e-6
    av = lambda s, x: jax.vmap(lambda a, b: kinematic_law(a, b, g, ref, 1e-4))(s, x)  # noqa: E731
    fd = (av(t + h, q + h * dq) - av(t - h, q - h * dq)) / (2 * h)
    np.testing.assert_allclose(dav, fd, rtol=1e-6, atol=1e-6)


def test_vmap_equals_loop_and_jit_equals_no_jit():
    key = jax.random.PRNGKey(0)
    q0s = jax.random.uniform(key, (8, 2), minval=-1.0, maxval=1.0)
    sim = lambda q0: simulate(ARM, GAINS, q0, t_final=0.5)  # noqa: E731
    batched = jax.vmap(sim)(q0s)
    for i in range(8):
        single = sim(q0s[i])
        np.testing.assert_allclose(batched.q[i], single.q, rtol=0, atol=1e-13)
        np.testing.assert_allclose(batched.tau[i], single.tau, rtol=0, atol=1e-10)
    with jax.disable_jit():
        nojit = simulate(ARM, GAINS, q0s[0], t_final=0.02)
    jitted = simulate(ARM, GAINS, q0s[0], t_final=0.02)
    for a, b in zip(jax.tree_util.tree_leaves(nojit), jax.tree_util.tree_leaves(jitted), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)


def test_vmap_over_gains_and_disturbance():
    gains = jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x, float)] * 2), GAINS)
    gains = gains.replace(k1=jnp.array([15.0, 30.0]))
    run = jax.vmap(lambda g, a: simulate(ARM, g, jnp.array([0.2, 0.2]), t_final=0.3,
                                         disturbance=SinusoidForce(amplitude=a)))
    tr = run(gains, jnp.array([[0.2, 0.2], [0.5, 0.1]]))
    one = simulate(ARM, GAINS.replace(k1=30.0), jnp.array([0.2, 0.2]), t_final=0.3,
                   disturbance=SinusoidForce(amplitude=(0.5, 0.1)))
    np.testing.assert_allclose(tr.q[1], one.q, atol=1e-13)


@pytest.mark.shipped_compile
def test_single_rollout_options_change_neither_value_nor_path():
    """A call with concrete arrays compiles with SINGLE_ROLLOUT_OPTIONS (XLA's other
    CPU fusion emitters), a traced one (under jit, vmap, grad) does not; the
    program with the options and the one without give the same trajectory to
    rounding (paper case, 0.3 s: under XLA's default preset the two emitters
    round a few entries differently in the last place, so each entry is
    compared to 1e-12 of its array's largest entry)."""
    import importlib

    sim = importlib.import_module("ftdo_jax.simulate")
    single = sim._single_rollout_jit()
    if jax.default_backend() == "cpu" and runtime.preset_supported():
        assert single is not sim._simulate
    calls, out = [], {}
    q0 = jnp.array([0.2, 0.2])
    with pytest.MonkeyPatch.context() as mp:
        for name, fn in (("options", single), ("default", sim._simulate)):
            mp.setattr(sim, "_single_rollout_jit", lambda fn=fn: calls.append(1) or fn)
            out[name] = simulate(ARM, GAINS, q0, t_final=0.3)
        jax.jit(lambda q: simulate(ARM, GAINS, q, t_final=0.3)).lower(q0)  # traced: not taken
    assert len(calls) == 2
    for a, b in zip(*(jax.tree_util.tree_leaves(out[k]) for k in out), strict=True):
        b = np.asarray(b)
        scale = float(np.max(np.abs(b))) if b.size else 1.0
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-12, atol=1e-12 * scale)


def test_trajectory_shapes_and_save_every():
    tr = simulate(ARM, GAINS, [0.2, 0.2], t_final=0.1)
    assert tr.t.shape == (101,) and tr.t[-1] == pytest.approx(0.1)
    for k in ("q", "dq", "q_ref", "tau", "omega", "omega_hat"):
        assert getattr(tr, k).shape == (101, 2)
    sub = simulate(ARM, GAINS, [0.2, 0.2], t_final=0.1, save_every=10)
    assert sub.q.shape == (11, 2)
    np.testing.assert_allclose(sub.q, tr.q[::10], atol=1e-14)
    np.testing.assert_allclose(sub.tau, tr.tau[::10], atol=1e-12)
    np.testing.assert_allclose(sub.t, tr.t[::10], atol=1e-14)


def test_dtype_follows_input():
    tr = simulate(ARM, GAINS, np.array([0.2, 0.2], np.float32), t_final=0.2)
    assert tr.q.dtype == jnp.float32 and tr.tau.dtype == jnp.float32
    ref = simulate(ARM, GAINS, np.array([0.2, 0.2]), t_final=0.2)
    assert ref.q.dtype == jnp.float64
    np.testing.assert_allclose(tr.q, ref.q, atol=1e-4)


def test_exact_powers_run_and_match_regularised():
    ex = simulate(ARM, GAINS, [0.2, 0.2], t_final=2.0, eps=0.0)
    reg = simulate(ARM, GAINS, [0.2, 0.2], t_final=2.0)
    assert not bool(ex.diverged)
    np.testing.assert_allclose(ex.q, reg.q, atol=1e-4)


def test_divergence_reported_not_nan():
    """A huge constant force with no compensation: the state leaves the bound."""
    from ftdo_jax import PDGains

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        tr = simulate(ARM, PDGains(kp=1.0, kd=0.1), [0.2, 0.2], t_final=3.0, controller="ctpd",
                      disturbance=ConstantForce((5e4, 5e4)), q_bound=10.0)
    assert bool(tr.diverged)
    assert 0 < float(tr.t_diverged) < 3.0
    assert all(np.all(np.isfinite(np.asarray(x))) for x in (tr.q, tr.dq, tr.tau))
    assert any("diverged" in str(x.message) for x in w)


def test_model_error_shows_in_omega():
    """With a heavier plant, the recorded ω includes the model error."""
    plant = ARM.replace(m2=1.2)
    tr = simulate(plant, GAINS, [0.2, 0.2], t_final=1.0, model=ARM)
    same = simulate(ARM, GAINS, [0.2, 0.2], t_final=1.0)
    assert not bool(tr.diverged)
    assert float(jnp.max(jnp.abs(tr.omega - same.omega))) > 0.1
    m = trajectory_metrics(tr, t_obs=float(BOUNDS.T4))
    assert float(m.observer_rms) < 0.1


def test_ctpd_tracks_exact_model_without_disturbance():
    from ftdo_jax import NoForce

    tr = simulate(ARM, None, [0.2, 0.2], t_final=3.0, controller="ctpd", disturbance=NoForce())
    e = np.abs(np.asarray(tr.q - tr.q_ref))
    assert e[-1].max() < 1e-4  # ë + 20 ė + 100 e = 0 from e(0) = (0.2, −0.8)


def test_library_import_leaves_jax_config_alone():
    import subprocess
    import sys

    code = "import jax, ftdo_jax; print(jax.config.jax_enable_x64)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
