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
    boxes = scenario_boxes(cfg)
    for f in res["found"]:
        for k, v in f["params"].items():
            assert np.all(np.asarray(v) >= np.asarray(boxes.lo[k]) - 1e-12)
            assert np.all(np.asarray(v) <= np.asarray(boxes.hi[k]) + 1e-12)
