"""A planar serial chain of n revolute joints, its dynamics from the Lagrangian.

The paper designs its controller and observer for an n-link arm (section 2.2,
eq. 8) and tests them on two links. :class:`PlanarArm` describes any number of
links in a vertical plane by per-link arrays, and its M, C, G and J follow from
the kinetic and potential energy:

    T(q, q̇) = Σ_i ½ m_i |ṗ_ci|² + ½ I_i θ̇_i²,   V(q) = g Σ_i m_i y_ci,
    M(q) = ∂²T/∂q̇²,
    C_ij(q, q̇) = Σ_k ½ (∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_k   (Christoffel),
    G(q) = ∇V(q),
    J(q) = ∂p_tip/∂q, shape (2, n),

where θ_i = q_1 + … + q_i is the absolute angle of link i (measured from the
horizontal, as in eqs. 42–45), p_ci = p_{i−1} + r_i (cos θ_i, sin θ_i) its centre
of mass and p_i = p_{i−1} + l_i (cos θ_i, sin θ_i) its far joint (p_0 = 0, the
tip is p_n). For n = 2 these are eqs. (42)–(45) with erratum 1 of docs/paper-notes.md.

G and J are taken by automatic differentiation of V and p_tip. M and C are
written in closed form (:func:`chain_inertia`): in the absolute angles θ = S q
(S the lower-triangular matrix of ones), T = ½ θ̇ᵀ H(θ) θ̇ with
H_ab = W_ab cos(θ_a − θ_b) + δ_ab I_a and constant weights W = cᵀ diag(m) c,
c_ka = l_a (a < k), r_k (a = k), 0 (a > k); the Christoffel symbols of H give
C^θ_ab = W_ab sin(θ_a − θ_b) θ̇_b, and since θ = S q is linear,
M = Sᵀ H S and C = Sᵀ C^θ S, formed as suffix sums (:func:`ones_congruence`).
The tests check both against the energies by automatic differentiation.

The generic functions of :mod:`ftdo_jax.arm` (``mass_matrix``,
``coriolis_matrix``, ``gravity_vector``, ``jacobian``, ``potential_energy``)
are registered for ``PlanarArm``, so every controller, observer, study and the
tuner run on it unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax import validate
from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.arm import (
    TwoLinkArm,
    coriolis_matrix,
    forward_dynamics,
    gravity_vector,
    jacobian,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import rollout, trajectory_recorder
from ftdo_jax.tracing import concrete_array

#: Per-link fields of a PlanarArm (arrays of length n).
LINK_FIELDS = ("mass", "length", "com", "inertia")


def _link_numbers(v):
    """``v`` as a tuple of floats when it is a concrete (n,) list of numbers
    (a tuple, a list or an array, not traced), else None."""
    if not isinstance(v, (tuple, list, np.ndarray, jax.Array)) or isinstance(v, jax.core.Tracer):
        return None
    a = concrete_array(v)
    if a is None or a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
        return None  # (None, None) reads as NaN: a tree of specs, not numbers
    return tuple(float(x) for x in a)

#: The wrist link added beyond the paper's two links by :func:`default_planar_arm`:
#: mass [kg], length [m]; its centre of mass is at mid-length and its inertia
#: follows Table 1's convention I = m (l/2)² (docs/paper-notes.md, "Where the paper is silent").
WRIST_LINK = (0.30, 0.10)


@pytree_dataclass
class PlanarArm:
    """Physical parameters of a planar n-link serial arm (a frozen pytree).

    Every field is a differentiable leaf; the number of joints is the length
    of the per-link arrays (static under ``jit`` and ``vmap``).

    Attributes:
      mass: (n,) link masses [kg].
      length: (n,) link lengths, joint i to joint i+1 [m].
      com: (n,) distance from joint i to the centre of mass of link i [m];
        default length / 2 (mid-length).
      inertia: (n,) link inertias about their centres of mass [kg m²];
        default mass · com², Table 1's convention (:data:`WRIST_LINK`).
      g: gravity [m/s²], acting along −y.

    The defaults of ``com`` and ``inertia`` are filled in when the arm is
    built from per-link numbers (``PlanarArm(mass=..., length=...)``), as
    :func:`planar_arm_from_table` fills them for an ``[arm]`` table.

    Example:
      >>> arm = PlanarArm.from_two_link(TwoLinkArm())
      >>> arm.n_joints
      2
      >>> tuple(round(i, 8) for i in PlanarArm(mass=(2.0, 0.85), length=(0.35, 0.31)).inertia)
      (0.06125, 0.02042125)
    """

    mass: tuple
    length: tuple
    com: tuple | None = None
    inertia: tuple | None = None
    g: float = 9.81

    def __post_init__(self):
        # only for per-link numbers: pytree operations rebuild the arm from other
        # leaves (tracers, in_axes specs), which must pass through unchanged
        if self.com is None and _link_numbers(self.length) is not None:
            object.__setattr__(self, "com", tuple(x / 2 for x in _link_numbers(self.length)))
        m, r = _link_numbers(self.mass), _link_numbers(self.com)
        if self.inertia is None and m is not None and r is not None and len(m) == len(r):
            object.__setattr__(self, "inertia", tuple(a * b**2 for a, b in zip(m, r, strict=True)))

    @property
    def n_joints(self) -> int:
        return int(np.shape(self.mass)[-1])

    def checked(self, name: str = "arm") -> "PlanarArm":
        """This arm, checked: at most :data:`~ftdo_jax.validate.MAX_JOINTS`
        joints, numbers in every field, physical values
        (:func:`validate_planar_arm`); traced fields are not checked."""
        n = self.n_joints
        if n > validate.MAX_JOINTS:
            raise ConfigError(name, f"planar:{n}", f"{n} joints: the Christoffel symbols alone "
                              f"take {8.0 * n**3 / 2**30:.3g} GiB per sample-step (n^3 values); "
                              f"allowed: at most {validate.MAX_JOINTS} joints")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            a = concrete_array(v)
            if a is not None and validate.flatten(a.tolist()) is None:
                raise ConfigError(f"{name}.{f.name}", v, "must be numbers")
        return validate_planar_arm(self)

    @classmethod
    def from_two_link(cls, arm: TwoLinkArm) -> "PlanarArm":
        """The planar chain with the parameters of a :class:`TwoLinkArm`."""
        return cls(
            mass=(arm.m1, arm.m2), length=(arm.l1, arm.l2), com=(arm.r1, arm.r2),
            inertia=(arm.I1, arm.I2), g=arm.g,
        )


def default_planar_arm(n: int) -> PlanarArm:
    """The paper's two links (Table 1) followed by n − 2 wrist links.

    n = 1 is the paper's first link alone; n = 2 equals ``TwoLinkArm()``;
    each link beyond the second is :data:`WRIST_LINK` (0.30 kg, 0.10 m,
    centre of mass at mid-length, I = m (l/2)²).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError("arm", f"planar:{n}", "the number of joints must be an integer >= 1")
    two = TwoLinkArm()
    links = [(two.m1, two.l1, two.r1, two.I1), (two.m2, two.l2, two.r2, two.I2)]
    m_w, l_w = WRIST_LINK
    links += [(m_w, l_w, l_w / 2, m_w * (l_w / 2) ** 2)] * max(n - 2, 0)
    mass, length, com, inertia = (tuple(float(x[k]) for x in links[:n]) for k in range(4))
    return PlanarArm(mass=mass, length=length, com=com, inertia=inertia, g=two.g)


# --------------------------------------------------------------------------- kinematics


def link_angles(q):
    """Absolute link angles θ_i = q_1 + … + q_i, shape (n,)."""
    return jnp.cumsum(q)


def joint_positions(arm: PlanarArm, q):
    """Positions of the base, every joint and the tip, shape (n+1, 2); row 0 is the base."""
    th = link_angles(q)
    steps = jnp.asarray(arm.length)[:, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)
    base = jnp.zeros((1, 2), dtype=steps.dtype)
    return jnp.concatenate([base, jnp.cumsum(steps, axis=0)], axis=0)


def com_positions(arm: PlanarArm, q):
    """Centres of mass p_ci = p_{i−1} + r_i (cos θ_i, sin θ_i), shape (n, 2)."""
    th = link_angles(q)
    u = jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)
    return joint_positions(arm, q)[:-1] + jnp.asarray(arm.com)[:, None] * u


def end_effector(arm: PlanarArm, q):
    """Tip position p_n, shape (2,)."""
    return joint_positions(arm, q)[-1]


# --------------------------------------------------------------------------- energies


def link_kinetic_energy(arm: PlanarArm, q, dq):
    """T = Σ_i ½ m_i |ṗ_ci|² + ½ I_i θ̇_i², from the links' motion (not from M)."""
    _, v = jax.jvp(lambda x: com_positions(arm, x), (q,), (dq,))
    w = link_angles(dq)
    return 0.5 * jnp.sum(jnp.asarray(arm.mass) * jnp.sum(v**2, axis=-1)) + 0.5 * jnp.sum(
        jnp.asarray(arm.inertia) * w**2
    )


@potential_energy.register
def _(arm: PlanarArm, q):
    """V = g Σ_i m_i y_ci [J] (zero with every link horizontal)."""
    return arm.g * jnp.sum(jnp.asarray(arm.mass) * com_positions(arm, q)[:, 1])


# --------------------------------------------------------------------------- dynamics


def chain_inertia(arm: PlanarArm, q):
    """``(W, cos, sin)`` of the closed-form M and C (module docstring).

    W: (n, n) the links' constant inertia weights W_ab = Σ_k m_k c_ka c_kb,
    for a ≤ b  l_a (m_b r_b + l_b Σ_{k>b} m_k) (a < b) and
    m_a r_a² + l_a² Σ_{k>a} m_k (a = b);
    cos, sin: (n, n) cos(θ_a − θ_b) and sin(θ_a − θ_b), from the n cosines
    and sines of the link angles. All three are formed once per pair a < b
    (W and cos symmetric, sin antisymmetric, cos 1 and sin 0 on the diagonal),
    so a batch (:mod:`ftdo_jax.soa`) computes each entry once. M and C are then
    Sᵀ(·)S of matrices built from them, S the lower-triangular ones (θ = S q;
    :func:`ones_congruence`).
    """
    n = jnp.shape(q)[-1]
    m, length, r = (jnp.asarray(x) for x in (arm.mass, arm.length, arm.com))
    th = link_angles(q)
    ct, st = jnp.cos(th), jnp.sin(th)
    tail = [None] * n  # Σ_{k>a} m_k
    tail[n - 1] = jnp.zeros_like(m[n - 1])
    for a in range(n - 2, -1, -1):
        tail[a] = tail[a + 1] + m[a + 1]
    w = [[None] * n for _ in range(n)]
    cos_d = [[None] * n for _ in range(n)]
    sin_d = [[None] * n for _ in range(n)]
    for a in range(n):
        w[a][a] = m[a] * r[a] ** 2 + length[a] ** 2 * tail[a]
        cos_d[a][a] = jnp.ones_like(ct[a])
        sin_d[a][a] = jnp.zeros_like(st[a])
        for b in range(a + 1, n):
            w[a][b] = w[b][a] = length[a] * (m[b] * r[b] + length[b] * tail[b])
            cos_d[a][b] = cos_d[b][a] = ct[a] * ct[b] + st[a] * st[b]
            sin_d[a][b] = st[a] * ct[b] - ct[a] * st[b]
            sin_d[b][a] = -sin_d[a][b]

    def stack(rows):
        return jnp.stack([jnp.stack(row) for row in rows])

    return stack(w), stack(cos_d), stack(sin_d)


def ones_congruence(h):
    """Sᵀ h S for S the lower-triangular matrix of ones, shape (n, n):
    (Sᵀ h S)_ij = Σ_{a≥i} Σ_{b≥j} h_ab, as suffix sums along both axes.

    The same as the two matrix products, without their n³ products with the
    zeros and ones of S, which the struct-of-arrays layout
    (:mod:`ftdo_jax.soa`) would otherwise evaluate per sample.
    """
    h = jnp.flip(jnp.cumsum(jnp.flip(h, 0), axis=0), 0)
    return jnp.flip(jnp.cumsum(jnp.flip(h, 1), axis=1), 1)


@mass_matrix.register
def _(arm: PlanarArm, q):
    """M(q) = ∂²T/∂q̇² = Sᵀ H(θ) S, H_ab = W_ab cos(θ_a − θ_b) + δ_ab I_a, shape (n, n)."""
    w, cos_d, _ = chain_inertia(arm, q)
    return ones_congruence(w * cos_d + jnp.diag(jnp.asarray(arm.inertia)))


@coriolis_matrix.register
def _(arm: PlanarArm, q, dq):
    """C(q, q̇) from the Christoffel symbols of M, shape (n, n).

    C_ij = ½ Σ_k (∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_k, which makes
    Ṁ − 2C skew-symmetric; for the chain it is Sᵀ C^θ S with
    C^θ_ab = W_ab sin(θ_a − θ_b) θ̇_b and θ̇ = S q̇.
    """
    w, _, sin_d = chain_inertia(arm, q)
    return ones_congruence(w * sin_d * link_angles(dq)[None, :])


@gravity_vector.register
def _(arm: PlanarArm, q):
    """G(q) = ∇V(q), shape (n,)."""
    return jax.grad(lambda x: potential_energy(arm, x))(q)


@jacobian.register
def _(arm: PlanarArm, q):
    """J(q) = ∂p_tip/∂q of the planar tip position, shape (2, n)."""
    return jax.jacfwd(lambda x: end_effector(arm, x))(q)


# --------------------------------------------------------------------------- model error


def n_perturbation_factors(arm: PlanarArm) -> int:
    """How many factors :func:`perturb_planar_arm` takes: 3n (masses, inertias, centres of mass)."""
    return 3 * arm.n_joints


def perturb_planar_arm(arm: PlanarArm, factors, payload):
    """``arm`` with scaled links and a point ``payload`` [kg] at the tip.

    The plant of a model-error study (the planar counterpart of
    ``ftdo_jax.scenarios.perturb_arm`` for TwoLinkArm): ``factors`` (3n,)
    scale (mass_1…n, inertia_1…n, com_1…n); the payload is merged into the
    last link (mass, centre of mass, and inertia about the new centre of mass
    by the parallel-axis rule), so the kinetic and potential energy equal
    those of the scaled arm plus a point mass at the tip. Traceable.
    """
    n = arm.n_joints
    f = jnp.asarray(factors)
    m = jnp.asarray(arm.mass) * f[:n]
    inertia = jnp.asarray(arm.inertia) * f[n:2 * n]
    r = jnp.asarray(arm.com) * f[2 * n:3 * n]
    ell = jnp.asarray(arm.length)[-1]
    m_last = m[-1] + payload
    r_last = (m[-1] * r[-1] + payload * ell) / m_last
    i_last = inertia[-1] + m[-1] * (r[-1] - r_last) ** 2 + payload * (ell - r_last) ** 2
    return arm.replace(mass=m.at[-1].set(m_last), com=r.at[-1].set(r_last),
                       inertia=inertia.at[-1].set(i_last))


# --------------------------------------------------------------------------- energy check


def _unforced(t, y, arm):
    q, dq = y
    return (dq, forward_dynamics(arm, q, dq, jnp.zeros_like(q))), ()


@functools.partial(jax.jit, static_argnames=("dt", "n_steps", "save_every"))
def _unforced_energy(arm, q0, dq0, *, dt, n_steps, save_every):
    r = rollout(_unforced, (q0, dq0), arm, dt=dt, n_steps=n_steps, save_every=save_every,
                recorder=trajectory_recorder(lambda s: s.y), include_final=True)
    (qs, dqs), div = r.saved, r.diverged
    T = jax.vmap(lambda x, v: kinetic_energy(arm, x, v))(qs, dqs)
    V = jax.vmap(lambda x: potential_energy(arm, x))(qs)
    return qs, T, V, div


def unforced_energy(arm, q0, dq0=None, *, t_final: float, dt: float, save_every: int = 1):
    """Release the arm (τ = 0, no force) and record its energy, RK4 in ``lax.scan``.

    Works for any arm with the generic functions of :mod:`ftdo_jax.arm`. The
    total T + V of the exact motion is constant, so its drift measures the
    integration error and any inconsistency between M, C and G.

    Args:
      arm: e.g. ``default_planar_arm(3)``.
      q0, dq0: (n,) initial angles [rad] and rates [rad/s] (default rest).
      t_final, dt: horizon and RK4 step [s]; ``save_every`` must divide the steps.

    Returns:
      ``(t, q, T, V, diverged)``: t (N+1,), q (N+1, n), kinetic and potential
      energy (N+1,) [J], and whether the state became non-finite.
    """
    n_steps = int(round(t_final / dt))
    if n_steps < 1 or n_steps % save_every:
        raise ConfigError("t_final", t_final, f"must be a positive multiple of dt * save_every "
                          f"({dt} * {save_every})")
    q0 = jnp.asarray(q0, dtype=jnp.result_type(float))
    dq0 = jnp.zeros_like(q0) if dq0 is None else jnp.asarray(dq0, dtype=q0.dtype)
    qs, T, V, div = _unforced_energy(arm, q0, dq0, dt=float(dt), n_steps=n_steps,
                                     save_every=int(save_every))
    t = jnp.arange(qs.shape[0], dtype=q0.dtype) * (dt * save_every)
    return t, qs, T, V, div


# --------------------------------------------------------------------------- validation


def _values(v):
    try:
        return np.asarray(v, dtype=float)
    except Exception:  # traced: nothing to check
        return None


def _show(v):
    a = _values(v)
    return a.tolist() if a is not None else v


def validate_planar_arm(arm: PlanarArm) -> PlanarArm:
    """Raise ConfigError for wrong lengths or non-physical values (concrete values only).

    Every per-link array must have the same length n >= 1; masses, lengths,
    centres of mass and inertias must be finite and > 0 (as for
    :class:`TwoLinkArm`); g finite and >= 0.
    """
    mass = _values(arm.mass)
    if mass is not None and (mass.ndim != 1 or mass.shape[0] < 1):
        raise ConfigError("arm.mass", _show(arm.mass), "must be a list of one value per link (n >= 1)")
    n = None if mass is None else mass.shape[0]
    for name in LINK_FIELDS:
        a = _values(getattr(arm, name))
        if a is None:
            continue
        if n is not None and a.shape != (n,):
            raise ConfigError(f"arm.{name}", _show(getattr(arm, name)),
                              f"must have {n} values, one per link (as arm.mass)")
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ConfigError(f"arm.{name}", _show(getattr(arm, name)),
                              "every value must be a finite number > 0")
    g = _values(arm.g)
    if g is not None and (g.ndim != 0 or not np.isfinite(g) or g < 0):
        raise ConfigError("arm.g", _show(arm.g), "must be a finite number >= 0")
    return arm


# --------------------------------------------------------------------------- config


_SPEC = re.compile(r"^planar(?::(\d+))?$")


def _link_array(key, v, n):
    if isinstance(v, bool):
        raise ConfigError(f"arm.{key}", v, "must be a number or a list of numbers")
    if isinstance(v, (int, float)):
        if n is None:
            raise ConfigError(f"arm.{key}", v, "must be a list of one value per link "
                              "(a single number needs the count, e.g. --arm planar:3)")
        return (float(v),) * n
    if not isinstance(v, (list, tuple)) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
    ):
        raise ConfigError(f"arm.{key}", v, "must be a number or a list of numbers")
    return tuple(float(x) for x in v)


def planar_arm_from_table(spec: str = "planar", table: dict | None = None) -> PlanarArm:
    """A :class:`PlanarArm` from a spec (``planar`` or ``planar:N``) and an ``[arm]`` table.

    The table (TOML ``[arm]`` with ``kind = "planar"``) may give ``mass`` and
    ``length`` (lists, one value per link), ``com`` (default length / 2),
    ``inertia`` (default mass · com², Table 1's convention) and ``g``
    (default 9.81). A single number stands for every link when N is given.
    Without link arrays, ``planar:N`` is :func:`default_planar_arm` (N).
    Wrong lengths, unknown keys and non-physical values raise ConfigError.
    """
    m = _SPEC.match(str(spec).strip())
    if m is None:
        raise ConfigError("arm", spec, "planar arms are 'planar' (links from the table) or "
                          "'planar:N' with N >= 1 joints")
    n = int(m.group(1)) if m.group(1) is not None else None
    if n is not None and n < 1:
        raise ConfigError("arm", spec, "the number of joints must be >= 1")
    table = dict(table or {})
    allowed = (*LINK_FIELDS, "g")
    for k, v in table.items():
        if k not in allowed:
            raise ConfigError(f"arm.{k}", v, f"unknown key for a planar arm; allowed: "
                              f"kind, {', '.join(allowed)}")
    g = table.get("g", 9.81)
    if isinstance(g, bool) or not isinstance(g, (int, float)):
        raise ConfigError("arm.g", g, "must be a finite number >= 0")
    links = {k: table[k] for k in LINK_FIELDS if k in table}
    if not links:
        if n is None:
            raise ConfigError("arm", spec, "a planar arm needs arm.mass and arm.length "
                              "(or a count, e.g. planar:3)")
        arm = dataclasses.replace(default_planar_arm(n), g=float(g))
        return validate_planar_arm(arm)
    for k in ("mass", "length"):
        if k not in links:
            raise ConfigError(f"arm.{k}", None, "missing: a planar arm given by its links "
                              "needs arm.mass and arm.length")
    arrays = {k: _link_array(k, v, n) for k, v in links.items()}
    if n is None:
        n = len(arrays["mass"])
    for k, a in arrays.items():
        if len(a) != n:
            raise ConfigError(f"arm.{k}", list(a), f"must have {n} values, one per link"
                              + (f" ({spec})" if m.group(1) else " (as arm.mass)"))
    length = np.asarray(arrays["length"])
    com = arrays.get("com", tuple(float(x) for x in length / 2))
    inertia = arrays.get(
        "inertia", tuple(float(x) for x in np.asarray(arrays["mass"]) * np.asarray(com) ** 2)
    )
    arm = PlanarArm(mass=arrays["mass"], length=arrays["length"], com=com, inertia=inertia,
                    g=float(g))
    return validate_planar_arm(arm)



__all__ = [
    "LINK_FIELDS", "PlanarArm", "WRIST_LINK", "com_positions", "default_planar_arm",
    "end_effector", "joint_positions", "link_angles", "link_kinetic_energy",
    "n_perturbation_factors", "perturb_planar_arm", "planar_arm_from_table", "unforced_energy", "validate_planar_arm",
]
