"""The two-link arm of the paper's section 5: M, C, G and J, eqs. (42)–(45).

The dynamics of an n-link arm are eq. (8),

    M(q) q̈ + C(q, q̇) q̇ + G(q) = τ − Jᵀ(q) f(t).

``mass_matrix``, ``coriolis_matrix``, ``gravity_vector`` and ``jacobian`` are
generic functions (``functools.singledispatch`` on the arm's type), so other arm
models register their own implementation and every controller, observer and
study runs on them unchanged.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from ftdo_jax._pytree import pytree_dataclass


@pytree_dataclass
class TwoLinkArm:
    """Physical parameters of the two-link arm (Table 1 and NOTES.md "Gaps").

    Every field is a differentiable leaf (a float or a batched array).

    Attributes:
      m1, m2: link masses [kg].
      l1, l2: link lengths [m].
      I1, I2: link inertias about their centres of mass [kg m²].
      r1, r2: distance from joint i−1 to the centre of mass of link i [m]
        (not in Table 1; r_i = l_i / 2, which makes I_i = m_i r_i² exactly).
      g: gravity [m/s²].
    """

    m1: float = 2.00
    m2: float = 0.85
    l1: float = 0.35
    l2: float = 0.31
    I1: float = 0.06125
    I2: float = 0.02042125
    r1: float = 0.175
    r2: float = 0.155
    g: float = 9.81

    @property
    def n_joints(self) -> int:
        return 2


@functools.singledispatch
def mass_matrix(arm, q):
    """Inertia matrix M(q), shape (n, n)."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


@functools.singledispatch
def coriolis_matrix(arm, q, dq):
    """Coriolis–centripetal matrix C(q, q̇), shape (n, n)."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


@functools.singledispatch
def gravity_vector(arm, q):
    """Gravity vector G(q), shape (n,)."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


@functools.singledispatch
def jacobian(arm, q):
    """End-effector Jacobian J(q) of the planar tip position, shape (2, n)."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


@functools.singledispatch
def potential_energy(arm, q):
    """Potential energy V(q) [J]; G = ∇V."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


def kinetic_energy(arm, q, dq):
    """Kinetic energy T = ½ q̇ᵀ M(q) q̇ [J]."""
    return 0.5 * dq @ mass_matrix(arm, q) @ dq


@mass_matrix.register
def _(arm: TwoLinkArm, q):
    """Eq. (42)."""
    c2 = jnp.cos(q[1])
    m12 = arm.m2 * (arm.r2**2 + arm.l1 * arm.r2 * c2) + arm.I2
    m11 = (
        arm.m1 * arm.r1**2
        + arm.m2 * (arm.l1**2 + arm.r2**2 + 2 * arm.l1 * arm.r2 * c2)
        + arm.I1
        + arm.I2
    )
    m22 = arm.m2 * arm.r2**2 + arm.I2 + 0 * c2
    return jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])


@coriolis_matrix.register
def _(arm: TwoLinkArm, q, dq):
    """Eq. (43)."""
    h = arm.m2 * arm.l1 * arm.r2 * jnp.sin(q[1])
    row1 = jnp.stack([-h * dq[1], -h * (dq[0] + dq[1])])
    row2 = jnp.stack([h * dq[0], jnp.zeros_like(h)])
    return jnp.stack([row1, row2])


@gravity_vector.register
def _(arm: TwoLinkArm, q):
    """Eq. (44), corrected (NOTES.md erratum 1): the first term is
    (m1 r1 + m2 l1) g cos q1, not (m1 r2 + m2 l1) g cos q1."""
    c1 = jnp.cos(q[0])
    c12 = jnp.cos(q[0] + q[1])
    g2 = arm.m2 * arm.r2 * arm.g * c12
    g1 = (arm.m1 * arm.r1 + arm.m2 * arm.l1) * arm.g * c1 + g2
    return jnp.stack([g1, g2])


@jacobian.register
def _(arm: TwoLinkArm, q):
    """Eq. (45): Jacobian of the tip (l1 c1 + l2 c12, l1 s1 + l2 s12)."""
    s1, c1 = jnp.sin(q[0]), jnp.cos(q[0])
    s12, c12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
    row1 = jnp.stack([-(arm.l1 * s1 + arm.l2 * s12), -arm.l2 * s12])
    row2 = jnp.stack([arm.l1 * c1 + arm.l2 * c12, arm.l2 * c12])
    return jnp.stack([row1, row2])


@potential_energy.register
def _(arm: TwoLinkArm, q):
    """V = g (m1 r1 sin q1 + m2 (l1 sin q1 + r2 sin(q1 + q2))) (NOTES.md erratum 1)."""
    return arm.g * (
        arm.m1 * arm.r1 * jnp.sin(q[0])
        + arm.m2 * (arm.l1 * jnp.sin(q[0]) + arm.r2 * jnp.sin(q[0] + q[1]))
    )


def forward_dynamics(arm, q, dq, tau, f_ext=None):
    """q̈ from eq. (8): M⁻¹ (τ − C q̇ − G − Jᵀ f)."""
    rhs = tau - coriolis_matrix(arm, q, dq) @ dq - gravity_vector(arm, q)
    if f_ext is not None:
        rhs = rhs - jacobian(arm, q).T @ f_ext
    return jnp.linalg.solve(mass_matrix(arm, q), rhs)


def validate_arm(arm) -> None:
    """Raise ConfigError for non-physical parameters (concrete values only)."""
    import dataclasses

    import numpy as np

    from ftdo_jax.errors import ConfigError

    for f in dataclasses.fields(arm):
        v = getattr(arm, f.name)
        try:
            a = np.asarray(v, dtype=float)
        except Exception:  # traced: cannot check
            continue
        if f.name == "g":
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ConfigError("arm.g", v, "must be a finite number >= 0")
        elif not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ConfigError(f"arm.{f.name}", v, "must be a finite number > 0")
