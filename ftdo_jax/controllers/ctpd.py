"""Computed-torque PD control, a sanity baseline (not in the paper).

    τ = M(q)(q̈_d − k_d ė − k_p e) + C(q, q̇) q̇ + G(q),   e = q − q_d.

With an exact model and no disturbance the error obeys ë + k_d ė + k_p e = 0.
"""

from __future__ import annotations

import jax.numpy as jnp

from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.arm import coriolis_matrix, gravity_vector, mass_matrix
from ftdo_jax.controllers.base import Controller
from ftdo_jax.reference import reference_derivatives


@pytree_dataclass
class PDGains:
    """Gains of the computed-torque PD baseline (critically damped default)."""

    kp: float = 100.0
    kd: float = 20.0


def _init(gains, q0, dq0):
    return ()


def _law(t, q, dq, cstate, gains, model, reference, eps):
    qd, vd, ad = reference_derivatives(reference, t)
    acc = ad - gains.kd * (dq - vd) - gains.kp * (q - qd)
    tau = mass_matrix(model, q) @ acc + coriolis_matrix(model, q, dq) @ dq + gravity_vector(model, q)
    return tau, (), jnp.zeros_like(dq)


CTPD = Controller("ctpd", PDGains, _init, _law, "computed-torque PD (sanity baseline)")
