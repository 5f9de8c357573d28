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

from ftdo_jax import validate
from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import validate_arm
from ftdo_jax.closed_loop import LoopArgs
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.errors import ConfigError, warn
from ftdo_jax.gains import Gains, validate_gains
from ftdo_jax.integrate import rollout, trajectory_recorder
from ftdo_jax.powers import DEFAULT_EPS
from ftdo_jax.reference import as_reference
from ftdo_jax.sampled import ControlConfig, make_loop
from ftdo_jax.stability import (  # noqa: F401  (fastest_rate, max_stable_dt: public here too)
    check_stable_dt,
    fastest_rate,
    max_stable_dt,
)
from ftdo_jax.tracing import concrete_array, is_concrete, is_differentiated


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


def check_settings(t_final, dt, save_every, eps) -> int:
    """The number of steps of a rollout of ``t_final`` in steps of ``dt``: both
    finite > 0, ``eps`` >= 0, at least one step, and ``save_every`` a positive
    integer dividing the steps (ConfigError otherwise)."""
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


def check_initial_state(name: str, v, n: int, q_bound: float | None = None) -> None:
    """q0 / q̇0 of ``n`` joints, finite, |q0| within ``q_bound`` (skipped when traced)."""
    if not is_concrete(v):
        return
    a = concrete_array(v)
    if a is None:
        raise ConfigError(name, v, f"must be one finite number per joint ({n})")
    if a.shape[-1:] != (n,):
        raise ConfigError(name, a.tolist(), f"must have one value per joint ({n})")
    if not np.all(np.isfinite(a)):
        raise ConfigError(name, a.tolist(), "must be finite numbers (no NaN or inf)")
    if q_bound is not None and np.any(np.abs(a) > q_bound):
        raise ConfigError(name, a.tolist(), f"|q0| beyond the divergence bound {q_bound:g} rad "
                          "would count as diverged at once; allowed: |q0| <= q_bound")


def warn_exact_gradient(gains, eps_value: float, depth: int = 1) -> None:
    """Warn when a rollout with exact signed powers (eps = 0) is differentiated."""
    if eps_value == 0 and is_differentiated(gains):
        warn("eps = 0 under differentiation: gradients through exact signed powers are "
             "wrong by orders of magnitude (|e1|^(m/n - 1) is unbounded at e1 = 0); "
             "use eps > 0, e.g. 1e-4", depth=depth)


def check_inputs(*, q0, dq0, n: int, t_final, dt, eps_value, save_every, gains,
                 dtype, q_bound=None) -> None:
    """What ``simulate`` checks beyond its settings: finite initial state, a
    whole number of steps, resources, and exact-power gradients."""
    check_initial_state("q0", q0, n, q_bound)
    check_initial_state("dq0", dq0, n)
    n_steps = validate.steps(t_final, dt)
    name = np.dtype(dtype).name if dtype is not None else "float64"
    validate.check_float32_steps(n_steps, name, t_final)
    if isinstance(save_every, int) and save_every >= 1:
        validate.check_resources(n_steps=n_steps, n_joints=n, itemsize=np.dtype(dtype).itemsize,
                                 stored_samples=n_steps // save_every + 1, value=t_final)
    warn_exact_gradient(gains, eps_value, depth=3)  # simulate's caller


_STATIC = ("controller", "eps", "dt", "n_steps", "save_every", "q_bound", "control")

#: XLA CPU options for one rollout called with concrete arrays (no vmap, jit or
#: grad around it). Such a program is compile-bound, and XLA's older fusion
#: emitters compile it faster at the same run speed (``ftdo bench --compile``
#: compares them); batched programs keep the default emitters,
#: which run them faster.
SINGLE_ROLLOUT_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

#: Up to this many steps a single rollout uses :data:`SINGLE_ROLLOUT_OPTIONS`
#: (beyond it, a run-time difference of a few per cent could outweigh the
#: compile time saved).
SINGLE_ROLLOUT_MAX_STEPS = 200_000


def _simulate_impl(plant, model, gains, q0, dq0, reference, disturbance, *,
                   controller, eps, dt, n_steps, save_every, q_bound, control=None):
    loop = make_loop(controller, eps, dt=dt, control=control)
    args = LoopArgs(plant, model, gains, reference, disturbance)
    r = rollout(loop.vector_field, loop.init(args, q0, dq0), args, dt=dt, n_steps=n_steps,
                recorder=trajectory_recorder(), save_every=save_every,
                bounded=lambda y: jnp.all(jnp.abs(y.q) <= q_bound), include_final=True,
                compact=True, tick=loop.tick)
    ys, outs = r.saved
    n_samples = n_steps // save_every
    t = jnp.arange(n_samples + 1, dtype=q0.dtype) * (dt * save_every)
    return Trajectory(t, ys.q, ys.dq, outs.q_ref, outs.tau, outs.omega, outs.omega_hat,
                      ys.ctrl, r.diverged, r.t_diverged)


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
             check_dt: bool = True, control: ControlConfig | None = None) -> Trajectory:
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
      check_dt: refuse a step too large for RK4 stability with these gains
        (the continuous loop only: a sampled loop's stability is what it shows).
      control: a :class:`~ftdo_jax.sampled.ControlConfig` with a ``period``:
        the controller runs at that tick, with its delay, encoder, velocity
        estimate and torque limit (:mod:`ftdo_jax.sampled`); ``ctrl_state`` is
        then its :class:`~ftdo_jax.sampled.SampledState` and ``tau`` the
        applied torque. None (default): the continuous loop.

    Returns:
      A :class:`Trajectory` in the dtype of ``q0`` (JAX's default float when
      ``q0`` is not an array).
    """
    ctrl = get_controller(controller)
    gains = ctrl.gains_type() if gains is None else gains
    if not isinstance(gains, ctrl.gains_type):
        raise ConfigError("gains", type(gains).__name__,
                          f"controller {ctrl.name!r} takes {ctrl.gains_type.__name__}")
    n_steps = check_settings(t_final, dt, save_every, eps)
    model = arm if model is None else model
    n = arm.n_joints
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    dtype = q0.dtype
    dq0 = jnp.zeros_like(q0) if dq0 is None else jnp.asarray(dq0, dtype=dtype)
    for name, v in (("q0", q0), ("dq0", dq0)):
        if v.shape != (n,):
            raise ConfigError(name, np.asarray(v).tolist() if is_concrete(v) else v.shape,
                              f"must have one value per joint ({n})")
    check_inputs(q0=q0, dq0=dq0, n=n, t_final=t_final, dt=dt, eps_value=eps,
                 save_every=save_every, gains=gains, dtype=dtype)
    if is_concrete(arm):
        validate_arm(arm)
    if is_concrete(model):
        validate_arm(model)
    if ctrl.validate is not None and is_concrete(gains):
        ctrl.validate(gains)
    if control is not None and not isinstance(control, ControlConfig):
        raise ConfigError("control", type(control).__name__, "must be a ControlConfig or None")
    sampled = control is not None and control.sampled
    if sampled:
        control.ticks(dt)  # the period is a whole number of plant steps
    else:
        control = None
    if isinstance(gains, Gains):
        validate_gains(gains, n)
        if check_dt and not sampled:
            check_stable_dt(gains, dt, eps)
    inputs = (arm, model, gains, q0, dq0, reference, disturbance)
    single = is_concrete(inputs) and n_steps <= SINGLE_ROLLOUT_MAX_STEPS
    traj = (_single_rollout_jit() if single else _simulate)(
        as_arrays(arm, dtype), as_arrays(model, dtype), as_arrays(gains, dtype), q0, dq0,
        as_arrays(as_reference(reference, n), dtype), as_arrays(as_disturbance(disturbance), dtype),
        controller=ctrl, eps=float(eps), dt=float(dt), n_steps=n_steps,
        save_every=save_every, q_bound=float(q_bound), control=control,
    )
    if is_concrete(traj.diverged) and bool(traj.diverged):
        warnings.warn(f"rollout diverged at t = {float(traj.t_diverged):.4g} s", RuntimeWarning,
                      stacklevel=2)
    return traj
