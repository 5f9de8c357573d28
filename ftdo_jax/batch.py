"""Final states of a batch of closed-loop rollouts, struct of arrays.

``batch_rollout`` runs the closed loop of :func:`ftdo_jax.simulate` (the same
``make_vector_field`` and ``rk4_step``, the same divergence freeze) for a
batch of initial states, arms, gains, references or forces, and keeps only
the final state and the integral of ‖e1‖², so memory is O(batch). Its
per-sample functions run struct of arrays (:mod:`ftdo_jax.soa`): one (B,)
array per entry of q, q̇, M, …, which the CPU backend compiles into
contiguous, vectorised loops. ``tests/test_batch.py`` checks it against
``simulate`` to 1e-10 in float64.

Studies with metrics are :func:`ftdo_jax.study.run_study` (random scenarios,
chunked, over all devices) and :func:`ftdo_jax.study.run_batch`; this module
is the plain batched rollout (and the one ``ftdo bench`` times).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import _finite, rk4_step
from ftdo_jax.powers import DEFAULT_EPS
from ftdo_jax.reference import as_reference
from ftdo_jax.soa import shared, soa_call, spread, tree_batched, tree_shared, tree_unbatch

#: The inputs that may carry a leading batch axis.
BATCHABLE = ("arm", "model", "gains", "reference", "disturbance")


class BatchResult(NamedTuple):
    """Final state of a batch of rollouts (batch-leading).

    Attributes:
      q, dq: (B, n) joint angles and rates at t_final.
      ctrl: the controller's state at t_final (the FTDO's Γ: (B, n); ``()`` when
        the controller has none).
      ise: (B,) ∫‖e1‖² dt by the rectangle rule over the steps (the ``ise`` of
        :func:`ftdo_jax.trajectory_metrics` with save_every = 1).
      diverged: (B,) bool; t_diverged: (B,) time of divergence (+inf if none).
    """

    q: Any
    dq: Any
    ctrl: Any
    ise: Any
    diverged: Any
    t_diverged: Any


def make_batch_rollout(controller: str = "bfttc_ftdo", eps: float = DEFAULT_EPS, *, dt: float,
                       n_steps: int, q_bound: float = 100.0, model_is_plant: bool = False,
                       batched: tuple = (), checkpoint: bool = True):
    """A pure function ``run(arm, model, gains, reference, disturbance, q0, dq0) -> BatchResult``.

    Jittable and differentiable (``jax.grad`` of ``run(...).ise.mean()`` with
    respect to the gains); :func:`batch_rollout` wraps it with checks and ``jit``.

    Args:
      controller: a registered controller name.
      eps: signed-power regularisation (static).
      dt, n_steps: RK4 step and number of steps (static).
      q_bound: |q| beyond this counts as divergence.
      model_is_plant: the controller's model is the plant (``model`` is then
        not read; see :func:`ftdo_jax.closed_loop.make_vector_field`).
      batched: names among :data:`BATCHABLE` whose leaves carry a leading batch axis.
      checkpoint: wrap each step in ``jax.checkpoint`` (the default, as
        :func:`ftdo_jax.integrate.rollout`: reverse mode keeps one carry per
        step and recomputes the stages; about half the gradient's cost of
        storing them, ``ftdo bench`` rows ``jax_grad``, ``jax_grad_checkpoint``).
        No effect without differentiation.

    ``q0`` and ``dq0`` have shape (B, n).
    """
    ctrl = get_controller(controller)
    for name in batched:
        if name not in BATCHABLE:
            raise ConfigError("batched", name, f"allowed: {', '.join(BATCHABLE)}")
    f = make_vector_field(ctrl, eps, model_is_plant=model_is_plant)

    def init(q0, dq0, gains):
        return LoopState(q0, dq0, ctrl.init(gains, q0, dq0))

    def freeze(y, y_new, div, t_div, ise, e1, t):
        ok = _finite(y_new) & jnp.all(jnp.abs(y_new.q) <= q_bound)
        t_div = jnp.where((~ok) & (~div), t + dt, t_div)
        div = div | (~ok)
        y = jax.tree_util.tree_map(lambda u, v: jnp.where(div, u, v), y, y_new)
        return y, div, t_div, ise + dt * jnp.sum(e1**2)

    def vector_field(t, y, args):
        return soa_call(f, t, y, args, spread=True)

    def run(arm, model, gains, reference, disturbance, q0, dq0):
        b = q0.shape[0]
        dtype = q0.dtype
        lift = {name: (tree_batched if name in batched else tree_shared)(x) for name, x in
                zip(BATCHABLE, (arm, model, gains, reference, disturbance), strict=True)}
        args = LoopArgs(lift["arm"], lift["model"], lift["gains"], lift["reference"],
                        lift["disturbance"])
        q0s, dq0s = tree_batched(q0), tree_batched(dq0)
        y0 = soa_call(init, q0s, dq0s, args.gains, spread=True)

        def step(carry, k):
            y, div, t_div, ise = carry
            t = k.astype(dtype) * dt
            y_new, out = rk4_step(vector_field, t, y, dt, args)
            e1 = soa_call(lambda q, r: q - r, y.q, out.q_ref)
            return soa_call(freeze, y, y_new, div, t_div, ise, e1, t, spread=True), None

        if checkpoint:
            step = jax.checkpoint(step)
        carry0 = spread((y0, shared(jnp.asarray(False)), shared(jnp.asarray(jnp.inf, dtype)),
                         shared(jnp.zeros((), dtype))), b)
        (y, div, t_div, ise), _ = lax.scan(step, carry0, jnp.arange(n_steps))
        y, div, t_div, ise = tree_unbatch((y, div, t_div, ise), b)
        return BatchResult(y.q, y.dq, y.ctrl, ise, div, t_div)

    return run


@functools.lru_cache(maxsize=64)
def _compiled(controller, eps, dt, n_steps, q_bound, model_is_plant, batched, checkpoint):
    return jax.jit(make_batch_rollout(controller, eps, dt=dt, n_steps=n_steps, q_bound=q_bound,
                                      model_is_plant=model_is_plant, batched=batched,
                                      checkpoint=checkpoint))


def batch_rollout(arm=None, gains=None, q0=(0.2, 0.2), dq0=None, *, t_final: float,
                  dt: float = 1e-3, controller: str = "bfttc_ftdo", eps: float = DEFAULT_EPS,
                  reference=None, disturbance=None, model=None, q_bound: float = 100.0,
                  batched: tuple = (), model_is_plant: bool | None = None, dtype=None
                  ) -> BatchResult:
    """Final states of a batch of closed-loop rollouts (jitted, struct of arrays).

    Equal to the last sample of ``jax.vmap`` of :func:`ftdo_jax.simulate` to rounding.

    Args:
      arm: the plant (default ``TwoLinkArm()``); any arm ``simulate`` takes.
      gains: the controller's gains (default its defaults).
      q0: (B, n) initial angles (an (n,) vector is one sample); dq0: (B, n) or None (zeros).
      t_final, dt: horizon and RK4 step [s].
      controller: a registered controller name.
      eps: signed-power regularisation (static); 0 = exact paper form.
      reference, disturbance: as in ``simulate`` (defaults: the paper's).
      model: the controller's arm (default: the plant).
      q_bound: |q| beyond this [rad] counts as divergence.
      batched: which of :data:`BATCHABLE` carry a leading batch axis of size B.
      model_is_plant: default True when ``model`` is None (pass True only when
        ``model`` equals the plant).
      dtype: floating dtype (default that of ``q0``, or JAX's default float).

    Returns:
      A :class:`BatchResult` (batch-leading arrays).
    """
    from ftdo_jax.simulate import _check_settings

    ctrl = get_controller(controller)
    arm = TwoLinkArm() if arm is None else arm
    gains = ctrl.gains_type() if gains is None else gains
    if model_is_plant is None:
        model_is_plant = model is None
    model = arm if model is None else model
    n_steps = _check_settings(t_final, dt, 1, eps)
    q0 = jnp.asarray(q0)
    if dtype is None:
        dtype = q0.dtype if jnp.issubdtype(q0.dtype, jnp.floating) else jnp.result_type(float)
    q0 = jnp.atleast_2d(q0.astype(dtype))
    n = arm.n_joints
    if q0.ndim != 2 or q0.shape[1] != n:
        raise ConfigError("q0", tuple(q0.shape), f"must have shape (B, {n})")
    dq0 = (jnp.zeros_like(q0) if dq0 is None
           else jnp.broadcast_to(jnp.asarray(dq0, dtype), q0.shape))
    leaves = {"arm": arm, "model": model, "gains": gains,
              "reference": as_reference(reference, n), "disturbance": as_disturbance(disturbance)}
    leaves = {k: as_arrays(v, dtype) for k, v in leaves.items()}
    fn = _compiled(ctrl.name, float(eps), float(dt), n_steps, float(q_bound),
                   bool(model_is_plant), tuple(sorted(set(batched))), False)
    return fn(*(leaves[k] for k in BATCHABLE), q0, dq0)
