"""The controller interface.

A controller is a pair of pure functions, like an optax transformation:

    init(gains, q0, dq0) -> cstate
    law(t, q, dq, cstate, gains, model, reference, eps)
        -> (tau, dcstate, omega_hat)
    accel(...) -> (a, dcstate, omega_hat)     (optional: computed-torque laws)

``cstate`` is the controller's own continuous state (an observer's Γ, an
adaptive law's weights; ``()`` when it has none); ``dcstate`` is its time
derivative, integrated with the plant. ``omega_hat`` is the controller's
estimate of the lumped uncertainty ω (zeros when it has none). ``model`` is the
arm the controller believes in (the plant itself unless a study adds model
error).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple


class Controller(NamedTuple):
    """A controller: its name, its gains type and its two pure functions."""

    name: str
    gains_type: type
    init: Callable[..., Any]
    law: Callable[..., tuple]
    description: str = ""
    #: optional ``validate(gains) -> gains`` raising ConfigError (concrete values only);
    #: controllers taking :class:`~ftdo_jax.gains.Gains` are checked by ``validate_gains``.
    validate: Callable[..., Any] | None = None
    #: optional, for computed-torque laws τ = M(q)·a + C(q, q̇)q̇ + G(q) of the model:
    #: ``accel(t, q, dq, cstate, gains, model, reference, eps) -> (a, dcstate, omega_hat)``.
    #: When the model is the plant, the closed loop then uses q̈ = a + ω exactly
    #: (eq. (8) with the law substituted) instead of solving M q̈ = τ − C q̇ − G.
    accel: Callable[..., tuple] | None = None
