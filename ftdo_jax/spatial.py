"""Spatial serial arms of revolute joints, loaded from URDF or MJCF, and their dynamics.

:class:`SpatialArm` describes a chain of n revolute joints in space by per-joint
arrays (the fixed transform from the previous joint's frame, the joint axis,
the link's mass, centre of mass and inertia). :func:`load_arm` builds one from
a URDF or MJCF file: MuJoCo (the ``mujoco`` package) parses and compiles the
file, and the chain from the world to the end-effector body is read from the
compiled model, posed at its reference configuration.

The dynamics of eq. (8), M(q) q̈ + C(q, q̇) q̇ + G(q) = τ − Jᵀ f, are computed
in world coordinates from the forward kinematics (frame of joint i: origin
p_i, rotation R_i, axis z_i; link i: mass m_i, centre of mass c_i, inertia
I_i about c_i), with gravity g along −z:

- M(q), composite-rigid-body algorithm: M_ij = z_iᵀ (H_o − p_i × L) for
  i ≤ j, where (L, H_o) is the momentum (linear, angular about the origin) of
  links max(i, j) … n turning at unit rate about joint j;
- the bias C(q, q̇) q̇ + G(q), recursive Newton–Euler with q̈ = 0 and a base
  acceleration of +g ẑ (Luh, Walker and Paul);
- G(q), the same with q̇ = 0;
- J(q), the Jacobian of the end-effector point: the rows x and y of the
  world frame for the planar force of :mod:`ftdo_jax.disturbance` (a force in
  the horizontal plane); :func:`point_jacobian` gives all three rows;
- C(q, q̇), the Christoffel symbols of M by automatic differentiation,
  C_ij = ½ Σ_k (∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i) q̇_k, which makes
  Ṁ − 2C skew-symmetric; the closed loop uses the Newton–Euler bias instead
  (:func:`ftdo_jax.arm.bias`, one pass, equal to C q̇ + G to rounding).

All of it is pure JAX on static per-joint loops, so it is jit-able,
vmappable, differentiable, and has a struct-of-arrays rule for every
primitive (:mod:`ftdo_jax.soa`).
"""

from __future__ import annotations

import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax import validate
from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.arm import (
    bias,
    coriolis_matrix,
    gravity_vector,
    jacobian,
    mass_matrix,
    potential_energy,
    validate_arm,
)
from ftdo_jax.errors import ConfigError
from ftdo_jax.reference import SinusoidReference, default_reference
from ftdo_jax.tracing import concrete_array

#: XLA's CPU preset for the batched programs on a spatial arm (:func:`program_options`).
CPU_PRESET = "FAST_COMPILE"


def program_options(model) -> dict:
    """Per-program XLA options for a batched program on the arm ``model``.

    On a :class:`SpatialArm` the CPU programs compile under XLA's
    ``FAST_COMPILE`` preset (:data:`CPU_PRESET`): under the default preset,
    which ``ftdo`` asks for otherwise (:data:`ftdo_jax.runtime.COMPILE_PRESET`),
    XLA's CPU fusion emitters copy the Newton–Euler and trigonometric work of
    a spatial chain into so many consumers that its study runs several times
    slower (``ftdo bench --ur5`` measures it; docs/spatial.md). Other arms,
    other backends, and a preset named in ``XLA_FLAGS``: no options.
    """
    from ftdo_jax.runtime import preset_options

    return preset_options(CPU_PRESET) if isinstance(model, SpatialArm) else {}


#: What :func:`load_arm` accepts, said in every refusal.
SUPPORTED = ("supported: a fixed-base serial chain of revolute (hinge) joints, one joint per "
             "body, welded (fixed) bodies allowed, from a URDF (.urdf) or MJCF (.xml) file")

#: Packaged arms by short name (``--arm ur5``): the package that ships the model, its
#: path inside the package's data, the end-effector link, the home pose [rad] and the
#: amplitude of each joint's reference [rad] (:func:`spatial_reference`).
ROBOTS = {
    "ur5": dict(package="example-robot-data",
                path="robots/ur_description/urdf/ur5_robot.urdf", end_effector="tool0",
                home=(0.0, -0.6, 1.2, -0.6, 0.0, 0.0),
                amplitude=(0.3, 0.3, 0.3, 0.5, 0.5, 0.5)),
    "panda": dict(package="example-robot-data",
                  path="robots/panda_description/urdf/panda.urdf", end_effector="panda_hand",
                  home=(0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8),
                  amplitude=(0.3, 0.3, 0.3, 0.3, 0.5, 0.5, 0.5)),
}


@pytree_dataclass(static=("rot", "pos", "axis", "tip", "joint_names", "end_effector", "home",
                           "amplitude"))
class SpatialArm:
    """Physical parameters of a spatial serial arm of n revolute joints (a frozen pytree).

    Frame i is joint i's frame with every joint at zero; its origin lies on
    the joint axis. The inertial fields (mass, com, inertia, g) are
    differentiable leaves; the geometry (rot, pos, axis, tip: nested tuples of
    floats), the names, the home pose and the reference amplitudes are static,
    so exact zeros and ones of the geometry (a URDF's axes and right-angle
    joints) drop out of the traced program.

    Attributes:
      rot: (n, 3, 3) rotation of frame i in frame i − 1 (frame −1: the world).
      pos: (n, 3) origin of frame i in frame i − 1 [m].
      axis: (n, 3) unit axis of joint i in frame i.
      mass: (n,) mass of link i (everything joint i moves and joint i + 1 does not) [kg].
      com: (n, 3) centre of mass of link i in frame i [m].
      inertia: (n, 3, 3) inertia of link i about its centre of mass, in frame i [kg m²].
      tip: (3,) the end-effector point in frame n − 1 [m].
      g: gravity [m/s²], acting along the world's −z.
      joint_names: the n joint names (static).
      end_effector: the end-effector body's name (static).
      home: (n,) home pose [rad], the offset of :func:`spatial_reference` (static).
      amplitude: (n,) each joint's reference amplitude [rad] (static).
    """

    rot: tuple
    pos: tuple
    axis: tuple
    mass: tuple
    com: tuple
    inertia: tuple
    tip: tuple
    g: float = 9.81
    joint_names: tuple = ()
    end_effector: str = ""
    home: tuple = ()
    amplitude: tuple = ()

    @property
    def n_joints(self) -> int:
        return int(np.shape(self.mass)[-1])

    def checked(self, name: str = "arm") -> "SpatialArm":
        """This arm, checked (:func:`validate_spatial_arm`); traced fields are not checked."""
        if self.n_joints > validate.MAX_JOINTS:
            raise ConfigError(name, self.n_joints, f"allowed: at most {validate.MAX_JOINTS} joints")
        return validate_spatial_arm(self, name)


# --------------------------------------------------------------------------- kinematics


# Scalars are Python floats (the static geometry, folded while tracing) or arrays;
# products and sums with an exact 0 or ±1 float are not traced.


def _is(x, v) -> bool:
    return isinstance(x, float) and x == v


def _mul(a, b):
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    if _is(a, -1.0):
        return -b
    if _is(b, -1.0):
        return -a
    return a * b


def _sum(*terms):
    terms = [t for t in terms if not _is(t, 0.0)]
    if not terms:
        return 0.0
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _diff(a, b):
    if _is(b, 0.0):
        return a
    if _is(a, 0.0):
        return -b
    return a - b


def _cross(a, b):
    """a × b of 3-vectors held as tuples of scalars."""
    return (_diff(_mul(a[1], b[2]), _mul(a[2], b[1])), _diff(_mul(a[2], b[0]), _mul(a[0], b[2])),
            _diff(_mul(a[0], b[1]), _mul(a[1], b[0])))


def _dot(a, b):
    return _sum(_mul(a[0], b[0]), _mul(a[1], b[1]), _mul(a[2], b[2]))


def _add(*vs):
    return tuple(_sum(*(x[k] for x in vs)) for k in range(3))


def _sub(a, b):
    return (_diff(a[0], b[0]), _diff(a[1], b[1]), _diff(a[2], b[2]))


def _scale(s, a):
    return (_mul(s, a[0]), _mul(s, a[1]), _mul(s, a[2]))


def _mv(r, x):
    """r x for a 3 × 3 matrix held as a tuple of rows."""
    return tuple(_dot(r[i], x) for i in range(3))


def _mm(a, b):
    return tuple(tuple(_sum(*(_mul(a[i][k], b[k][j]) for k in range(3))) for j in range(3))
                 for i in range(3))


def _entries(x):
    """A (3,) or (3, 3) array as a tuple (of tuples) of scalars: each entry sliced once."""
    x = jnp.asarray(x)
    if x.ndim == 1:
        return tuple(x[i] for i in range(3))
    return tuple(tuple(x[i, j] for j in range(3)) for i in range(3))


def _axis_rotation(u, s, c):
    """Rotation by the angle with sine s and cosine c about the unit axis u (Rodrigues):
    c I + s [u]× + (1 − c) u uᵀ."""
    k = 1.0 - c
    su = _scale(s, u)
    skew = ((0.0, -su[2], su[1]), (su[2], 0.0, -su[0]), (-su[1], su[0], 0.0))
    return tuple(tuple(_sum(c if i == j else 0.0, skew[i][j], _mul(k, _mul(u[i], u[j])))
                       for j in range(3)) for i in range(3))


def _world_inertia(r, inertia):
    """R I Rᵀ of a symmetric I (six distinct entries)."""
    a = _mm(r, inertia)
    w = {}
    for i in range(3):
        for j in range(i, 3):
            w[i, j] = _dot(a[i], r[j])
    return tuple(tuple(w[min(i, j), max(i, j)] for j in range(3)) for i in range(3))


#: The last forward kinematics computed, by the identity of (q, the arm's leaves): the
#: closed loop asks for M, the bias and J at the same state, and each needs the same
#: kinematics; reusing it keeps the traced program (and its compile time) smaller.
_KINEMATICS: list = []


def forward_kinematics(arm: SpatialArm, q):
    """World frames of the joints and links at q, as tuples of scalars.

    Returns:
      ``(p, z, R, c, tip, I)``: per joint i, the origin p_i and world axis
      z_i (3-tuples), the rotation R_i of frame i turned by q_i (3 × 3 tuple
      of rows), the link's world centre of mass c_i, the end-effector point,
      and the links' inertias about their centres of mass in world axes,
      R_i I_i R_iᵀ.
    """
    leaves = jax.tree_util.tree_leaves(arm)
    for q_seen, leaves_seen, out in _KINEMATICS:
        if q_seen is q and len(leaves_seen) == len(leaves) and all(
                a is b for a, b in zip(leaves_seen, leaves, strict=True)):
            return out
    out = _forward_kinematics(arm, q)
    _KINEMATICS.append((q, leaves, out))
    del _KINEMATICS[:-4]
    return out


def _forward_kinematics(arm: SpatialArm, q):
    com, inertia = jnp.asarray(arm.com), jnp.asarray(arm.inertia)
    s, c = jnp.sin(q), jnp.cos(q)
    ps, zs, rs, cs, iw = [], [], [], [], []
    r_prev, p_prev = None, None
    for i in range(arm.n_joints):
        rot_i, pos_i, u = arm.rot[i], arm.pos[i], arm.axis[i]
        if r_prev is None:
            r_i, p_i = rot_i, pos_i
        else:
            r_i, p_i = _mm(r_prev, rot_i), _add(p_prev, _mv(r_prev, pos_i))
        z_i = _mv(r_i, u)
        r_i = _mm(r_i, _axis_rotation(u, s[i], c[i]))
        ps.append(p_i)
        zs.append(z_i)
        rs.append(r_i)
        cs.append(_add(p_i, _mv(r_i, _entries(com[i]))))
        iw.append(_world_inertia(r_i, _entries(inertia[i])))
        r_prev, p_prev = r_i, p_i
    tip = _add(p_prev, _mv(r_prev, arm.tip))
    return ps, zs, rs, cs, tip, iw


def end_effector_position(arm: SpatialArm, q):
    """The end-effector point in the world frame, shape (3,)."""
    return _stack(forward_kinematics(arm, q)[4], q)


# --------------------------------------------------------------------------- dynamics


@mass_matrix.register
def _(arm: SpatialArm, q):
    """M(q) by the composite-rigid-body algorithm in world coordinates, shape (n, n)."""
    n = arm.n_joints
    ps, zs, _, cs, _, iw = forward_kinematics(arm, q)
    mass = jnp.asarray(arm.mass)
    # composite bodies k … n − 1: mass, first moment Σ m c, inertia about the world origin
    comp = [None] * n
    for k in reversed(range(n)):
        m_k, c_k = mass[k], cs[k]
        cc = _dot(c_k, c_k)
        io = tuple(tuple(_sum(iw[k][i][j], _mul(m_k, _diff(cc if i == j else 0.0,
                                                            _mul(c_k[i], c_k[j]))))
                         for j in range(3)) for i in range(3))
        here = (m_k, _scale(m_k, c_k), io)
        if k < n - 1:
            m_n, h_n, io_n = comp[k + 1]
            here = (here[0] + m_n, _add(here[1], h_n),
                    tuple(tuple(_sum(io[i][j], io_n[i][j]) for j in range(3)) for i in range(3)))
        comp[k] = here
    rows = [[None] * n for _ in range(n)]
    for j in range(n):
        m_c, h_c, io_c = comp[j]
        v_o = _cross(ps[j], zs[j])         # velocity of the point at the origin, unit rate about z_j
        lin = _add(_scale(m_c, v_o), _cross(zs[j], h_c))
        ang = _add(_mv(io_c, zs[j]), _cross(h_c, v_o))
        for i in range(j + 1):
            rows[i][j] = _dot(zs[i], _sub(ang, _cross(ps[i], lin)))
            rows[j][i] = rows[i][j]
    return jnp.stack([_stack(r, q) for r in rows])


def _stack(entries, like):
    """An array of scalars some of which may be Python floats, in ``like``'s dtype."""
    zero = jnp.zeros_like(like[0])
    return jnp.stack([e + zero if isinstance(e, float) else e for e in entries])


def _newton_euler(arm: SpatialArm, q, dq, *, gravity: bool = True):
    """τ of the recursive Newton–Euler algorithm at q̈ = 0: C(q, q̇) q̇ (+ G(q)), shape (n,)."""
    n = arm.n_joints
    ps, zs, _, cs, _, iw = forward_kinematics(arm, q)
    mass = jnp.asarray(arm.mass)
    w = dw = (0.0, 0.0, 0.0)
    acc = (0.0, 0.0, arm.g if gravity else 0.0)  # the base's acceleration, +g ẑ
    forces, moments = [], []
    for i in range(n):
        if i > 0:
            d = _sub(ps[i], ps[i - 1])
            acc = _add(acc, _cross(dw, d), _cross(w, _cross(w, d)))
        w_new = _add(w, _scale(dq[i], zs[i]))
        dw = _add(dw, _scale(dq[i], _cross(w, zs[i])))
        w = w_new
        r = _sub(cs[i], ps[i])
        a_c = _add(acc, _cross(dw, r), _cross(w, _cross(w, r)))
        f = _scale(mass[i], a_c)
        forces.append(f)
        moments.append(_add(_mv(iw[i], dw), _cross(w, _mv(iw[i], w)), _cross(cs[i], f)))
    tau = [None] * n
    f_sum, n_sum = forces[-1], moments[-1]
    for i in reversed(range(n)):
        if i < n - 1:
            f_sum, n_sum = _add(f_sum, forces[i]), _add(n_sum, moments[i])
        tau[i] = _dot(zs[i], _sub(n_sum, _cross(ps[i], f_sum)))
    return _stack(tau, q)


@bias.register
def _(arm: SpatialArm, q, dq):
    """C(q, q̇) q̇ + G(q) by the recursive Newton–Euler algorithm, shape (n,)."""
    return _newton_euler(arm, q, dq)


@gravity_vector.register
def _(arm: SpatialArm, q):
    """G(q): the Newton–Euler torques at rest, shape (n,)."""
    return _newton_euler(arm, q, jnp.zeros_like(q))


@coriolis_matrix.register
def _(arm: SpatialArm, q, dq):
    """C(q, q̇) from the Christoffel symbols of M (automatic differentiation), shape (n, n)."""
    dm = jax.jacfwd(lambda x: mass_matrix(arm, x))(q)  # dm[i, j, k] = ∂M_ij/∂q_k
    gamma = 0.5 * (dm + jnp.swapaxes(dm, 1, 2) - jnp.transpose(dm, (2, 1, 0)))
    return jnp.einsum("ijk,k->ij", gamma, dq)


def point_jacobian(arm: SpatialArm, q):
    """Jacobian of the end-effector point, world x, y, z rows, shape (3, n)."""
    ps, zs, _, _, tip, _ = forward_kinematics(arm, q)
    cols = [_cross(z, _sub(tip, p)) for p, z in zip(ps, zs, strict=True)]
    return jnp.stack([_stack([col[k] for col in cols], q) for k in range(3)])


@jacobian.register
def _(arm: SpatialArm, q):
    """Rows x and y of :func:`point_jacobian`: the force of :mod:`ftdo_jax.disturbance`
    acts on the end effector in the horizontal plane, shape (2, n)."""
    ps, zs, _, _, tip, _ = forward_kinematics(arm, q)
    cols = [_cross(z, _sub(tip, p)) for p, z in zip(ps, zs, strict=True)]
    return jnp.stack([_stack([col[k] for col in cols], q) for k in range(2)])


@potential_energy.register
def _(arm: SpatialArm, q):
    """V = g Σ_i m_i z_ci [J]."""
    cs = forward_kinematics(arm, q)[3]
    mass = jnp.asarray(arm.mass)
    return arm.g * _sum(*(_mul(mass[i], cs[i][2]) for i in range(arm.n_joints))) + 0 * q[0]


def link_kinetic_energy(arm: SpatialArm, q, dq):
    """T = Σ_i ½ m_i |ċ_i|² + ½ ω_iᵀ R_i I_i R_iᵀ ω_i, from the links' motion (not from M)."""
    _, v = jax.jvp(lambda x: jnp.stack([_stack(c, x) for c in forward_kinematics(arm, x)[3]]),
                   (q,), (dq,))
    _, zs, _, _, _, iw = forward_kinematics(arm, q)
    mass = jnp.asarray(arm.mass)
    w, total = (0.0, 0.0, 0.0), 0.0
    for i in range(arm.n_joints):
        w = _add(w, _scale(dq[i], zs[i]))
        total = total + 0.5 * mass[i] * jnp.sum(v[i] ** 2) + 0.5 * _dot(w, _mv(iw[i], w))
    return total


# --------------------------------------------------------------------------- model error


def n_perturbation_factors(arm: SpatialArm) -> int:
    """How many factors :func:`perturb_spatial_arm` takes: 3n (masses, inertias, centres of mass)."""
    return 3 * arm.n_joints


def _point_inertia(m, d):
    return m * (jnp.sum(d * d) * jnp.eye(3, dtype=d.dtype) - d[:, None] * d[None, :])


def perturb_spatial_arm(arm: SpatialArm, factors, payload):
    """``arm`` with scaled links and a point ``payload`` [kg] at the end effector.

    ``factors`` (3n,) scale (mass_1…n, inertia_1…n, com_1…n): each link's
    mass, its whole inertia tensor about its centre of mass, and the vector
    from its joint's origin to its centre of mass. The payload is merged into
    the last link (mass, centre of mass, and inertia about the new centre of
    mass by the parallel-axis rule). Traceable.
    """
    n = arm.n_joints
    f = jnp.asarray(factors)
    m = jnp.asarray(arm.mass) * f[:n]
    inertia = jnp.asarray(arm.inertia) * f[n:2 * n, None, None]
    com = jnp.asarray(arm.com) * f[2 * n:3 * n, None]
    tip = jnp.asarray(arm.tip, dtype=com.dtype)  # static: a constant
    m_last = m[-1] + payload
    c_last = (m[-1] * com[-1] + payload * tip) / m_last
    i_last = (inertia[-1] + _point_inertia(m[-1], com[-1] - c_last)
              + _point_inertia(payload, tip - c_last))
    return arm.replace(mass=m.at[-1].set(m_last), com=com.at[-1].set(c_last),
                       inertia=inertia.at[-1].set(i_last))


# --------------------------------------------------------------------------- reference


def spatial_reference(arm: SpatialArm) -> SinusoidReference:
    """q_d,j(t) = home_j + a_j sin(t + φ_j), φ alternating 0, π/2, 0, … (the paper's
    [sin t, cos t] pattern), around the arm's home pose with its own amplitudes."""
    n = arm.n_joints
    home = arm.home or (0.0,) * n
    amp = arm.amplitude or (0.3,) * n
    return SinusoidReference(amplitude=tuple(float(a) for a in amp), frequency=(1.0,) * n,
                             phase=tuple(0.0 if j % 2 == 0 else math.pi / 2 for j in range(n)),
                             offset=tuple(float(h) for h in home))


default_reference.register(SpatialArm)(spatial_reference)


# --------------------------------------------------------------------------- validation


def validate_spatial_arm(arm: SpatialArm, name: str = "arm") -> SpatialArm:
    """Raise ConfigError for wrong shapes or non-physical values (concrete values only).

    Shapes (n, 3, 3), (n, 3), (n, 3), (n,), (n, 3), (n, 3, 3), (3,); every
    value finite; masses >= 0 and every link's inertia symmetric positive
    semi-definite; unit axes; g >= 0; M(0) positive definite.
    """
    n = arm.n_joints
    shapes = dict(rot=(n, 3, 3), pos=(n, 3), axis=(n, 3), mass=(n,), com=(n, 3),
                  inertia=(n, 3, 3), tip=(3,), g=())
    values = {}
    for f, shape in shapes.items():
        v = getattr(arm, f)
        a = np.asarray(v, dtype=float) if f in ("rot", "pos", "axis", "tip") else concrete_array(v)
        if a is None:
            return arm  # traced: nothing more to check
        a = np.asarray(a, dtype=float)
        if a.shape != shape:
            raise ConfigError(f"{name}.{f}", list(a.shape), f"must have shape {shape} for {n} joints")
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{name}.{f}", a.tolist(), "must be finite numbers")
        values[f] = a
    if np.any(values["mass"] < 0):
        raise ConfigError(f"{name}.mass", values["mass"].tolist(), "every mass must be >= 0")
    if values["g"] < 0:
        raise ConfigError(f"{name}.g", float(values["g"]), "must be a finite number >= 0")
    if not np.allclose(np.linalg.norm(values["axis"], axis=1), 1.0, atol=1e-9):
        raise ConfigError(f"{name}.axis", values["axis"].tolist(), "every axis must be a unit vector")
    inertia = values["inertia"]
    for i in range(n):
        if (not np.allclose(inertia[i], inertia[i].T, atol=1e-12)
                or np.linalg.eigvalsh(inertia[i]).min() < -1e-12):
            raise ConfigError(f"{name}.inertia", inertia[i].tolist(), f"link {i}: must be "
                              "symmetric positive semi-definite")
    if len(arm.home) not in (0, n) or len(arm.amplitude) not in (0, n):
        raise ConfigError(f"{name}.home", arm.home, f"home and amplitude need {n} values")
    with jax.ensure_compile_time_eval():  # concrete values, also when called inside a trace
        m0 = np.asarray(mass_matrix(arm, jnp.zeros(n, dtype=jnp.result_type(float))))
    if not np.all(np.isfinite(m0)) or np.linalg.eigvalsh(m0).min() <= 0:
        raise ConfigError(name, arm.joint_names, "the mass matrix at q = 0 is not positive "
                          "definite: some joint moves no mass")
    return arm


validate_arm.register(SpatialArm)(validate_spatial_arm)


# --------------------------------------------------------------------------- loading


def _mujoco():
    try:
        import mujoco
    except ImportError:
        raise ConfigError("arm", "mujoco", "loading URDF or MJCF needs the mujoco package: "
                          "pip install 'ftdo-jax[robots]'") from None
    return mujoco


def _urdf_for_mujoco(text: str, path: str) -> str:
    """The URDF without its visual and collision elements (only inertial data is read,
    and meshes need not be found), with MuJoCo's compiler told to keep welded bodies."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ConfigError("arm.file", path, f"is not valid XML ({exc}); {SUPPORTED}") from None
    if root.tag != "robot":
        raise ConfigError("arm.file", path, f"is not a URDF (root <{root.tag}>, expected "
                          f"<robot>); {SUPPORTED}")
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    for e in root.findall("mujoco"):
        root.remove(e)
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(ext, "compiler", fusestatic="false", discardvisual="true",
                  balanceinertia="false")
    return ET.tostring(root, encoding="unicode")


def _compile(path: str, kind: str):
    mujoco = _mujoco()
    text = validate.read_text("arm.file", path)
    try:
        if kind == "urdf":
            return mujoco.MjModel.from_xml_string(_urdf_for_mujoco(text, path))
        return mujoco.MjModel.from_xml_path(os.path.abspath(path))
    except ValueError as exc:
        msg = " ".join(str(exc).split())[:200]
        raise ConfigError("arm.file", path, f"MuJoCo cannot compile it ({msg}); {SUPPORTED}") from None


def _names(mujoco, model, obj, count):
    return [mujoco.mj_id2name(model, obj, i) or f"#{i}" for i in range(count)]


def _path_to_world(model, body):
    out = []
    while body != 0:
        out.append(body)
        body = int(model.body_parentid[body])
    return out[::-1]


def _chain_joints(mujoco, model, body_path, path):
    """Hinge joint ids along ``body_path``; refuses other joint types and bodies with several joints."""
    kinds = {int(mujoco.mjtJoint.mjJNT_FREE): "free (floating base)",
             int(mujoco.mjtJoint.mjJNT_BALL): "ball", int(mujoco.mjtJoint.mjJNT_SLIDE): "prismatic (slide)"}
    bodies = _names(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    joints = _names(mujoco, model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
    out = []
    for b in body_path:
        num, adr = int(model.body_jntnum[b]), int(model.body_jntadr[b])
        if num > 1:
            raise ConfigError("arm.file", path, f"body {bodies[b]!r} has {num} joints; {SUPPORTED}")
        if num == 1:
            t = int(model.jnt_type[adr])
            if t != int(mujoco.mjtJoint.mjJNT_HINGE):
                raise ConfigError("arm.file", path, f"joint {joints[adr]!r} is {kinds.get(t, t)}; "
                                  f"{SUPPORTED}")
            out.append(adr)
    return out


def _default_end_effector(mujoco, model, path):
    """The leaf body with the most hinge joints on its way to the world (ties: the first)."""
    leaves = [b for b in range(1, model.nbody) if not np.any(model.body_parentid[1:] == b)]
    best, best_n, refused = None, 0, None
    for b in leaves:
        try:
            n = len(_chain_joints(mujoco, model, _path_to_world(model, b), path))
        except ConfigError as exc:
            refused = refused or exc
            continue
        if n > best_n:
            best, best_n = b, n
    if best is None:
        if refused is not None:
            raise refused
        raise ConfigError("arm.file", path, f"no chain of revolute joints from the world to a "
                          f"leaf body; {SUPPORTED}")
    return best


def _kind_of(path: str, kind: str | None) -> str:
    if kind is not None:
        if kind not in ("urdf", "mjcf"):
            raise ConfigError("arm.kind", kind, "allowed: urdf, mjcf")
        return kind
    ext = os.path.splitext(str(path))[1].lower()
    if ext == ".urdf":
        return "urdf"
    if ext in (".xml", ".mjcf"):
        return "mjcf"
    raise ConfigError("arm.file", path, f"unknown file type {ext or '(none)'!r}; allowed: .urdf, "
                      f".xml (MJCF); {SUPPORTED}")


def load_arm(path, *, end_effector: str | None = None, joints=None, kind: str | None = None,
             home=None, amplitude=None) -> SpatialArm:
    """A :class:`SpatialArm` from a URDF or MJCF file (or a packaged arm's short name).

    MuJoCo compiles the file (URDF: visual and collision elements dropped,
    welded links kept as bodies). The chain runs from the world to the
    ``end_effector`` body (default: the leaf body with the most revolute
    joints on its way). ``joints`` names the actuated joints (default: every
    revolute joint of the chain); other joints of the chain, and every joint
    off it (e.g. a gripper's fingers), are held at their reference position
    and what they carry is merged rigidly into the link that carries them.
    Gravity is MuJoCo's (URDF: 9.81 m/s² along −z) and must point along −z.

    Args:
      path: a ``.urdf`` or ``.xml`` (MJCF) file, or a key of :data:`ROBOTS`
        (``"ur5"``, ``"panda"``; these need ``pip install 'ftdo-jax[robots]'``).
      end_effector: the end-effector body (URDF: link) name.
      joints: the actuated joint names, in chain order.
      kind: ``"urdf"`` or ``"mjcf"`` (default: from the file's extension).
      home, amplitude: (n,) home pose and reference amplitudes [rad] of
        :func:`spatial_reference` (default: the packaged arm's, else 0 and 0.3).

    Raises:
      ConfigError: a missing or invalid file, an unknown body or joint, a
        joint that is not revolute on the chain (prismatic, ball, free or
        floating base), closed chains (equality constraints), gravity not
        along −z, or non-physical inertial data.
    """
    path = str(path)
    robot = ROBOTS.get(path.strip().lower())
    if robot is not None:
        end_effector = end_effector or robot["end_effector"]
        home = robot["home"] if home is None else home
        amplitude = robot["amplitude"] if amplitude is None else amplitude
        path = robot_file(path.strip().lower())
    kind = _kind_of(path, kind)
    validate.input_file("arm.file", path)
    mujoco = _mujoco()
    model = _compile(path, kind)
    joint_eq = int(mujoco.mjtEq.mjEQ_JOINT)
    closed = [e for e in range(model.neq) if int(model.eq_type[e]) != joint_eq]
    if closed:
        raise ConfigError("arm.file", path, f"has {len(closed)} equality constraints between "
                          f"bodies (a closed chain); {SUPPORTED}")
    coupled = {int(model.eq_obj1id[e]) for e in range(model.neq)} | {
        int(model.eq_obj2id[e]) for e in range(model.neq) if int(model.eq_obj2id[e]) >= 0}
    gravity = np.asarray(model.opt.gravity, dtype=float)
    if abs(gravity[0]) > 0 or abs(gravity[1]) > 0 or gravity[2] > 0:
        raise ConfigError("arm.file", path, f"gravity {gravity.tolist()} must point along -z")
    bodies = _names(mujoco, model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    jnames = _names(mujoco, model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
    if end_effector is None:
        ee = _default_end_effector(mujoco, model, path)
    else:
        ee = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, str(end_effector))
        if ee <= 0:
            raise ConfigError("arm.end_effector", end_effector, "no such link (body); allowed: "
                              + ", ".join(bodies[1:])[:300])
    body_path = _path_to_world(model, ee)
    chain = _chain_joints(mujoco, model, body_path, path)
    if robot is not None and joints is not None:  # the packaged pose, on the chosen joints
        full = [jnames[j] for j in chain]
        pick = [full.index(str(j)) for j in joints if str(j) in full]
        if len(pick) == len(joints):
            home = tuple(home[k] for k in pick) if len(home) == len(full) else home
            amplitude = (tuple(amplitude[k] for k in pick) if len(amplitude) == len(full)
                         else amplitude)
    if joints is not None:
        wanted = [str(j) for j in joints]
        on_chain = [jnames[j] for j in chain]
        for j in wanted:
            if j not in on_chain:
                raise ConfigError("arm.joints", j, "not a revolute joint on the chain to "
                                  f"{bodies[ee]!r}; allowed: {', '.join(on_chain)}")
        if [j for j in on_chain if j in wanted] != wanted:
            raise ConfigError("arm.joints", wanted, f"must follow the chain order: {', '.join(on_chain)}")
        chain = [j for j in chain if jnames[j] in wanted]
    for j in chain:
        if j in coupled:
            raise ConfigError("arm.joints", jnames[j], f"is coupled to another joint (a mimic "
                              f"joint or joint equality); {SUPPORTED}")
    if not chain:
        raise ConfigError("arm.file", path, f"no revolute joint on the chain to {bodies[ee]!r}; "
                          f"{SUPPORTED}")
    return _arm_from_model(mujoco, model, chain, ee, [jnames[j] for j in chain], bodies[ee],
                           home, amplitude)


def _arm_from_model(mujoco, model, chain, ee, names, ee_name, home, amplitude) -> SpatialArm:
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    n = len(chain)
    joint_body = {int(model.jnt_bodyid[j]): i for i, j in enumerate(chain)}
    # owner of each body: the deepest actuated joint among its ancestors (itself included)
    owner = np.full(model.nbody, -1)
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        owner[b] = joint_body.get(b, owner[parent])
    # joint frames at the reference pose: origin the anchor, orientation the body's
    origin = [np.asarray(data.xanchor[j]) for j in chain]
    frame = [np.asarray(data.xmat[model.jnt_bodyid[j]]).reshape(3, 3) for j in chain]
    axes = [frame[i].T @ np.asarray(data.xaxis[j]) for i, j in enumerate(chain)]
    rot, pos = [], []
    for i in range(n):
        r_prev = np.eye(3) if i == 0 else frame[i - 1]
        o_prev = np.zeros(3) if i == 0 else origin[i - 1]
        rot.append(r_prev.T @ frame[i])
        pos.append(r_prev.T @ (origin[i] - o_prev))
    mass = np.zeros(n)
    first = np.zeros((n, 3))
    io = np.zeros((n, 3, 3))  # inertia about the world origin, world axes
    for b in range(1, model.nbody):
        i, m = owner[b], float(model.body_mass[b])
        if i < 0 or m == 0.0 and not np.any(model.body_inertia[b]):
            continue
        c = np.asarray(data.xipos[b])
        ri = np.asarray(data.ximat[b]).reshape(3, 3)
        ic = ri @ np.diag(model.body_inertia[b]) @ ri.T
        mass[i] += m
        first[i] += m * c
        io[i] += ic + m * (c @ c * np.eye(3) - np.outer(c, c))
    com, inertia = np.zeros((n, 3)), np.zeros((n, 3, 3))
    for i in range(n):
        c = first[i] / mass[i] if mass[i] > 0 else origin[i]
        ic = io[i] - mass[i] * (c @ c * np.eye(3) - np.outer(c, c))
        com[i] = frame[i].T @ (c - origin[i])
        inertia[i] = frame[i].T @ ic @ frame[i]
        inertia[i] = 0.5 * (inertia[i] + inertia[i].T)
    tip = frame[-1].T @ (np.asarray(data.xpos[ee]) - origin[-1])
    arm = SpatialArm(rot=static_geometry(np.stack(rot)), pos=static_geometry(np.stack(pos)),
                     axis=static_geometry(np.stack(axes)), mass=jnp.asarray(mass),
                     com=jnp.asarray(com), inertia=jnp.asarray(inertia), tip=static_geometry(tip),
                     g=float(-model.opt.gravity[2]), joint_names=tuple(names),
                     end_effector=ee_name,
                     home=_pose("arm.home", home, n), amplitude=_pose("arm.amplitude", amplitude, n))
    return arm.checked()


#: Geometry within this of 0 or ±1 is taken as exactly that (rounding of the parser's
#: quaternions): those entries then drop out of the traced program.
SNAP = 1e-12


def static_geometry(a):
    """Nested tuples of Python floats, entries within :data:`SNAP` of 0 or ±1 snapped."""
    a = np.asarray(a, dtype=float)
    a = np.where(np.abs(a) < SNAP, 0.0, a)
    a = np.where(np.abs(np.abs(a) - 1.0) < SNAP, np.sign(a), a)
    return _nested(a.tolist())


def _nested(v):
    return tuple(_nested(x) for x in v) if isinstance(v, list) else float(v)


def _pose(name, v, n):
    if v is None:
        return ()
    a = validate.numbers(name, list(v) if isinstance(v, (tuple, list)) else v,
                         shapes=[(n,)], what=f"one finite number per joint ({n})")
    return tuple(float(x) for x in a.tolist())


def robot_file(name: str) -> str:
    """The model file of a packaged arm (:data:`ROBOTS`); ConfigError if its package is absent."""
    robot = ROBOTS[name]
    import importlib.util
    import sys

    prefixes = [sys.prefix, os.path.dirname(os.path.dirname(os.path.dirname(os.__file__)))]
    spec = importlib.util.find_spec("cmeel")
    if spec is not None and spec.origin:
        prefixes.insert(0, os.path.dirname(os.path.dirname(spec.origin)))
    for base in prefixes:
        for sub in (("cmeel.prefix", "share", "example-robot-data"),
                    ("lib", "python%d.%d" % sys.version_info[:2], "site-packages", "cmeel.prefix",
                     "share", "example-robot-data")):
            p = os.path.join(base, *sub, robot["path"])
            if os.path.isfile(p):
                return p
    raise ConfigError("arm", name, f"the {name} model ships with the {robot['package']} package: "
                      "pip install 'ftdo-jax[robots]'")


# --------------------------------------------------------------------------- config


def spatial_arm_from_table(spec: str, table: dict | None = None) -> SpatialArm:
    """A :class:`SpatialArm` from ``--arm`` (a short name of :data:`ROBOTS`, or a path to a
    ``.urdf`` / ``.xml`` file) or an ``[arm]`` table with ``kind = "urdf"`` or ``"mjcf"``
    and ``file`` (relative paths from the working directory), ``end_effector``,
    ``joints``, ``home`` and ``amplitude``."""
    table = dict(table or {})
    allowed = ("file", "end_effector", "joints", "home", "amplitude")
    for k, v in table.items():
        if k not in allowed:
            raise ConfigError(f"arm.{k}", v, f"unknown key for a urdf/mjcf arm; allowed: kind, "
                              f"{', '.join(allowed)}")
    kind = None
    if spec in ("urdf", "mjcf"):
        kind = spec
        if "file" not in table:
            raise ConfigError("arm.file", None, f"missing: kind = {spec!r} needs arm.file")
        spec = table["file"]
    elif "file" in table:
        raise ConfigError("arm.file", table["file"], "allowed only with kind = 'urdf' or 'mjcf'")
    if not isinstance(spec, str):
        raise ConfigError("arm.file", spec, "must be a path (a string)")
    joints = table.get("joints")
    if joints is not None and (not isinstance(joints, list) or not all(isinstance(j, str) for j in joints)):
        raise ConfigError("arm.joints", joints, "must be a list of joint names")
    ee = table.get("end_effector")
    if ee is not None and not isinstance(ee, str):
        raise ConfigError("arm.end_effector", ee, "must be a link (body) name")
    return load_arm(spec, end_effector=ee, joints=joints, kind=kind, home=table.get("home"),
                    amplitude=table.get("amplitude"))


_SPEC = re.compile(r"(?i)^(urdf|mjcf)$|\.(urdf|xml|mjcf)$")


def is_spatial_spec(spec) -> bool:
    """Whether ``--arm`` names a spatial arm: a packaged short name, urdf/mjcf, or a model file."""
    return isinstance(spec, str) and (spec.strip().lower() in ROBOTS or bool(_SPEC.search(spec.strip())))


__all__ = [
    "ROBOTS", "SUPPORTED", "SpatialArm", "end_effector_position", "forward_kinematics",
    "is_spatial_spec", "link_kinetic_energy", "load_arm", "n_perturbation_factors",
    "perturb_spatial_arm", "point_jacobian", "robot_file", "spatial_arm_from_table",
    "spatial_reference", "validate_spatial_arm",
]
