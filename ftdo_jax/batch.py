"""Batched closed-loop rollouts: the one rollout over a batch, in either layout.

:func:`closed_loop_batch` runs :func:`ftdo_jax.integrate.rollout` of the closed
loop (:func:`~ftdo_jax.closed_loop.make_vector_field`) for a batch of samples,
in one of two layouts: ``"soa"`` (struct of arrays, :mod:`ftdo_jax.soa`: one
(B,) array per entry of q, q̇, M, …, which the CPU backend compiles into
contiguous, vectorised loops) or ``"vmap"`` (``jax.vmap`` of the one-sample
rollout). The study engine (:func:`ftdo_jax.study.batch_metrics`), the tuner's
objective (``tune/objective.py``) and :func:`batch_rollout` call it with their
own recorder.

``batch_rollout`` keeps only the final state and the integral of ‖e1‖², so
memory is O(batch); ``tests/test_batch.py`` checks it against ``simulate`` to
1e-10 in float64.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.closed_loop import LoopArgs
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import FINAL_STATE, SAMPLE, SOA, Recorder, Rollout, rollout
from ftdo_jax.online import sums_recorder
from ftdo_jax.powers import DEFAULT_EPS
from ftdo_jax.reference import as_reference
from ftdo_jax.sampled import make_loop
from ftdo_jax.soa import soa_call, tree_batched, tree_shared, tree_unbatch
from ftdo_jax.spatial import program_options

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


#: The layouts of :func:`closed_loop_batch`.
BATCH_LAYOUTS = ("soa", "vmap")


def closed_loop_batch(controller, eps: float, setup, inputs, shared_inputs, *,
                      recorder: Recorder = FINAL_STATE, dt: float, n_steps, layout: str = "soa",
                      model_is_plant: bool = False, q_bound=100.0, include_final: bool = False,
                      checkpoint=False, control=None, max_delay: int | None = None,
                      compact: bool = False) -> Rollout:
    """The one rollout of the closed loop over a batch (batch-leading results).

    Args:
      controller: a :class:`~ftdo_jax.controllers.Controller` (already wrapped
        for noise or saturation where a scenario asks for it).
      eps: signed-power regularisation (static).
      setup: ``setup(x, shared) -> (LoopArgs, q0, dq0)`` for one sample ``x``
        of ``inputs``.
      inputs: pytree whose leaves carry a leading batch axis B.
      shared_inputs: pytree shared by the batch.
      recorder: what each rollout keeps (:class:`~ftdo_jax.integrate.Recorder`).
      dt, n_steps: RK4 step (static) and number of steps (int, or traced: see
        :func:`~ftdo_jax.integrate.rollout`).
      layout: ``"soa"`` (struct of arrays) or ``"vmap"``.
      model_is_plant: the controller's model is the plant (see
        :func:`~ftdo_jax.closed_loop.make_vector_field`).
      q_bound: |q| beyond this [rad] counts as divergence (may be traced).
      include_final, checkpoint, compact: as for :func:`~ftdo_jax.integrate.rollout`.
      control: a :class:`~ftdo_jax.sampled.ControlConfig` (None: the continuous loop).
      max_delay: the sampled controller's numbers come per sample from
        ``LoopArgs.control`` (:func:`ftdo_jax.sampled.make_sampled_loop`).

    Returns:
      A :class:`~ftdo_jax.integrate.Rollout` whose leaves have a leading batch axis.
    """
    if layout not in BATCH_LAYOUTS:
        raise ConfigError("layout", layout, f"allowed: {', '.join(BATCH_LAYOUTS)}")
    loop = make_loop(controller, eps, dt=dt, control=control, model_is_plant=model_is_plant,
                     max_delay=max_delay)
    f, init = loop.vector_field, loop.init

    def bounded(y):
        return jnp.all(jnp.abs(y.q) <= q_bound)

    kw = dict(dt=dt, n_steps=n_steps, recorder=recorder, bounded=bounded,
              include_final=include_final, checkpoint=checkpoint, tick=loop.tick,
              compact=compact)
    if layout == "vmap":
        def one(x):
            args, q0, dq0 = setup(x, shared_inputs)
            return rollout(f, init(args, q0, dq0), args, layout=SAMPLE, **kw)

        return jax.vmap(one)(inputs)
    b = int(jax.tree_util.tree_leaves(inputs)[0].shape[0])
    args, q0, dq0 = soa_call(setup, tree_batched(inputs), tree_shared(shared_inputs))
    y0 = soa_call(init, args, q0, dq0, spread=True)
    return tree_unbatch(rollout(f, y0, args, layout=SOA, **kw), b)


def ise_recorder(n_joints: int, dtype, dt: float) -> Recorder:
    """∫‖e1‖² dt over the steps (rectangle rule, samples 0 … N − 1)."""
    return sums_recorder(n_joints, dtype, ("sum_sq",), lambda acc, n_steps: dt * acc.sum_sq)


def make_batch_rollout(controller: str = "bfttc_ftdo", eps: float = DEFAULT_EPS, *, dt: float,
                       n_steps: int, q_bound: float = 100.0, model_is_plant: bool = False,
                       batched: tuple = (), checkpoint: bool = True, layout: str = "soa"):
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
      checkpoint: each step under ``jax.checkpoint`` (the default, as
        :func:`ftdo_jax.integrate.rollout`): reverse mode keeps one carry per
        step and recomputes the stages (``ftdo bench`` rows ``jax_grad``,
        ``jax_grad_checkpoint``). No effect without differentiation.
      layout: ``"soa"`` or ``"vmap"`` (:func:`closed_loop_batch`).

    ``q0`` and ``dq0`` have shape (B, n).
    """
    ctrl = get_controller(controller)
    for name in batched:
        if name not in BATCHABLE:
            raise ConfigError("batched", name, f"allowed: {', '.join(BATCHABLE)}")

    def setup(x, shared_in):
        parts = {**shared_in, **x}
        return (LoopArgs(parts["arm"], parts["model"], parts["gains"], parts["reference"],
                         parts["disturbance"]), parts["q0"], parts["dq0"])

    def run(arm, model, gains, reference, disturbance, q0, dq0):
        named = dict(zip(BATCHABLE, (arm, model, gains, reference, disturbance), strict=True))
        inputs = {k: v for k, v in named.items() if k in batched} | {"q0": q0, "dq0": dq0}
        shared_in = {k: v for k, v in named.items() if k not in batched}
        r = closed_loop_batch(ctrl, eps, setup, inputs, shared_in,
                              recorder=ise_recorder(q0.shape[-1], q0.dtype, dt), dt=dt,
                              n_steps=n_steps, layout=layout, model_is_plant=model_is_plant,
                              q_bound=q_bound, checkpoint=checkpoint)
        return BatchResult(r.y.q, r.y.dq, r.y.ctrl, r.record, r.diverged, r.t_diverged)

    return run


@functools.lru_cache(maxsize=64)
def _compiled(controller, eps, dt, n_steps, q_bound, model_is_plant, batched, checkpoint,
              options=()):
    """The jitted batched rollout; ``options``: per-program XLA options as sorted
    (name, value) pairs (:func:`ftdo_jax.spatial.program_options` of the arms)."""
    fn = make_batch_rollout(controller, eps, dt=dt, n_steps=n_steps, q_bound=q_bound,
                            model_is_plant=model_is_plant, batched=batched, checkpoint=checkpoint)
    return jax.jit(fn, compiler_options=dict(options)) if options else jax.jit(fn)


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
    from ftdo_jax.simulate import check_settings

    ctrl = get_controller(controller)
    arm = TwoLinkArm() if arm is None else arm
    gains = ctrl.gains_type() if gains is None else gains
    if model_is_plant is None:
        model_is_plant = model is None
    model = arm if model is None else model
    n_steps = check_settings(t_final, dt, 1, eps)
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
    options = {**program_options(model), **program_options(arm)}
    fn = _compiled(ctrl.name, float(eps), float(dt), n_steps, float(q_bound),
                   bool(model_is_plant), tuple(sorted(set(batched))), False,
                   tuple(sorted(options.items())))
    return fn(*(leaves[k] for k in BATCHABLE), q0, dq0)
