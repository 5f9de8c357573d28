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

import dataclasses
from typing import Any, Callable, NamedTuple

import numpy as np

from ftdo_jax import validate
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains, validate_gains
from ftdo_jax.tracing import concrete_array, is_concrete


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
    #: optional, for controllers whose state is an observer driven by the torque:
    #: ``torque_feedback(dcstate, model, q, dtau) -> dcstate``, the state's rate when
    #: the torque applied differs from the law's by ``dtau`` (a limit, a delay:
    #: :mod:`ftdo_jax.sampled`'s anti-windup).
    torque_feedback: Callable[..., Any] | None = None

    def gains_for(self, gains, n: int):
        """This controller's gains on ``n`` joints (None: its defaults, put on n
        joints by their ``for_joints``), checked against the controller and the
        joint count (traced gains are not checked)."""
        if gains is None:
            gains = self.gains_type()
            if n != 2 and hasattr(gains, "for_joints"):
                gains = gains.for_joints(n)
        if not isinstance(gains, self.gains_type):
            raise ConfigError("gains", type(gains).__name__,
                              f"controller {self.name!r} takes {self.gains_type.__name__}")
        if isinstance(gains, Gains):
            validate_gains(gains, n)
        elif is_concrete(gains):
            default = self.gains_type()
            for f in dataclasses.fields(gains) if dataclasses.is_dataclass(gains) else ():
                v = getattr(gains, f.name)
                d = getattr(default, f.name)
                if not validate.is_number(d) and concrete_array(d) is None:
                    continue  # a setting (a string, a flag), checked by the controller
                a = concrete_array(v)
                if a is None or isinstance(v, (bool, str)):
                    if isinstance(v, (bool, str)) or not callable(v):
                        raise ConfigError(f"gains.{f.name}", v,
                                          "must be a number or a list of numbers")
                    continue
                if not np.all(np.isfinite(a)):
                    raise ConfigError(f"gains.{f.name}", a.tolist(), "must be finite (no NaN or inf)")
                if a.ndim > 1 or (a.ndim == 1 and a.shape != (n,)):
                    raise ConfigError(f"gains.{f.name}", a.tolist(),
                                      f"must be a scalar or have one value per joint ({n})")
            if self.validate is not None:
                self.validate(gains)
        return gains
