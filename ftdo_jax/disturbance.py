"""External forces f(t) and the lumped uncertainty ω of eq. (10).

A disturbance is a callable ``t -> f`` returning the planar force at the
end effector, shape (2,). It enters eq. (8) as −Jᵀ f, so in eq. (10)

    ω = −M⁻¹(q) Jᵀ(q) f(t).

All forces are pure functions of t (pytree dataclasses whose fields are
leaves, so a study can vmap over them).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ftdo_jax import validate
from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.arm import jacobian, mass_matrix
from ftdo_jax.errors import ConfigError
from ftdo_jax.tracing import concrete_array, is_concrete


@pytree_dataclass
class SinusoidForce:
    """f_i(t) = amplitude_i · sin(frequency_i · t + phase_i).

    The default is the paper's f(t) = [0.2 sin t, 0.2 cos t] (section 5).
    """

    amplitude: tuple = (0.2, 0.2)
    frequency: tuple = (1.0, 1.0)
    phase: tuple = (0.0, jnp.pi / 2)

    def __call__(self, t):
        a, w, p = (jnp.asarray(x) for x in (self.amplitude, self.frequency, self.phase))
        return a * jnp.sin(w * t + p)


@pytree_dataclass
class ConstantForce:
    """f(t) = value, constant."""

    value: tuple = (0.2, 0.2)

    def __call__(self, t):
        return jnp.asarray(self.value) + 0 * t


@pytree_dataclass
class MultiSineForce:
    """f_i(t) = Σ_k amplitude[k, i] · sin(frequency[k, i] · t + phase[k, i]).

    Arrays have shape (K, 2): K components per force axis.
    """

    amplitude: tuple = ((0.1, 0.1), (0.05, 0.05))
    frequency: tuple = ((1.0, 1.3), (3.1, 2.7))
    phase: tuple = ((0.0, 0.5), (1.0, 2.0))

    def __call__(self, t):
        a, w, p = (jnp.asarray(x) for x in (self.amplitude, self.frequency, self.phase))
        return jnp.sum(a * jnp.sin(w * t + p), axis=0)


@pytree_dataclass
class NoForce:
    """f(t) = 0."""

    def __call__(self, t):
        return jnp.zeros(2) + 0 * t


def as_disturbance(dist):
    """A pytree callable for ``dist`` (None → the paper's force)."""
    if dist is None:
        return SinusoidForce()
    if not callable(dist):
        from ftdo_jax.errors import ConfigError

        raise ConfigError("disturbance", dist, "must be a callable t -> f(t) of shape (2,)")
    if jax.tree_util.tree_leaves(dist) or isinstance(dist, (jax.tree_util.Partial, NoForce)):
        return dist
    return jax.tree_util.Partial(dist)


def lumped_uncertainty(arm, q, force):
    """ω = −M⁻¹ Jᵀ f, eq. (10)."""
    return -jnp.linalg.solve(mass_matrix(arm, q), jacobian(arm, q).T @ force)


def check_disturbance(dist, name: str = "disturbance"):
    """A planar end-effector force, checked: the fields of the forces here have
    2 axes (a multisine: K x 2; traced fields are not checked); any other
    force must be a callable ``t -> f(t)`` of shape (2,). None passes (the
    default force)."""
    if dist is None:
        return dist
    shapes = {SinusoidForce: [(), (2,)], ConstantForce: [(), (2,)],
              MultiSineForce: [(None, 2)]}.get(type(dist))
    if shapes is not None:
        for f in dataclasses.fields(dist):
            v = getattr(dist, f.name)
            a = concrete_array(v)
            if a is not None or is_concrete(v):
                validate.numbers(f"{name}.{f.name}", a.tolist() if a is not None else v,
                                 shapes=shapes,
                                 what="a number or 2 finite numbers (the force's x and y)"
                                 if type(dist) is not MultiSineForce
                                 else "a K x 2 table of finite numbers")
        return dist
    if not callable(dist):
        raise ConfigError(name, dist, "must be a callable t -> f(t) of shape (2,)")
    return dist
