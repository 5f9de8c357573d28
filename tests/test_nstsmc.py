"""The NSTSMC baseline (eq. 47 reconstruction): its identities, and that it is
a real competitor on the paper's case."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import TwoLinkArm, get_controller, simulate, trajectory_metrics
from ftdo_jax._pytree import as_arrays
from ftdo_jax.controllers.nstsmc import (
    NSTSMCGains,
    equivalent_acceleration,
    rbf_centres,
    rbf_features,
    reaching_acceleration,
    sliding_surface,
    surface_gain,
    validate_nstsmc_gains,
    weight_rate,
)
from ftdo_jax.errors import ConfigError

G = NSTSMCGains()
GA = as_arrays(G)  # array leaves, for calling the equations directly
RNG = np.random.default_rng(0)


def _away_from_zero(n):
    x = RNG.uniform(0.05, 0.9, n)
    return x * RNG.choice([-1.0, 1.0], n)


def test_registered_with_paper_values():
    c = get_controller("nstsmc")
    assert c.gains_type is NSTSMCGains
    assert (G.a, G.b, G.g, G.h, G.gamma, G.nodes) == (0.9, 0.5, 0.6, 0.2, 10.0, 16)
    assert G.k2 == (0.001, 0.001) and G.k3 == (0.15, 0.15) and G.k4 == (50.0, 50.0)
    W0 = c.init(G, jnp.zeros(2), jnp.zeros(2))
    assert W0.shape == (2, 16) and not np.any(np.asarray(W0))


@pytest.mark.parametrize("trial", range(3))
def test_equivalent_control_makes_surface_rate_D_times_residual(trial):
    """ṡ = D (ë − v_eq) along any motion: the two M k3⁻¹ terms of eq. (47) are
    exactly the equivalent control of the surface (S). Checked by jvp of s."""
    e, de, dde = _away_from_zero(2), _away_from_zero(2), RNG.normal(size=2)
    _, s_dot = jax.jvp(lambda x, v: sliding_surface(x, v, GA, 0.0), (e, de), (de, dde))
    D = surface_gain(de, GA, 0.0)
    np.testing.assert_allclose(s_dot, D * (dde - equivalent_acceleration(e, de, GA, 0.0)),
                               rtol=1e-10, atol=1e-12)
    # with ë = v_eq the surface is invariant
    _, s_dot0 = jax.jvp(lambda x, v: sliding_surface(x, v, GA, 0.0), (e, de),
                        (de, equivalent_acceleration(e, de, GA, 0.0)))
    np.testing.assert_allclose(s_dot0, 0.0, atol=1e-12)


def test_adaptation_law_cancels_weight_error_in_lyapunov_rate():
    """With ω = W*ᵀZ and σ = 0, V = ½ sᵀs + ½ Σ W̃ᵀΓ⁻¹W̃ (W̃ = W* − Ŵ) has
    V̇ = Σ D s v_r ≤ 0: the sign and scale of law (A) are right."""
    g = GA.replace(sigma=0.0)
    q, dq = _away_from_zero(2), _away_from_zero(2)
    e, de = _away_from_zero(2), _away_from_zero(2)
    W, W_star = RNG.normal(size=(2, 16)), RNG.normal(size=(2, 16))
    Z = rbf_features(q, dq, g)
    s = sliding_surface(e, de, g, 0.0)
    v_r = reaching_acceleration(s, g, 0.0)
    dde = equivalent_acceleration(e, de, g, 0.0) + v_r + jnp.sum((W_star - W) * Z, axis=-1)
    _, s_dot = jax.jvp(lambda x, v: sliding_surface(x, v, g, 0.0), (e, de), (de, dde))
    D = surface_gain(de, g, 0.0)
    dW = weight_rate(W, Z, s, D, g)
    V_dot = s @ s_dot - jnp.sum((W_star - W) * dW) / g.gamma
    np.testing.assert_allclose(V_dot, jnp.sum(D * s * v_r), rtol=1e-9)
    assert V_dot < 0


def test_rbf_grid_and_features():
    c = rbf_centres(GA)
    assert c.shape == (16, 2)
    np.testing.assert_allclose(np.unique(np.asarray(c[:, 0])), [-1.5, -0.5, 0.5, 1.5])
    Z = rbf_features(jnp.array([-1.5, 0.3]), jnp.array([-1.5, 0.1]), GA)
    assert Z.shape == (2, 16)
    assert float(Z[0, 0]) == pytest.approx(1.0)  # on the first centre
    d2 = (0.3 - c[:, 0]) ** 2 + (0.1 - c[:, 1]) ** 2
    np.testing.assert_allclose(Z[1], np.exp(-d2 / GA.rbf_width**2), rtol=1e-12)


@pytest.mark.parametrize("kw, field", [
    ({"a": 0.4}, "gains.a"),          # a/b = 0.8 < 1
    ({"g": 0.3}, "gains.g"),          # g/h = 1.5 < a/b
    ({"nodes": 15}, "gains.nodes"),
    ({"k4": (50.0, -1.0)}, "gains.k4"),
    ({"sigma": -0.1}, "gains.sigma"),
])
def test_validation_names_the_field(kw, field):
    with pytest.raises(ConfigError) as exc:
        validate_nstsmc_gains(G.replace(**kw))
    assert exc.value.field == field


def test_converges_on_paper_case_through_cli(capsys):
    """``ftdo simulate --controller nstsmc`` from eq. (46), q(0) = [0.2 0.2], under
    the paper's force: |e| stays under 1e-3 rad (ftdo_jax.metrics' tol) from
    before 3 s to the end of a 4 s run."""
    import json

    from ftdo_jax.cli import main

    assert main(["simulate", "--controller", "nstsmc", "--t-final", "4", "--eps", "0",
                 "--tol", "1e-3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["controller"] == "nstsmc" and not report["diverged"]
    assert 0.0 < report["metrics"]["convergence_time"] < 3.0


@pytest.mark.slow
def test_converges_and_weights_bounded_over_40s():
    tr = simulate(TwoLinkArm(), G, jnp.array([0.2, 0.2]), t_final=40.0, controller="nstsmc",
                  eps=0.0, save_every=10)
    assert not bool(tr.diverged)
    t, W = np.asarray(tr.t), np.asarray(tr.ctrl_state)
    assert W.shape == (t.shape[0], 2, 16) and np.all(np.isfinite(W))
    absW = np.max(np.abs(W), axis=(1, 2))
    assert absW.max() < 1.0
    # σ-modification: the weights do not drift; the last 10 s stay below the first 10 s' peak
    assert absW[t >= 30].max() <= absW[t <= 10].max()
    e = np.asarray(tr.q - tr.q_ref)
    assert np.max(np.abs(e[t >= 3.0])) < 1e-3
    assert np.isfinite(float(trajectory_metrics(tr, tol=1e-3).convergence_time))


def test_nstsmc_runs_on_three_joints():
    """Per-joint gains broadcast to n joints (ftdo_jax.gains.per_joint's rule)."""
    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax import simulate
    from ftdo_jax.controllers.nstsmc import NSTSMCGains
    from ftdo_jax.planar import default_planar_arm

    g = NSTSMCGains().for_joints(3)
    assert np.shape(g.k4) == (3,)
    tr = simulate(default_planar_arm(3), g, jnp.full(3, 0.2), t_final=0.5, controller="nstsmc")
    assert not bool(tr.diverged) and np.all(np.isfinite(np.asarray(tr.tau)))
    assert tr.ctrl_state.shape[1] == 3
