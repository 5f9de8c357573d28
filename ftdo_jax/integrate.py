"""Fixed-step RK4 and a ``lax.scan`` rollout.

Vector fields follow diffrax: ``f(t, y, args) -> (dy, aux)`` where ``y`` is any
pytree and ``aux`` a pytree of outputs at (t, y) (torques, estimates) that the
rollout records; RK4 returns the aux of its first stage, which is evaluated at
(t_k, y_k) anyway, so recording costs no extra evaluation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


#: Stages 2–4 of classical RK4: input y + a·k_prev at t + a, weight w in the sum.
_STAGE_A = (0.5, 0.5, 1.0)
_STAGE_W = (2.0, 2.0, 1.0)


def rk4_step(f, t, y, dt, args, *, compact: bool = False):
    """One classical Runge–Kutta step. Returns ``(y_next, aux_at_t)``.

    Stages 2–4 run as a ``lax.scan`` over one copy of ``f``: the same
    arithmetic as writing them out (inputs y + (dt/2)·k, sum
    ((k1 + 2 k2) + 2 k3) + k4), but XLA compiles ``f`` twice instead of four
    times, and on the CPU each stage's derivative is materialised once instead
    of being recomputed inside every fused op of the next stage.

    ``compact=True`` runs all four stages in the scan (stage 1 as
    y + 0·0 at t + 0, the sum started from 0 + k1: the same values), so XLA
    compiles ``f`` once: a rollout compiles faster, but ``aux`` is evaluated
    at every stage and the loop runs slower. ``simulate`` (compile-bound) uses
    it; the batched engines (run-time-bound) keep the default.
    ``ftdo bench --rk4-layouts`` measures both (docs/performance.md).
    ``f`` must return a derivative with the shapes of ``y``, as any ODE's does.
    """
    dtype = jax.tree_util.tree_leaves(y)[0].dtype

    def stage(carry, aw):
        k_prev, acc = carry
        a, w = aw
        k, aux = f(t + a, _axpy(a, k_prev, y), args)
        return (k, jax.tree_util.tree_map(lambda s, ki: s + w * ki, acc, k)), aux

    if compact:
        zeros = jax.tree_util.tree_map(jnp.zeros_like, y)
        a = jnp.asarray((0.0,) + _STAGE_A, dtype) * dt
        w = jnp.asarray((1.0,) + _STAGE_W, dtype)
        (_, acc), auxs = lax.scan(stage, (zeros, zeros), (a, w))
        aux = jax.tree_util.tree_map(lambda x: x[0], auxs)
    else:
        k1, aux = f(t, y, args)
        a = jnp.asarray(_STAGE_A, dtype) * dt
        w = jnp.asarray(_STAGE_W, dtype)
        (_, acc), _ = lax.scan(stage, (k1, k1), (a, w))
    y_next = jax.tree_util.tree_map(lambda y0, s: y0 + dt / 6 * s, y, acc)
    return y_next, aux


def _finite(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    ok = jnp.array(True)
    for leaf in leaves:
        ok = ok & jnp.all(jnp.isfinite(leaf))
    return ok


def rollout(f, y0, args, *, dt: float, n_steps: int, save_every: int = 1, bounded=None, t0=0.0,
            include_final: bool = False, compact: bool = False, checkpoint: bool = True):
    """Integrate ``f`` with RK4 for ``n_steps`` steps inside ``lax.scan``.

    A step whose result is non-finite, or fails ``bounded(y)``, marks the
    rollout diverged; from then on the state is frozen at its last good value,
    so no NaN spreads, and the time of divergence is kept.

    Args:
      f: vector field ``f(t, y, args) -> (dy, aux)``.
      y0: initial state pytree.
      args: pytree passed to ``f``.
      dt: step (static).
      n_steps: number of steps (static); must be a multiple of ``save_every``.
      save_every: keep every k-th sample (bounds memory).
      bounded: optional ``y -> bool`` (False = diverged).
      t0: initial time.
      include_final: also record the final sample (state and aux at
        t0 + n_steps·dt), from extra iterations of the same loop whose steps
        are discarded (one with ``save_every`` = 1, a block of ``save_every``
        otherwise), so the program needs no copy of ``f`` outside the loop.
      compact: one copy of ``f`` in the step (:func:`rk4_step`).
      checkpoint: ``jax.checkpoint`` each RK4 step (the default): under
        reverse-mode differentiation the backward pass recomputes a step's
        stages from the state it started from instead of storing them, so it
        keeps O(n_steps × state) rather than every stage's intermediates.
        Without differentiation nothing changes. On the CPU the stored
        intermediates cost more than the recomputation (``ftdo bench``, rows
        ``simulate_grad`` and ``simulate_grad_stored``).

    Returns:
      ``(ys, auxs, y_final, diverged, t_diverged)``: ``ys`` and ``auxs`` are
      time-leading with ``n_steps // save_every`` samples at t0, t0 + k dt, …,
      plus the final one if ``include_final``; ``t_diverged`` is +inf if never.
    """
    dtype = jax.tree_util.tree_leaves(y0)[0].dtype
    n_blocks = n_steps // save_every + int(include_final)
    n_iter = n_blocks * save_every

    def advance(t, y, args):
        return rk4_step(f, t, y, dt, args, compact=compact)

    if checkpoint:
        advance = jax.checkpoint(advance, prevent_cse=False)

    def step(carry, k):
        y, div, t_div = carry
        t = t0 + k.astype(dtype) * dt
        y_new, aux = advance(t, y, args)
        ok = _finite(y_new)
        if bounded is not None:
            ok = ok & bounded(y_new)
        past = k >= n_steps  # include_final's extra iterations: they record, never step
        newly = (~ok) & (~div) & (~past)
        t_div = jnp.where(newly, t + dt, t_div)
        div = div | newly
        y_next = jax.tree_util.tree_map(lambda a, b: jnp.where(div | past, a, b), y, y_new)
        return (y_next, div, t_div), (y, aux)

    def block(carry, b):
        ks = b * save_every + jnp.arange(save_every)
        carry, (ys, auxs) = lax.scan(step, carry, ks)
        first = jax.tree_util.tree_map(lambda x: x[0], (ys, auxs))
        return carry, first

    carry0 = (y0, jnp.array(False), jnp.array(jnp.inf, dtype=dtype))
    if save_every == 1:
        (y_fin, div, t_div), (ys, auxs) = lax.scan(step, carry0, jnp.arange(n_iter))
    else:
        (y_fin, div, t_div), (ys, auxs) = lax.scan(block, carry0, jnp.arange(n_blocks))
    return ys, auxs, y_fin, div, t_div
