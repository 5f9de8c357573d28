"""Struct-of-arrays evaluation (``ftdo_jax.soa``) equals ``jax.vmap`` of the same function."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import TwoLinkArm, soa, study
from ftdo_jax._pytree import as_arrays
from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
from ftdo_jax.controllers import CONTROLLERS, get_controller
from ftdo_jax.planar import default_planar_arm
from ftdo_jax.reference import SinusoidReference
from ftdo_jax.scenarios import FAMILIES, ScenarioConfig, draw_scenarios
from ftdo_jax.soa import (
    Soa,
    batched,
    count_fallbacks,
    shared,
    soa_call,
    tree_batched,
    tree_unbatch,
    unbatch,
)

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


# --------------------------------------------------------------------------- fallbacks


def test_calls_are_inlined_and_other_primitives_counted():
    """jit and checkpoint calls are interpreted inside (no fallback); a solve, a
    scan and the calls with a custom derivative (custom_vjp, relu's custom_jvp)
    run whole under vmap, counted by name, and keep their derivative rule."""

    @jax.custom_vjp
    def twice(x):
        return 2.0 * x

    twice.defvjp(lambda x: (2.0 * x, None), lambda _, ct: (2.0 * ct,))

    def calls(v):
        u = jax.checkpoint(lambda a: jnp.sin(a) * a)(v)
        return jax.jit(lambda a: jnp.cos(a) + 1.0)(u)

    def custom(v):
        return twice(jax.nn.relu(v))

    def loops(m, v):
        carry, ys = jax.lax.scan(lambda c, x: (c + x, c * x), 0.0, v)
        return jnp.linalg.solve(m @ m.T + 3.0 * jnp.eye(3), v) + carry, ys

    key = jax.random.PRNGKey(3)
    m, v = jax.random.normal(key, (B, 3, 3)), jax.random.normal(jax.random.fold_in(key, 1), (B, 3))
    soa.reset_fallbacks()
    with count_fallbacks() as c:
        got = jax.jit(lambda x: tree_unbatch(soa_call(calls, batched(x)), B))(v)
    assert not c and not soa.fallbacks()
    _leaves_close(got, jax.vmap(calls)(v), 1e-14)
    with count_fallbacks() as c:
        grad = jax.jit(jax.grad(lambda x: jnp.sum(tree_unbatch(soa_call(custom, batched(x)), B))))
        got = grad(v)
    assert c and set(c) <= {"custom_jvp_call", "custom_vjp_call"}, c
    _leaves_close(got, 2.0 * (v > 0), 1e-15)  # twice's rule is 2 ct: no other path
    soa.reset_fallbacks()
    with count_fallbacks() as c:
        got = jax.jit(lambda a, x: tree_unbatch(soa_call(loops, batched(a), batched(x)), B))(m, v)
    assert c["scan"] == 1 and sum(c.values()) >= 2  # the scan and the solve's primitives
    assert soa.fallbacks() == c
    _leaves_close(got, jax.vmap(loops)(m, v), 1e-12)
    soa.reset_fallbacks()
    assert not soa.fallbacks()


def test_random_draws_equal_vmap():
    """Typed keys (wrap, fold_in), their bits and the floats made from them
    (the noise family's draws) have rules: vmap's bits exactly, no fallback."""

    def draw(data, t, q):
        key = jax.random.fold_in(jax.random.wrap_key_data(data), jnp.floor(10 * t).astype(jnp.int32))
        z = jax.random.normal(key, (2,) + q.shape, q.dtype)
        return q + 1e-3 * z[0], z[1], jax.random.bits(jax.random.fold_in(key, 3), (3,))

    data = jax.random.key_data(jax.random.split(jax.random.key(1), B))
    q, t = jax.random.normal(jax.random.key(2), (B, 3)), jnp.asarray(0.37)
    with count_fallbacks() as c:
        got = jax.jit(lambda d: tree_unbatch(soa_call(draw, batched(d), t, batched(q)), B))(data)
        shared_key = jax.jit(lambda d: tree_unbatch(soa_call(draw, d, t, batched(q)), B))(data[0])
    assert not c
    for out, axis in ((got, 0), (shared_key, None)):
        want = jax.jit(jax.vmap(draw, in_axes=(axis, None, 0)))(data if axis == 0 else data[0],
                                                                t, q)
        # the same bits; the floats made from them to rounding (XLA fuses them differently)
        np.testing.assert_array_equal(out[2], want[2])
        np.testing.assert_allclose(out[0], want[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(out[1], want[1], rtol=0, atol=4e-15)


#: Family sets that together trace every family and both closed-loop forms: the
#: plant perturbed (model_error, payload: the full form) and the plant equal to the
#: model (the fast path), with step and pulse (which exclude each other) one in each.
_FAMILY_SETS = (tuple(f for f in FAMILIES if f != "pulse"),
                tuple(f for f in FAMILIES if f not in ("step", "model_error", "payload")))


@pytest.mark.parametrize("arm", ["two_link", "planar3"])
@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_study_engine_has_no_fallback(controller, arm, monkeypatch):
    """Every equation of a study's block program (every controller, both arm kinds,
    every scenario family) has a struct-of-arrays rule. ``run_study`` is traced,
    not compiled or run: its block function goes to ``jax.make_jaxpr``."""
    model = TwoLinkArm() if arm == "two_link" else default_planar_arm(3)
    traced, interpreted = [], []
    eval_ = soa._Interpreter.eval

    def counting_eval(self, *a):
        interpreted.append(1)
        return eval_(self, *a)

    def trace_only(block_fn, args, *_, **__):
        fn = getattr(block_fn, "__wrapped__", block_fn)  # the Python function: no jit cache
        traced.append(jax.make_jaxpr(fn)(jnp.arange(4, dtype=jnp.uint32), *args))

    monkeypatch.setattr(study, "run_chunks", trace_only)
    monkeypatch.setattr(soa._Interpreter, "eval", counting_eval)
    for families in _FAMILY_SETS:
        spec = study.StudySpec(loop=study.LoopSpec(controller=controller, t_final=0.003),
                               scenarios=ScenarioConfig(families=families), n=4, block=4,
                               model=model)
        with count_fallbacks() as c:
            study.run_study(spec)
        assert dict(c) == {}, f"{controller}, {arm}, {families}: fallbacks {dict(c)}"
    assert len(traced) == len(_FAMILY_SETS) and interpreted


def test_tuner_objective_has_no_fallback():
    """The tuner's objective (the one rollout with the terms recorder, every
    family on) and its gradient trace without a single fallback."""
    from ftdo_jax.tune.objective import ObjectiveConfig, objective

    from ftdo_jax import Gains, as_arrays
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios

    cfg = ObjectiveConfig(t_final=0.01, checkpoint_chunk=0)
    fams = ("sinusoid", "multisine", "model_error", "payload", "initial_state", "noise",
            "saturation")
    scen = draw_scenarios(jax.random.PRNGKey(0), 4, ScenarioConfig(families=fams))
    gains = as_arrays(Gains(), jnp.float64)
    with count_fallbacks() as c:
        jax.make_jaxpr(jax.grad(lambda g: objective(g, scen, cfg)))(gains)
    assert not c, dict(c)
