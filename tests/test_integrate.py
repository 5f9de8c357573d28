"""RK4 and the scan rollout: both stage layouts are classical RK4, and the final
sample recorded inside the loop is the one evaluated after it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax.integrate import rk4_step, rollout, time_inputs, trajectory_recorder


def pendulum(t, y, args):
    """A forced pendulum, y = (q, v), with an output (its energy-like aux)."""
    q, v = y
    dv = -args * jnp.sin(q) + jnp.cos(2.0 * t)
    return (v, dv), {"e": 0.5 * v**2 - args * jnp.cos(q), "t": t}


def run(f, y0, args, **kw):
    """(ys, auxs, y_final, diverged, t_diverged) of a rollout that saves the trajectory."""
    r = rollout(f, y0, args, recorder=trajectory_recorder(), **kw)
    ys, auxs = r.saved
    return ys, auxs, r.y, r.diverged, r.t_diverged


def rk4_by_hand(f, t, y, dt, args):
    add = lambda a, b, c: jax.tree_util.tree_map(lambda x, k: x + c * k, a, b)  # noqa: E731
    k1, _ = f(t, y, args)
    k2, _ = f(t + dt / 2, add(y, k1, dt / 2), args)
    k3, _ = f(t + dt / 2, add(y, k2, dt / 2), args)
    k4, _ = f(t + dt, add(y, k3, dt), args)
    return jax.tree_util.tree_map(lambda x, a, b, c, d: x + dt / 6 * (a + 2 * b + 2 * c + d),
                                  y, k1, k2, k3, k4)


@pytest.mark.parametrize("compact", [False, True])
def test_rk4_step_is_classical_rk4_in_either_layout(compact):
    y = (jnp.asarray(0.7), jnp.asarray(-0.2))
    got, aux = jax.jit(lambda y: rk4_step(pendulum, 0.3, y, 0.05, 9.81, compact=compact))(y)
    want = rk4_by_hand(pendulum, 0.3, y, 0.05, 9.81)
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(aux["e"], pendulum(0.3, y, 9.81)[1]["e"], rtol=1e-15)
    assert float(aux["t"]) == 0.3  # the first stage's output, at (t, y)


def forcing_counted(calls):
    """The pendulum's forcing cos(2t) as a time input, counting its evaluations."""

    def forcing(t, args):
        calls.append(t)
        return jnp.cos(2.0 * t)

    @time_inputs(forcing)
    def field(t, y, args, u):
        q, v = y
        return (v, -args * jnp.sin(q) + u), {"e": 0.5 * v**2 - args * jnp.cos(q), "t": t}

    return field


@pytest.mark.parametrize("compact", [False, True])
def test_time_inputs_evaluated_once_per_distinct_stage_time_same_step(compact):
    """A field marked with time_inputs: called as f(t, y, args) it is the unmarked
    field; RK4 evaluates its input at t, t + dt/2 and t + dt only (three calls per
    step, not four), and the step equals classical RK4 of the unmarked field, in
    either layout, in a rollout and under jax.vmap over the state."""
    calls = []
    marked = forcing_counted(calls)
    y = (jnp.asarray(0.7), jnp.asarray(-0.2))
    np.testing.assert_array_equal(np.array(marked(0.3, y, 9.81)[0]),
                                  np.array(pendulum(0.3, y, 9.81)[0]))
    calls.clear()
    got, aux = jax.jit(lambda y: rk4_step(marked, 0.3, y, 0.05, 9.81, compact=compact))(y)
    assert len(calls) == 3
    want = rk4_by_hand(pendulum, 0.3, y, 0.05, 9.81)
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-15, atol=1e-15)
    assert float(aux["t"]) == 0.3
    kw = dict(dt=0.01, n_steps=40, compact=compact)
    for a, b in zip(run(marked, y, 9.81, **kw)[:3], run(pendulum, y, 9.81, **kw)[:3],
                    strict=True):
        for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-14, atol=1e-14)
    ys = (jnp.linspace(-1.0, 1.0, 5), jnp.zeros(5))
    batched = jax.vmap(lambda y: rk4_step(marked, 0.3, y, 0.05, 9.81, compact=compact)[0])(ys)
    for i in range(5):
        one = rk4_by_hand(pendulum, 0.3, (ys[0][i], ys[1][i]), 0.05, 9.81)
        np.testing.assert_allclose([batched[0][i], batched[1][i]], np.array(one), rtol=1e-15,
                                   atol=1e-15)


@pytest.mark.parametrize("compact", [False, True])
def test_time_inputs_carried_from_the_step_before(compact):
    """rk4_step with the input at t given (inputs_at_t, as the rollout carries it
    from the step before) evaluates it at t + dt/2 and t + dt only, returns the one
    at t + dt, and takes the same step; a field without the mark refuses it."""
    calls = []
    marked = forcing_counted(calls)
    y = (jnp.asarray(0.7), jnp.asarray(-0.2))
    got, aux, u_end = jax.jit(lambda y, u: rk4_step(marked, 0.3, y, 0.05, 9.81, compact=compact,
                                                    inputs_at_t=u))(y, jnp.cos(0.6))
    assert len(calls) == 2
    np.testing.assert_allclose(float(u_end), np.cos(2 * 0.35), rtol=1e-15)
    want = rk4_by_hand(pendulum, 0.3, y, 0.05, 9.81)
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-15, atol=1e-15)
    with pytest.raises(ValueError, match="time_inputs"):
        rk4_step(pendulum, 0.3, y, 0.05, 9.81, inputs_at_t=jnp.cos(0.6))


@pytest.mark.parametrize("save_every", [1, 4])
def test_include_final_records_the_final_sample_in_the_loop(save_every):
    y0 = (jnp.asarray(1.0), jnp.asarray(0.0))
    kw = dict(dt=0.01, n_steps=40, save_every=save_every)
    ys, auxs, y_fin, div, _ = run(pendulum, y0, 9.81, **kw)
    ys_f, auxs_f, y_fin_f, div_f, _ = run(pendulum, y0, 9.81, include_final=True,
                                          compact=True, **kw)
    assert ys_f[0].shape == (40 // save_every + 1,)
    for a, b in zip(ys + (auxs["e"],), ys_f + (auxs_f["e"],), strict=True):
        np.testing.assert_allclose(b[:-1], a, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(np.array([ys_f[0][-1], ys_f[1][-1]]), np.array(y_fin), rtol=1e-14)
    np.testing.assert_allclose(auxs_f["e"][-1], pendulum(0.4, y_fin, 9.81)[1]["e"], rtol=1e-14)
    np.testing.assert_allclose(auxs_f["t"][-1], 0.4, rtol=1e-14)
    np.testing.assert_allclose(np.array(y_fin_f), np.array(y_fin), rtol=1e-14)
    assert not bool(div) and not bool(div_f)


def test_discarded_final_step_never_counts_as_divergence():
    """y' = 1 reaches the bound y ≤ 1 exactly at t_final; the loop's extra
    iteration (whose step would pass it) is not a divergence, a real step is."""
    ramp = lambda t, y, args: (jnp.ones_like(y), y)  # noqa: E731
    kw = dict(dt=0.125, n_steps=8, bounded=lambda y: y <= 1.0 + 1e-12, include_final=True)
    ys, auxs, y_fin, div, t_div = run(ramp, jnp.asarray(0.0), None, **kw)
    assert not bool(div) and float(t_div) == np.inf
    np.testing.assert_allclose(ys, np.arange(9) * 0.125, rtol=0, atol=1e-15)
    np.testing.assert_allclose(auxs, ys, rtol=0, atol=0)
    ys, _, _, div, t_div = run(ramp, jnp.asarray(0.25), None, **kw)
    assert bool(div) and float(t_div) == pytest.approx(0.875)
    assert float(ys[-1]) == pytest.approx(1.0)  # frozen at the last good state


@pytest.mark.parametrize("compact", [False, True])
def test_checkpointed_steps_same_values_and_gradient_less_memory(compact):
    """checkpoint=True (each RK4 step under jax.checkpoint, the default) and False
    give the same rollout and the same reverse-mode gradient; the checkpointed
    gradient keeps less: only each step's starting state for the backward pass."""
    y0 = (jnp.asarray(1.0), jnp.asarray(0.3))

    def cost(g, checkpoint):
        ys, auxs, _, _, _ = run(pendulum, y0, g, dt=0.01, n_steps=400, compact=compact,
                                checkpoint=checkpoint)
        return jnp.sum(ys[0] ** 2) + jnp.sum(auxs["e"])

    vals, grads, temp = {}, {}, {}
    for ck in (True, False):
        vals[ck] = float(jax.jit(cost, static_argnums=1)(9.81, ck))
        grad = jax.jit(jax.grad(cost), static_argnums=1).lower(9.81, ck).compile()
        grads[ck] = float(grad(9.81))
        temp[ck] = grad.memory_analysis().temp_size_in_bytes
    assert vals[True] == vals[False]
    np.testing.assert_allclose(grads[True], grads[False], rtol=1e-13)
    h = 1e-6
    fd = (float(cost(9.81 + h, True)) - float(cost(9.81 - h, True))) / (2 * h)
    np.testing.assert_allclose(grads[True], fd, rtol=1e-6)
    assert temp[True] < 0.5 * temp[False], temp


def test_initial_carry_depends_on_the_args_value_for_value():
    """The rollout's initial carry is made to depend on the args (so that a scan under
    jvp, vmap or grad reaches its fixpoint on the first trace of its body): every
    value is kept bit for bit, -0.0, inf and NaN included, and the tangent it gets
    is zero."""
    from ftdo_jax.integrate import _depending_on

    tree = {"x": jnp.asarray([-0.0, jnp.inf, jnp.nan, 1.5]), "k": jnp.asarray(3, jnp.int32),
            "flag": jnp.asarray(True), "f32": jnp.asarray([2.0], jnp.float32)}
    args = {"g": jnp.asarray([jnp.inf, -2.0]), "n": 4}
    out = _depending_on(args, tree)
    for key in tree:
        assert out[key].dtype == tree[key].dtype
        np.testing.assert_array_equal(np.atleast_1d(np.asarray(out[key])).view(np.uint8),
                                      np.atleast_1d(np.asarray(tree[key])).view(np.uint8))
    _, tangent = jax.jvp(lambda a: _depending_on({"g": a}, tree)["x"], (args["g"],),
                         (jnp.ones(2),))
    np.testing.assert_array_equal(tangent, np.zeros(4))
    assert _depending_on({"n": 4}, tree) is tree  # no float to depend on
