"""``simulate``: one closed-loop rollout, returning a time-leading Trajectory.

Batch it with ``jax.vmap`` over q0, dq0, gains, disturbance or arm parameters,
and differentiate it with respect to the gains.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import validate_arm
from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains, validate_gains
from ftdo_jax.integrate import rollout
from ftdo_jax.powers import DEFAULT_EPS, slope_at_zero
from ftdo_jax.reference import as_reference

#: RK4's stability limit on the negative real axis: |λ dt| ≤ 2.785.
RK4_REAL_STABILITY = 2.785


class Trajectory(NamedTuple):
    """A rollout. Joint signals have shape (N+1, n), time-leading.

    Attributes:
      t: (N+1,) sample times [s].
      q, dq: joint angles [rad] and rates [rad/s].
      q_ref: desired angles q_d(t) [rad].
      tau: applied torques [N m].
      omega: lumped uncertainty ω of eq. (10) [rad/s²], relative to the
        controller's model.
      omega_hat: the observer's estimate ω̂ (zeros without an observer).
      ctrl_state: the controller's own state over time (Γ for the FTDO).
      diverged: () bool, True if the state became non-finite or |q| exceeded
        the bound; the state is frozen from then on.
      t_diverged: () time of divergence, +inf if none.
    """

    t: Any
    q: Any
    dq: Any
    q_ref: Any
    tau: Any
    omega: Any
    omega_hat: Any
    ctrl_state: Any
    diverged: Any
    t_diverged: Any


def fastest_rate(gains, eps: float) -> float:
    """The fastest linear rate [1/s] of the closed loop near zero error.

    Observer: κ1 + κ4 + κ2·slope(α1) + κ3·slope(β1); control loops:
    k + α·slope(2 − m/n) + β·slope(m/n), where slope is the regularised
    signed power's slope at 0 (:func:`ftdo_jax.powers.slope_at_zero`).
    """
    g = gains
    mn = g.m / g.n
    s_hi, s_lo = slope_at_zero(2 - mn, eps), slope_at_zero(mn, eps)
    obs = (
        np.asarray(g.kappa1, float) + np.asarray(g.kappa4, float)
        + np.asarray(g.kappa2, float) * slope_at_zero(float(np.max(g.alpha1)), eps)
        + np.asarray(g.kappa3, float) * slope_at_zero(float(np.min(g.beta1)), eps)
    )
    ctl = max(float(np.max(g.k0)), float(np.max(g.k1))) + float(np.max(g.alpha)) * s_hi + float(
        np.max(g.beta)
    ) * s_lo
    return float(max(np.max(obs), ctl))


def max_stable_dt(gains, eps: float) -> float:
    """Largest RK4 step stable for the fastest rate of ``gains``."""
    return RK4_REAL_STABILITY / fastest_rate(gains, eps)


def _is_concrete(tree) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _check_settings(t_final, dt, save_every, eps):
    for name, v in (("t_final", t_final), ("dt", dt)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
            raise ConfigError(name, v, "must be a finite number > 0")
    if not isinstance(eps, (int, float)) or not math.isfinite(eps) or eps < 0:
        raise ConfigError("eps", eps, "must be a number >= 0 (0 is the exact paper form)")
    n_steps = int(round(t_final / dt))
    if n_steps < 1:
        raise ConfigError("t_final", t_final, f"must be at least one step (dt = {dt})")
    if not isinstance(save_every, int) or save_every < 1 or n_steps % save_every:
        raise ConfigError(
            "save_every", save_every, f"must be a positive integer dividing the {n_steps} steps"
        )
    return n_steps


_STATIC = ("controller", "eps", "dt", "n_steps", "save_every", "q_bound")

#: XLA CPU options for one rollout called with concrete arrays (no vmap, jit or
#: grad around it). Such a program is compile-bound, and XLA's older fusion
#: emitters compile it in about half the CPU time at the same run speed
#: (``ftdo bench --compile``); batched programs keep the default emitters,
#: which run them faster.
SINGLE_ROLLOUT_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: Up to this many steps a single rollout uses :data:`SINGLE_ROLLOUT_OPTIONS`
#: (beyond it, a run-time difference of a few per cent could outweigh the
#: compile time saved).
SINGLE_ROLLOUT_MAX_STEPS = 200_000


def _simulate_impl(plant, model, gains, q0, dq0, reference, disturbance, *,
                   controller, eps, dt, n_steps, save_every, q_bound):
    f = make_vector_field(controller, eps)
    args = LoopArgs(plant, model, gains, reference, disturbance)
    y0 = LoopState(q0, dq0, controller.init(gains, q0, dq0))
    ys, outs, _, div, t_div = rollout(
        f, y0, args, dt=dt, n_steps=n_steps, save_every=save_every,
        bounded=lambda y: jnp.all(jnp.abs(y.q) <= q_bound), include_final=True, compact=True,
    )
    n_samples = n_steps // save_every
    t = jnp.arange(n_samples + 1, dtype=q0.dtype) * (dt * save_every)
    return Trajectory(t, ys.q, ys.dq, outs.q_ref, outs.tau, outs.omega, outs.omega_hat,
                      ys.ctrl, div, t_div)


_simulate = jax.jit(_simulate_impl, static_argnames=_STATIC)


@functools.cache
def _single_rollout_jit():
    """``_simulate`` compiled with :data:`SINGLE_ROLLOUT_OPTIONS` where they apply
    (a CPU backend whose XLA knows them), else ``_simulate`` itself."""
    from ftdo_jax.runtime import preset_supported

    if jax.default_backend() != "cpu" or not preset_supported():
        return _simulate
    return jax.jit(_simulate_impl, static_argnames=_STATIC,
                   compiler_options=SINGLE_ROLLOUT_OPTIONS)


def simulate(arm, gains=None, q0=(0.2, 0.2), dq0=None, *, t_final: float, dt: float = 1e-3,
             controller: str = "bfttc_ftdo", eps: float = DEFAULT_EPS, reference=None,
             disturbance=None, model=None, save_every: int = 1, q_bound: float = 100.0,
             check_dt: bool = True) -> Trajectory:
    """Roll out the closed loop with fixed-step RK4 inside ``lax.scan`` (jitted).

    Args:
      arm: the plant, e.g. ``TwoLinkArm()``.
      gains: the controller's gains (``Gains()`` for B-FTTC; ``None`` gives the
        controller's defaults).
      q0: (n,) initial joint angles [rad].
      dq0: (n,) initial joint rates [rad/s]; default zero.
      t_final: horizon [s] (static).
      dt: RK4 step [s] (static).
      controller: "bfttc_ftdo", "bfttc", "ctpd", or any registered name.
      eps: signed-power regularisation (static); 0 is the exact paper form.
      reference: callable t -> q_d(t); default [sin t, cos t].
      disturbance: callable t -> f(t) (end-effector force, shape (2,));
        default the paper's [0.2 sin t, 0.2 cos t].
      model: the arm the controller believes in; default the plant.
      save_every: keep every k-th sample (must divide the number of steps).
      q_bound: |q| beyond this [rad] counts as divergence.
      check_dt: refuse a step too large for RK4 stability with these gains.

    Returns:
      A :class:`Trajectory` in the dtype of ``q0`` (JAX's default float when
      ``q0`` is not an array).
    """
    ctrl = get_controller(controller)
    gains = ctrl.gains_type() if gains is None else gains
    if not isinstance(gains, ctrl.gains_type):
        raise ConfigError("gains", type(gains).__name__,
                          f"controller {ctrl.name!r} takes {ctrl.gains_type.__name__}")
    n_steps = _check_settings(t_final, dt, save_every, eps)
    model = arm if model is None else model
    n = arm.n_joints
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    dtype = q0.dtype
    dq0 = jnp.zeros_like(q0) if dq0 is None else jnp.asarray(dq0, dtype=dtype)
    for name, v in (("q0", q0), ("dq0", dq0)):
        if v.shape != (n,):
            raise ConfigError(name, np.asarray(v).tolist() if _is_concrete(v) else v.shape,
                              f"must have one value per joint ({n})")
    from ftdo_jax.validate import simulate_inputs  # finite state, whole steps, size, eps = 0 grads

    simulate_inputs(q0=q0, dq0=dq0, n=n, t_final=t_final, dt=dt, eps_value=eps,
                    save_every=save_every, gains=gains, dtype=dtype)
    if _is_concrete(arm):
        validate_arm(arm)
    if _is_concrete(model):
        validate_arm(model)
    if ctrl.validate is not None and _is_concrete(gains):
        ctrl.validate(gains)
    if isinstance(gains, Gains):
        validate_gains(gains, n)
        if check_dt and _is_concrete(gains):
            dt_max = max_stable_dt(gains, eps)
            if dt > dt_max:
                raise ConfigError(
                    "dt", dt,
                    f"too large for RK4 stability with these gains and eps = {eps}: "
                    f"the fastest rate is {fastest_rate(gains, eps):.4g}/s, use dt <= {dt_max:.3g}",
                )
    inputs = (arm, model, gains, q0, dq0, reference, disturbance)
    single = _is_concrete(inputs) and n_steps <= SINGLE_ROLLOUT_MAX_STEPS
    traj = (_single_rollout_jit() if single else _simulate)(
        as_arrays(arm, dtype), as_arrays(model, dtype), as_arrays(gains, dtype), q0, dq0,
        as_arrays(as_reference(reference, n), dtype), as_arrays(as_disturbance(disturbance), dtype),
        controller=ctrl, eps=float(eps), dt=float(dt), n_steps=n_steps,
        save_every=save_every, q_bound=float(q_bound),
    )
    if _is_concrete(traj.diverged) and bool(traj.diverged):
        warnings.warn(f"rollout diverged at t = {float(traj.t_diverged):.4g} s", RuntimeWarning,
                      stacklevel=2)
    return traj
