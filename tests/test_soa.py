"""Struct-of-arrays evaluation (``ftdo_jax.soa``) equals ``jax.vmap`` of the same function."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import TwoLinkArm
from ftdo_jax._pytree import as_arrays
from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
from ftdo_jax.controllers import get_controller
from ftdo_jax.planar import default_planar_arm
from ftdo_jax.reference import SinusoidReference
from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios
from ftdo_jax.soa import Soa, batched, shared, soa_call, tree_batched, tree_unbatch, unbatch

B = 5


def _leaves_close(a, b, tol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=tol)


def test_round_trip_and_indexing():
    x = jnp.arange(24.0).reshape(4, 3, 2)  # batch 4, per-sample (3, 2)
    s = batched(x)
    assert s.shape == (3, 2) and len(s.entries) == 6 and s.entries[0].shape == (4,)
    np.testing.assert_array_equal(unbatch(s), x)
    np.testing.assert_array_equal(s[1, 0].entries[0], x[:, 1, 0])
    np.testing.assert_array_equal(unbatch(shared(jnp.ones(3)), 4), jnp.ones((4, 3)))


def test_structural_primitives_equal_vmap():
    """Slicing, stacking, transposes, reductions, cumsum, small matmuls and a solve
    (which falls back to a vmapped call) give vmap's result."""

    def f(m, v, c):
        a = m @ m.T + 3.0 * jnp.eye(3)
        w = jnp.concatenate([v[::-1], jnp.cumsum(v)])
        return (jnp.linalg.solve(a, v) + c, jnp.sum(a, axis=0) * jnp.max(w), a[1:, :2].T,
                jnp.stack([v, 2 * v], axis=1).reshape(-1), jnp.where(v > 0, jnp.tanh(v), v ** 3))

    key = jax.random.PRNGKey(0)
    m, v = jax.random.normal(key, (B, 3, 3)), jax.random.normal(jax.random.fold_in(key, 1), (B, 3))
    c = jnp.asarray(0.5)
    want = jax.vmap(f, in_axes=(0, 0, None))(m, v, c)
    got = tree_unbatch(soa_call(f, batched(m), batched(v), c), B)
    _leaves_close(got, want, 1e-12)


@pytest.mark.parametrize("controller", ["bfttc_ftdo", "bfttc", "ctpd", "nstsmc", "nstsmc_rate"])
@pytest.mark.parametrize("n_joints", [2, 3])
def test_closed_loop_equals_vmap(controller, n_joints):
    """The vector field of every controller on two- and three-link arms, with a
    study's per-sample plants (model error) and forces."""
    arm = TwoLinkArm() if n_joints == 2 else default_planar_arm(3)
    ctrl = get_controller(controller)
    g = ctrl.gains_type()
    g = as_arrays(g.for_joints(n_joints) if hasattr(g, "for_joints") else g)
    scen = draw_scenarios(jax.random.PRNGKey(0), B, ScenarioConfig(), arm)
    f = make_vector_field(ctrl, 1e-4)
    ref, model = as_arrays(SinusoidReference().for_joints(n_joints)), as_arrays(arm)

    def one(s):
        args = LoopArgs(s.plant, model, g, ref, s.disturbance)
        return f(0.3, LoopState(s.q0, s.dq0, ctrl.init(g, s.q0, s.dq0)), args)

    want = jax.jit(jax.vmap(one))(scen)
    got = jax.jit(lambda s: tree_unbatch(soa_call(one, tree_batched(s)), B))(scen)
    _leaves_close(got, want, 1e-9)


def test_gradient_and_jit_equal_vmap():
    def f(g, x):
        return jnp.sum(jnp.sin(g * x) ** 2 + g[0] * x[::-1])

    x = jax.random.normal(jax.random.PRNGKey(2), (B, 3))
    g = jnp.asarray([0.5, 1.5, -2.0])

    def loss_soa(g):
        return jnp.sum(unbatch(soa_call(f, g, batched(x)), B))

    def loss_vmap(g):
        return jnp.sum(jax.vmap(f, in_axes=(None, 0))(g, x))

    np.testing.assert_allclose(jax.grad(loss_soa)(g), jax.grad(loss_vmap)(g), rtol=1e-12)
    np.testing.assert_allclose(jax.jit(loss_soa)(g), loss_vmap(g), rtol=1e-12)
    assert isinstance(soa_call(f, g, batched(x)), Soa)


def _batched_ops(fn, *args):
    """(name, batched?) of every sin and cos in the jaxpr of ``fn(*args)``."""
    jaxpr = jax.make_jaxpr(fn)(*args)
    return [(e.primitive.name, bool(e.outvars[0].aval.shape)) for e in jaxpr.eqns
            if e.primitive.name in ("sin", "cos")]


def test_batched_sin_and_cos_are_the_polynomial_and_shared_ops_stay_shared():
    q = jnp.asarray(np.random.default_rng(0).uniform(-4.0, 4.0, (64, 2)))
    t = jnp.asarray(0.3)

    def f(t, q):
        return jnp.sin(q) * jnp.cos(q[::-1]) + jnp.sin(2.0 * t) * jnp.cos(t)

    def g(t, q):
        return tree_unbatch(soa_call(f, t, batched(q)), 64)

    out = g(t, q)
    np.testing.assert_allclose(out, jax.vmap(f, in_axes=(None, 0))(t, q), rtol=0, atol=4e-16)
    # the batched entries' sin and cos are polynomials; sin(2t), cos(t) are computed once
    assert sorted(_batched_ops(g, t, q)) == [("cos", False), ("sin", False)]
    grad = jax.grad(lambda x: g(t, x).sum())(q)
    np.testing.assert_allclose(grad, jax.grad(lambda x: jax.vmap(f, in_axes=(None, 0))(t, x).sum())(q),
                               rtol=0, atol=1e-14)


def test_float32_entries_keep_xla_sin():
    q = jnp.linspace(-3.0, 3.0, 16, dtype=jnp.float32).reshape(8, 2)
    ops = _batched_ops(lambda x: tree_unbatch(soa_call(jnp.sin, batched(x)), 8), q)
    assert ops == [("sin", True), ("sin", True)]
