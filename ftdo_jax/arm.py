"""The two-link arm of the paper's section 5: M, C, G and J, eqs. (42)–(45).

The dynamics of an n-link arm are eq. (8),

    M(q) q̈ + C(q, q̇) q̇ + G(q) = τ − Jᵀ(q) f(t).

``mass_matrix``, ``coriolis_matrix``, ``gravity_vector`` and ``jacobian`` are
generic functions (``functools.singledispatch`` on the arm's type), so other arm
models register their own implementation and every controller, observer and
study runs on them unchanged.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp

from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.errors import ConfigError
from ftdo_jax.tracing import concrete_array


@pytree_dataclass
class TwoLinkArm:
    """Physical parameters of the two-link arm (Table 1 and docs/paper-notes.md, "Where the paper is silent").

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

    def checked(self, name: str = "arm") -> "TwoLinkArm":
        """This arm, checked: every field a single number with a physical value
        (:func:`validate_arm`); traced fields are not checked."""
        for f in dataclasses.fields(self):
            a = concrete_array(getattr(self, f.name))
            if a is not None and a.ndim != 0:
                raise ConfigError(f"{name}.{f.name}", a.tolist(), "must be a single number")
        validate_arm(self)
        return self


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
    """End-effector Jacobian J(q) of the position the force acts on, shape (2, n)
    (the planar tip; a spatial arm's horizontal x, y)."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


@functools.singledispatch
def potential_energy(arm, q):
    """Potential energy V(q) [J]; G = ∇V."""
    raise TypeError(f"arm: unsupported arm type {type(arm).__name__}")


def kinetic_energy(arm, q, dq):
    """Kinetic energy T = ½ q̇ᵀ M(q) q̇ [J]."""
    return 0.5 * dq @ mass_matrix(arm, q) @ dq


# Entries of eqs. (42)–(45) as separate arrays; the registered functions below
# stack them into matrices.


def two_link_mass_entries(arm: TwoLinkArm, q):
    """(M11, M12, M22) of eq. (42); M21 = M12. ``q`` may be a (2,) array or a
    pair of equally shaped arrays (one per joint)."""
    c2 = jnp.cos(q[1])
    m12 = arm.m2 * (arm.r2**2 + arm.l1 * arm.r2 * c2) + arm.I2
    m11 = (
        arm.m1 * arm.r1**2
        + arm.m2 * (arm.l1**2 + arm.r2**2 + 2 * arm.l1 * arm.r2 * c2)
        + arm.I1
        + arm.I2
    )
    m22 = arm.m2 * arm.r2**2 + arm.I2 + 0 * c2
    return m11, m12, m22


def two_link_coriolis_entries(arm: TwoLinkArm, q, dq):
    """(C11, C12, C21, C22) of eq. (43), with h = m2 l1 r2 sin q2."""
    h = arm.m2 * arm.l1 * arm.r2 * jnp.sin(q[1])
    return -h * dq[1], -h * (dq[0] + dq[1]), h * dq[0], jnp.zeros_like(h)


def two_link_trig(q):
    """(sin q1, cos q1, sin(q1 + q2), cos(q1 + q2)), the last two by the angle-addition
    formulas from sin q2 and cos q2: four evaluations of sin and cos per state
    instead of six, since M and C need sin q2 and cos q2 anyway."""
    s1, c1, s2, c2 = jnp.sin(q[0]), jnp.cos(q[0]), jnp.sin(q[1]), jnp.cos(q[1])
    return s1, c1, s1 * c2 + c1 * s2, c1 * c2 - s1 * s2


def two_link_gravity_entries(arm: TwoLinkArm, q):
    """(G1, G2) of eq. (44), corrected (docs/paper-notes.md, erratum 1): the first term is
    (m1 r1 + m2 l1) g cos q1, not (m1 r2 + m2 l1) g cos q1."""
    _, c1, _, c12 = two_link_trig(q)
    g2 = arm.m2 * arm.r2 * arm.g * c12
    g1 = (arm.m1 * arm.r1 + arm.m2 * arm.l1) * arm.g * c1 + g2
    return g1, g2


def two_link_jacobian_entries(arm: TwoLinkArm, q):
    """(J11, J12, J21, J22) of eq. (45): Jacobian of the tip (l1 c1 + l2 c12, l1 s1 + l2 s12)."""
    s1, c1, s12, c12 = two_link_trig(q)
    return -(arm.l1 * s1 + arm.l2 * s12), -arm.l2 * s12, arm.l1 * c1 + arm.l2 * c12, arm.l2 * c12


def _matrix(a, b, c, d):
    return jnp.stack([jnp.stack([a, b]), jnp.stack([c, d])])


@mass_matrix.register
def _(arm: TwoLinkArm, q):
    """Eq. (42)."""
    m11, m12, m22 = two_link_mass_entries(arm, q)
    return _matrix(m11, m12, m12, m22)


@coriolis_matrix.register
def _(arm: TwoLinkArm, q, dq):
    """Eq. (43)."""
    return _matrix(*two_link_coriolis_entries(arm, q, dq))


@gravity_vector.register
def _(arm: TwoLinkArm, q):
    """Eq. (44), corrected (docs/paper-notes.md, erratum 1)."""
    return jnp.stack(two_link_gravity_entries(arm, q))


@jacobian.register
def _(arm: TwoLinkArm, q):
    """Eq. (45)."""
    return _matrix(*two_link_jacobian_entries(arm, q))


@potential_energy.register
def _(arm: TwoLinkArm, q):
    """V = g (m1 r1 sin q1 + m2 (l1 sin q1 + r2 sin(q1 + q2))) (docs/paper-notes.md, erratum 1)."""
    return arm.g * (
        arm.m1 * arm.r1 * jnp.sin(q[0])
        + arm.m2 * (arm.l1 * jnp.sin(q[0]) + arm.r2 * jnp.sin(q[0] + q[1]))
    )


@functools.singledispatch
def bias(arm, q, dq):
    """The bias C(q, q̇) q̇ + G(q), shape (n,): what eq. (8) needs of C and G.

    The default forms it from :func:`coriolis_matrix` and :func:`gravity_vector`;
    an arm type registers its own when it has a faster way (the spatial arm's
    recursive Newton–Euler pass, :mod:`ftdo_jax.spatial`).
    """
    return matvec(coriolis_matrix(arm, q, dq), dq) + gravity_vector(arm, q)


def has_own_bias(arm) -> bool:
    """Whether ``arm``'s type registers its own :func:`bias` (else C q̇ + G is formed
    from C and G, in the order the two-link and planar results were computed in)."""
    return bias.dispatch(type(arm)) is not bias.dispatch(object)


def forward_dynamics(arm, q, dq, tau, f_ext=None):
    """q̈ from eq. (8): M⁻¹ (τ − C q̇ − G − Jᵀ f)."""
    if has_own_bias(arm):
        rhs = tau - bias(arm, q, dq)
    else:
        rhs = tau - matvec(coriolis_matrix(arm, q, dq), dq) - gravity_vector(arm, q)
    if f_ext is not None:
        rhs = rhs - matvec(jnp.swapaxes(jacobian(arm, q), 0, 1), f_ext)
    return solve_small(mass_matrix(arm, q), rhs)


def inverse_dynamics(arm, q, dq, acc):
    """τ = M(q) q̈ + C(q, q̇) q̇ + G(q): the torque of eq. (8) (no force) for q̈ = ``acc``."""
    if has_own_bias(arm):
        return matvec(mass_matrix(arm, q), acc) + bias(arm, q, dq)
    return (matvec(mass_matrix(arm, q), acc) + matvec(coriolis_matrix(arm, q, dq), dq)
            + gravity_vector(arm, q))


def matvec(a, x):
    """a @ x for a small matrix, unrolled into elementwise products.

    Under ``vmap`` a batched ``@`` of 2×2 matrices is a separate small-dot
    kernel on the CPU; the unrolled sum fuses with the surrounding arithmetic.
    """
    if a.ndim < 2 or a.shape[1] > 8:
        return a @ x
    out = a[:, 0] * x[0]
    for j in range(1, a.shape[1]):
        out = out + a[:, j] * x[j]
    return out


#: Mass matrices up to this size are solved by the unrolled elimination of :func:`solve_small`.
UNROLLED_SOLVE_MAX = 8


def solve_small(m, b):
    """m⁻¹ b for a small symmetric positive-definite m (a mass matrix).

    2×2: Cramer's rule. Up to :data:`UNROLLED_SOLVE_MAX`: Gaussian elimination
    without pivoting (sound for SPD matrices), unrolled into elementwise
    arithmetic on the entries, so that batched (``vmap`` or struct-of-arrays,
    :mod:`ftdo_jax.soa`) evaluation needs no batched LAPACK call. Larger:
    ``jnp.linalg.solve``.
    """
    n = m.shape[0]
    if m.shape[:2] == (2, 2):
        det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
        x0 = (m[1, 1] * b[0] - m[0, 1] * b[1]) / det
        x1 = (m[0, 0] * b[1] - m[1, 0] * b[0]) / det
        return jnp.stack([x0, x1])
    if n > UNROLLED_SOLVE_MAX or m.shape[:2] != (n, n):
        return jnp.linalg.solve(m, b)
    a = [[m[i, j] for j in range(n)] for i in range(n)]
    r = [b[i] for i in range(n)]
    for k in range(n):  # forward elimination
        inv = 1.0 / a[k][k]
        for i in range(k + 1, n):
            f = a[i][k] * inv
            for j in range(k + 1, n):
                a[i][j] = a[i][j] - f * a[k][j]
            r[i] = r[i] - f * r[k]
    x = [None] * n
    for i in reversed(range(n)):  # back substitution
        acc = r[i]
        for j in range(i + 1, n):
            acc = acc - a[i][j] * x[j]
        x[i] = acc / a[i][i]
    return jnp.stack(x)


@functools.singledispatch
def validate_arm(arm) -> None:
    """Raise ConfigError for non-physical parameters (concrete values only).

    The default checks that every field is finite and > 0 (g >= 0); arm types
    whose fields are not all positive register their own check."""
    import numpy as np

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


def check_arm(a, name: str = "arm"):
    """``a``, checked as an arm: an arm type checks itself through its
    ``checked(name)`` method (:meth:`TwoLinkArm.checked`,
    :meth:`ftdo_jax.planar.PlanarArm.checked`); any other object needs at least
    ``n_joints``."""
    checked = getattr(a, "checked", None)
    if callable(checked):
        return checked(name)
    if not hasattr(a, "n_joints"):
        raise ConfigError(name, type(a).__name__, "must be an arm (TwoLinkArm, PlanarArm or SpatialArm)")
    return a
