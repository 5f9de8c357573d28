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

from ftdo_jax.arm import forward_dynamics


class LoopState(NamedTuple):
    """Simulation state: q, q̇ (shape (n,)) and the controller's state."""

    q: Any
    dq: Any
    ctrl: Any


class LoopArgs(NamedTuple):
    """Everything the vector field reads that is not state."""

    plant: Any
    model: Any
    gains: Any
    reference: Any
    disturbance: Any


class LoopOutputs(NamedTuple):
    """Signals recorded at each sample (shape (n,) each)."""

    q_ref: Any
    tau: Any
    omega: Any
    omega_hat: Any


def make_vector_field(controller, eps: float):
    """The closed loop ``f(t, y: LoopState, args: LoopArgs) -> (dy, LoopOutputs)``."""

    def f(t, y, args):
        tau, dctrl, omega_hat = controller.law(
            t, y.q, y.dq, y.ctrl, args.gains, args.model, args.reference, eps
        )
        force = args.disturbance(t)
        ddq = forward_dynamics(args.plant, y.q, y.dq, tau, force)
        omega = ddq - forward_dynamics(args.model, y.q, y.dq, tau)
        out = LoopOutputs(args.reference(t), tau, omega, omega_hat)
        return LoopState(y.dq, ddq, dctrl), out

    return f
