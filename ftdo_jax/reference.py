"""Desired trajectories q_d(t) and their derivatives by autodiff.

A reference is any function ``t -> q_d`` of shape (n,). Pytree references
(``SinusoidReference``) can be batched over their parameters; plain Python
functions are accepted and wrapped by ``as_reference``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from ftdo_jax import validate
from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.errors import ConfigError
from ftdo_jax.tracing import concrete_array, is_concrete


@pytree_dataclass
class SinusoidReference:
    """q_d(t) = offset + amplitude · sin(frequency · t + phase), per joint.

    The default is docs/paper-notes.md's q_d(t) = [sin t, cos t] rad (not stated in the
    paper).
    """

    amplitude: tuple = (1.0, 1.0)
    frequency: tuple = (1.0, 1.0)
    phase: tuple = (0.0, jnp.pi / 2)
    offset: tuple = (0.0, 0.0)

    def __call__(self, t):
        a, w, p, o = (jnp.asarray(x) for x in (self.amplitude, self.frequency, self.phase, self.offset))
        return o + a * jnp.sin(w * t + p)

    def for_joints(self, n_joints: int) -> "SinusoidReference":
        """This reference on ``n_joints`` joints, by the rule of the gains
        (:func:`ftdo_jax.gains.per_joint`): joint j takes entry min(j, L − 1)
        of each field of length L, so the default becomes
        [sin t, cos t, cos t, …] (every joint beyond the second follows q_d2).
        """
        import dataclasses

        from ftdo_jax.gains import per_joint

        return dataclasses.replace(self, **{
            f: per_joint(getattr(self, f), n_joints)
            for f in ("amplitude", "frequency", "phase", "offset")
        })


@functools.singledispatch
def default_reference(arm):
    """The reference a command runs on ``arm`` when none is configured; None: the
    paper's, put on the arm's joints (:meth:`SinusoidReference.for_joints`). Arm
    types with a home pose register their own (:func:`ftdo_jax.spatial.spatial_reference`)."""
    return None


def as_reference(ref, n_joints: int | None = None):
    """A pytree callable for ``ref`` (None → the default reference, on
    ``n_joints`` joints by :meth:`SinusoidReference.for_joints` when given)."""
    if ref is None:
        ref = SinusoidReference()
        return ref if n_joints in (None, 2) else ref.for_joints(n_joints)
    if not callable(ref):
        from ftdo_jax.errors import ConfigError

        raise ConfigError("reference", ref, "must be a callable t -> q_d(t)")
    if jax.tree_util.tree_leaves(ref) or isinstance(ref, jax.tree_util.Partial):
        return ref
    return jax.tree_util.Partial(ref)


def reference_derivatives(ref, t):
    """(q_d, q̇_d, q̈_d) at time t, derivatives by forward-mode autodiff."""
    t = jnp.asarray(t)

    def qd_and_vel(s):
        return jax.jvp(ref, (s,), (jnp.ones_like(s),))

    (qd, vd), (_, ad) = jax.jvp(qd_and_vel, (t,), (jnp.ones_like(t),))
    return qd, vd, ad


def check_reference(ref, n: int, name: str = "reference"):
    """A reference on ``n`` joints, checked (None: the default, put on ``n`` joints).

    A :class:`SinusoidReference` holds numbers, one or one per joint, in every
    field (traced fields are not checked); any other reference must be a
    callable ``t -> q_d(t)``.
    """
    if ref is None:
        r = SinusoidReference()
        return r if n == 2 else r.for_joints(n)
    if isinstance(ref, SinusoidReference):
        for f in dataclasses.fields(ref):
            v = getattr(ref, f.name)
            a = concrete_array(v)
            if a is None and is_concrete(v):
                raise ConfigError(f"{name}.{f.name}", v, "must be numbers")
            if a is not None:
                validate.numbers(f"{name}.{f.name}", a.tolist(), shapes=[(), (n,)],
                                 what=f"a number or one finite number per joint ({n})")
        return ref
    if not callable(ref):
        raise ConfigError(name, ref, "must be a callable t -> q_d(t)")
    return ref
