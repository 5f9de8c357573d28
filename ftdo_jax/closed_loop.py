"""Plant + controller (+ observer) as one vector field f(t, y, args).

The plant is eq. (8) with the true arm; the controller sees ``model`` (equal to
the plant unless a study adds model error). The recorded ω is the lumped
uncertainty of eq. (10) relative to the controller's model,

    ω = q̈ − M_c⁻¹(τ − C_c q̇ − G_c),

which is −M⁻¹Jᵀf when model = plant, and includes the model error otherwise
(what the observer has to estimate).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from ftdo_jax.arm import (
    forward_dynamics,
    inverse_dynamics,
    jacobian,
    mass_matrix,
    matvec,
    solve_small,
)
from ftdo_jax.integrate import time_inputs


class LoopState(NamedTuple):
    """Simulation state: q, q̇ (shape (n,)) and the controller's state."""

    q: Any
    dq: Any
    ctrl: Any


class LoopArgs(NamedTuple):
    """Everything the vector field reads that is not state.

    ``control`` holds a sampled controller's per-sample numbers
    (:class:`ftdo_jax.sampled.TickParams`, a study's ``sampling`` family);
    None: those of the loop's :class:`~ftdo_jax.sampled.ControlConfig`.
    """

    plant: Any
    model: Any
    gains: Any
    reference: Any
    disturbance: Any
    control: Any = None


class LoopOutputs(NamedTuple):
    """Signals recorded at each sample (shape (n,) each)."""

    q_ref: Any
    tau: Any
    omega: Any
    omega_hat: Any


def external_force(t, args):
    """f(t) of eq. (8), ``args.disturbance(t)``: the input of the loop that
    depends on time alone (:func:`ftdo_jax.integrate.time_inputs`, so that the
    rollout evaluates it twice per RK4 step: at t + dt/2 and t + dt)."""
    return args.disturbance(t)


def make_vector_field(controller, eps: float, *, model_is_plant: bool = False):
    """The closed loop ``f(t, y: LoopState, args: LoopArgs) -> (dy, LoopOutputs)``.

    Args:
      controller: a :class:`~ftdo_jax.controllers.Controller`.
      eps: signed-power regularisation (static).
      model_is_plant: static promise that the controller's model is the plant
        (no model error); ``args.model`` is then not read. The controller is
        handed ``args.plant``, so XLA computes M, C, G once for both, and
        eq. (8) is split as q̈ = M⁻¹(τ − C q̇ − G) + ω with ω = −M⁻¹Jᵀf
        (eq. 10), which saves one solve. For a computed-torque controller
        (``controller.accel``: τ = M a + C q̇ + G) the first term is a itself,
        so q̈ = a + ω and τ is computed only where it is recorded. Equal to
        the full form to rounding (tests/test_batch.py). With model error it
        must stay False; a computed-torque controller then still saves the
        second solve, since M_c⁻¹(τ − C_c q̇ − G_c) = a and ω = q̈ − a.
    """

    @time_inputs(external_force)
    def f(t, y, args, force):
        model = args.plant if model_is_plant else args.model
        if controller.accel is not None:
            acc, dctrl, omega_hat = controller.accel(
                t, y.q, y.dq, y.ctrl, args.gains, model, args.reference, eps)
            tau = inverse_dynamics(model, y.q, y.dq, acc)
            if model_is_plant:
                jf = matvec(jnp.swapaxes(jacobian(args.plant, y.q), 0, 1), force)
                omega = -solve_small(mass_matrix(args.plant, y.q), jf)
                ddq = acc + omega
            else:
                # τ = M_c a + C_c q̇ + G_c, so M_c⁻¹(τ − C_c q̇ − G_c) = a exactly: ω = q̈ − a
                ddq = forward_dynamics(args.plant, y.q, y.dq, tau, force)
                omega = ddq - acc
            out = LoopOutputs(args.reference(t), tau, omega, omega_hat)
            return LoopState(y.dq, ddq, dctrl), out
        tau, dctrl, omega_hat = controller.law(
            t, y.q, y.dq, y.ctrl, args.gains, model, args.reference, eps
        )
        if model_is_plant:
            jf = matvec(jnp.swapaxes(jacobian(args.plant, y.q), 0, 1), force)
            omega = -solve_small(mass_matrix(args.plant, y.q), jf)
            ddq = forward_dynamics(args.plant, y.q, y.dq, tau) + omega
        else:
            ddq = forward_dynamics(args.plant, y.q, y.dq, tau, force)
            omega = ddq - forward_dynamics(args.model, y.q, y.dq, tau)
        out = LoopOutputs(args.reference(t), tau, omega, omega_hat)
        return LoopState(y.dq, ddq, dctrl), out

    return f
