"""Tests of the worst-case search (tune/worst_case.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ftdo_jax.tune.worst_case import apply_params, scenario_boxes, scenario_params, search

from ftdo_jax import Gains
from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios


def test_parameters_round_trip_through_the_scenario():
    """The searched parameters of a drawn scenario rebuild the same scenario."""
    cfg = ScenarioConfig()
    nominal = TwoLinkArm()
    batch = draw_scenarios(jax.random.PRNGKey(3), 2, cfg)
    z = scenario_params(batch, nominal)
    boxes = scenario_boxes(cfg)
    assert set(boxes.lo) == {"q0", "dq0", "sin_amplitude", "sin_frequency", "sin_phase", "factors"}
    for k in boxes.lo:
        assert np.all(np.asarray(z[k]) >= np.asarray(boxes.lo[k]) - 1e-12)
        assert np.all(np.asarray(z[k]) <= np.asarray(boxes.hi[k]) + 1e-12)
    one = jax.tree_util.tree_map(lambda x: x[1], batch)
    rebuilt = apply_params(one, {k: v[1] for k, v in z.items()}, nominal)
    for a, b in zip(jax.tree_util.tree_leaves(rebuilt), jax.tree_util.tree_leaves(one),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("metric", ["ise"])
def test_worst_case_found_is_at_least_the_monte_carlo_worst(metric):
    """Gradient ascent from 4 starts (another key than the Monte Carlo's) finds a
    scenario at least as bad as the worst of an equal-size Monte Carlo sample, and
    stays inside the boxes."""
    cfg = ScenarioConfig()
    res = search(Gains(), cfg, metric=metric, starts=4, steps=4, step0=0.25, t_final=0.3,
                 dtype=jnp.float64)
    assert res["monte_carlo"]["n"] == 16
    assert res["worst_found"] >= res["monte_carlo"]["worst"]
    assert res["worst_found"] > max(res["start_values"])  # the ascent moved the starts
    assert max(res["start_values"]) == res["history"][0]["max"]  # the first step's rollouts
    boxes = scenario_boxes(cfg)
    for f in res["found"]:
        for k, v in f["params"].items():
            assert np.all(np.asarray(v) >= np.asarray(boxes.lo[k]) - 1e-12)
            assert np.all(np.asarray(v) <= np.asarray(boxes.hi[k]) + 1e-12)


def test_ascent_gradient_forward_equals_reverse_and_central_differences():
    """The ascent's gradient with respect to every searched parameter (initial
    state, force, model error), forward mode against reverse mode and against
    central differences along random directions of the unit box."""
    from ftdo_jax.tune.objective import ObjectiveConfig, rollout_terms
    from ftdo_jax.tune.optimise import value_and_grad
    from ftdo_jax.tune.params import flatten
    from ftdo_jax.tune.worst_case import from_unit, to_unit

    from ftdo_jax._pytree import as_arrays

    scfg = ScenarioConfig()
    nominal = as_arrays(TwoLinkArm(), jnp.float64)
    gains = as_arrays(Gains(), jnp.float64)
    ocfg = ObjectiveConfig(t_final=0.2, checkpoint_chunk=0)
    one = jax.tree_util.tree_map(lambda x: x[0], draw_scenarios(jax.random.PRNGKey(5), 1, scfg))
    boxes = scenario_boxes(scfg)
    z = {k: v for k, v in scenario_params(one, nominal).items() if k in boxes.lo}
    u0 = to_unit(z, boxes)

    def f(u):
        terms = rollout_terms(gains, apply_params(one, from_unit(u, boxes), nominal), ocfg,
                              nominal)
        return terms.ise, terms

    grads = {m: jax.jit(lambda u, m=m: value_and_grad(f, m)(u)[1])(u0)
             for m in ("forward", "reverse")}
    g_fwd, g_rev = (np.asarray(flatten(grads[m])[0]) for m in ("forward", "reverse"))
    assert g_fwd.size == 16
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-10, atol=1e-14 * np.max(np.abs(g_rev)))
    x, layout = flatten(u0)
    value = jax.jit(lambda xx: f(layout(xx))[0])
    rng = np.random.default_rng(0)
    h = 1e-6
    for v in rng.normal(size=(2, x.size)):
        v = v / np.linalg.norm(v)
        fd = (float(value(x + h * v)) - float(value(x - h * v))) / (2 * h)
        assert abs(fd - float(g_fwd @ v)) <= 1e-5 * abs(fd), (fd, float(g_fwd @ v))
