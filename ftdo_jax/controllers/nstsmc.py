"""Adaptive non-singular terminal sliding-mode control with an RBF network
(NSTSMC), the comparison controller of the paper's Case 2 (ref. [21], eq. (47)).

Ref. [21] could not be identified and eq. (47) is garbled in the text
(docs/paper-notes.md, "The comparison controller"). This module is a documented
reconstruction of the family eq. (47) belongs to. With e = q − q_d and
ė = q̇ − q̇_d (the s1, ṡ1 of eq. (47)) it uses, per joint (all gains diagonal):

    s   = e + k2 sig^{g/h}(e) + k3 sig^{a/b}(ė)                        (S)
    v_eq = −(b/a) k3⁻¹ sig^{2−a/b}(ė)
           − (bg/ah) k3⁻¹ k2 |e|^{g/h−1} sig^{2−a/b}(ė)                  (47)
    v_r  = −k4 s − k5 sig^{ρ}(s)                                        (47)
    ω̂_j = Ŵ_jᵀ Z(x_j),   x_j = (q_j, q̇_j)                             (47)
    τ   = M (q̈_d + v_eq + v_r − ω̂) + C q̇ + G                          (U)
    Ŵ̇_j = Γ (D_j s_j Z(x_j) − σ Ŵ_j),   D = k3 (a/b) |ė|^{a/b−1}       (A)

Where each line comes from:

- **From eq. (47)**: the two terms of v_eq, written in (47) as
  ``(b/a) M k3⁻¹ sig^{2−a/b}(ṡ1)`` and
  ``(bg/ah) M k3⁻¹ k2 diag(|s1|^{g/h−1}) sig^{2−a/b}(ṡ1)``; the reaching law
  ``−M (k4 s2 + k5 sgn^{2l−1}(s2))``; the network output ``Ŵᵀ Z``; the
  values k2 = 0.001, k3 = 0.15, k4 = 50, a = 0.9, b = 0.5, g = 0.6, h = 0.2,
  and Γ1 = Γ2 = 10·I₁₆ (one 16-node network per joint).
- **Reconstruction choices** (docs/paper-notes.md reads the two terms as those of the
  fast non-singular terminal surface (S), with 1 < a/b = 1.8 < 2 and
  g/h = 3 > a/b):
  * (S) itself: it is the surface whose equivalent control is exactly the two
    terms of v_eq (ṡ = D (ë − v_eq) when ë = q̈ − q̈_d).
  * (U) is a static torque law. Eq. (47) gives τ̇ (a torque-rate law with
    k1 = diag[100, 5] in ``M k1 ẋ_d − M k1 M⁻¹ τ``); that layer needs q̈ and
    is not reconstructed, so **k1 has no place here and is not a gain**. The
    model terms M, C, G are known to the controller, as they are to B-FTTC,
    so the comparison is on the handling of ω only.
  * k5 = 5 and ρ = 2l − 1 = 0.2 (l = 0.6): the text gives neither k5 nor l.
    With ρ = 0.5 (l = 0.75) the baseline does not bring |e| under 1e-3 rad
    within 40 s on the paper's case, so it would be no competitor at the
    convergence tolerance used here; with ρ = 0.1 it converges as fast but
    its chattering index is more than ten times larger. ``ftdo reproduce``
    runs all three and reports them.
  * The network: Gaussian nodes Z_i(x) = exp(−‖x − c_i‖² / w²) on a 4 × 4 grid
    of centres c_i over [−1.5, 1.5]² rad × rad/s (the reference q_d = [sin t,
    cos t] moves on the unit circle of (q_j, q̇_j)), width w = 1, Ŵ(0) = 0.
    Its output estimates ω (rad/s²), so it is reported as ``omega_hat``.
  * (A) is the adaptation law that cancels the weight-error term of
    V = ½ sᵀs + ½ Σ_j W̃_jᵀ Γ⁻¹ W̃_j along ṡ = D (v_r + ω − ω̂), plus the
    σ-modification leak σ = 0.01 that keeps Ŵ bounded (ε-modification and
    projection are the usual alternatives).

Every fractional power goes through :func:`ftdo_jax.powers.sig` with the
loop's ``eps``; |x|^p is written sig^p(|x|).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.arm import coriolis_matrix, gravity_vector, mass_matrix
from ftdo_jax.controllers.base import Controller
from ftdo_jax.errors import ConfigError
from ftdo_jax.powers import sig
from ftdo_jax.reference import reference_derivatives


@pytree_dataclass(static=("nodes",))
class NSTSMCGains:
    """Gains of the NSTSMC baseline; paper values where eq. (47) gives them.

    Leaves (a scalar or one value per joint, broadcast):
      k2, k3: surface gains of (S) (paper: diag[0.001, 0.001], diag[0.15, 0.15]).
      k4: linear reaching gain (paper: diag[50, 50]).
      k5, rho: power reaching term k5 sig^ρ(s), ρ = 2l − 1 (not in the text).
      a, b, g, h: surface exponents a/b ∈ (1, 2), g/h > a/b (paper: 0.9, 0.5,
        0.6, 0.2).
      gamma: adaptation gain, Γ = γ I (paper: 10).
      sigma: σ-modification leak of (A) (not in the text).
      rbf_span: centres cover [−span, span]² in (q_j, q̇_j) [rad, rad/s].
      rbf_width: Gaussian width w.

    Static:
      nodes: nodes per joint, a perfect square (paper: 16).
    """

    k2: tuple = (0.001, 0.001)
    k3: tuple = (0.15, 0.15)
    k4: tuple = (50.0, 50.0)
    k5: tuple = (5.0, 5.0)
    rho: float = 0.2
    a: float = 0.9
    b: float = 0.5
    g: float = 0.6
    h: float = 0.2
    gamma: float = 10.0
    sigma: float = 0.01
    rbf_span: float = 1.5
    rbf_width: float = 1.0
    nodes: int = 16

    def for_joints(self, n_joints: int) -> "NSTSMCGains":
        """These gains on ``n_joints`` joints, by the rule of :func:`ftdo_jax.gains.per_joint`."""
        import dataclasses

        from ftdo_jax.gains import per_joint

        kw = {f.name: per_joint(getattr(self, f.name), n_joints)
              for f in dataclasses.fields(self) if f.name != "nodes"}
        return dataclasses.replace(self, **kw)


POSITIVE = ("k2", "k3", "k4", "k5", "rho", "a", "b", "g", "h", "gamma", "rbf_span", "rbf_width")


def validate_nstsmc_gains(gains: NSTSMCGains) -> NSTSMCGains:
    """Check what (S) and (A) need; ConfigError naming the field (concrete values only)."""
    nodes = gains.nodes
    ok = isinstance(nodes, (int, float, np.integer)) and not isinstance(nodes, bool) \
        and float(nodes).is_integer() and nodes > 0
    side = math.isqrt(int(nodes)) if ok else 0
    if side < 2 or side * side != nodes:
        raise ConfigError("gains.nodes", nodes, "must be a perfect square >= 4 (e.g. 16)")
    vals = {}
    for name in (*POSITIVE, "sigma"):
        try:
            vals[name] = np.asarray(getattr(gains, name), dtype=float)
        except Exception:  # traced
            return gains
        bad = np.any(vals[name] < 0) if name == "sigma" else np.any(vals[name] <= 0)
        if not np.all(np.isfinite(vals[name])) or bad:
            raise ConfigError(f"gains.{name}", getattr(gains, name),
                              "must be >= 0" if name == "sigma" else "must be > 0")
    ab, gh = vals["a"] / vals["b"], vals["g"] / vals["h"]
    if not (np.all(ab > 1) and np.all(ab < 2)):
        raise ConfigError("gains.a", gains.a, f"a/b must lie in (1, 2), got {ab}")
    if not np.all(gh > ab):
        raise ConfigError("gains.g", gains.g, f"g/h must exceed a/b = {ab}, got {gh}")
    return gains


def rbf_centres(gains):
    """Grid of centres, shape (nodes, 2), over [−span, span]²."""
    side = math.isqrt(int(gains.nodes))
    axis = jnp.linspace(-1.0, 1.0, side) * gains.rbf_span
    c1, c2 = jnp.meshgrid(axis, axis, indexing="ij")
    return jnp.stack([c1.ravel(), c2.ravel()], axis=-1)


def rbf_features(q, dq, gains):
    """Z(x_j) for each joint, x_j = (q_j, q̇_j); shape (n, nodes)."""
    x = jnp.stack([q, dq], axis=-1)  # (n, 2)
    d2 = jnp.sum((x[:, None, :] - rbf_centres(gains)[None, :, :]) ** 2, axis=-1)
    return jnp.exp(-d2 / gains.rbf_width**2)


def sliding_surface(e, de, gains, eps):
    """s of (S): e + k2 sig^{g/h}(e) + k3 sig^{a/b}(ė), shape (n,)."""
    return e + gains.k2 * sig(e, gains.g / gains.h, eps) + gains.k3 * sig(de, gains.a / gains.b, eps)


def equivalent_acceleration(e, de, gains, eps):
    """v_eq of eq. (47): the ë that makes ṡ = 0 (the two M k3⁻¹ terms)."""
    ab, gh = gains.a / gains.b, gains.g / gains.h
    p = sig(de, 2.0 - ab, eps)
    abs_e_pow = sig(jnp.abs(e), gh - 1.0, eps)
    return -(gains.b / gains.a) / gains.k3 * p - (
        (gains.b * gains.g) / (gains.a * gains.h) / gains.k3 * gains.k2 * abs_e_pow * p
    )


def reaching_acceleration(s, gains, eps):
    """v_r of eq. (47): −k4 s − k5 sig^ρ(s)."""
    return -gains.k4 * s - gains.k5 * sig(s, gains.rho, eps)


def surface_gain(de, gains, eps):
    """D = k3 (a/b) |ė|^{a/b−1} ≥ 0, with ṡ = D (ë − v_eq)."""
    ab = gains.a / gains.b
    return gains.k3 * ab * sig(jnp.abs(de), ab - 1.0, eps)


def weight_rate(W, Z, s, D, gains):
    """Ŵ̇ of (A): Γ (D_j s_j Z_j − σ Ŵ_j), shape (n, nodes)."""
    return gains.gamma * ((D * s)[:, None] * Z - gains.sigma * W)


def _init(gains, q0, dq0):
    q0 = jnp.asarray(q0)
    return jnp.zeros((q0.shape[0], int(gains.nodes)), dtype=q0.dtype)


def _law(t, q, dq, W, gains, model, reference, eps):
    qd, vd, ad = reference_derivatives(reference, t)
    e, de = q - qd, dq - vd
    s = sliding_surface(e, de, gains, eps)
    Z = rbf_features(q, dq, gains)
    omega_hat = jnp.sum(W * Z, axis=-1)
    acc = ad + equivalent_acceleration(e, de, gains, eps) + reaching_acceleration(s, gains, eps)
    acc = acc - omega_hat
    tau = mass_matrix(model, q) @ acc + coriolis_matrix(model, q, dq) @ dq + gravity_vector(model, q)
    dW = weight_rate(W, Z, s, surface_gain(de, gains, eps), gains)
    return tau, dW, omega_hat


NSTSMC = Controller(
    "nstsmc", NSTSMCGains, _init, _law,
    "adaptive NSTSMC with an RBF network, ref. [21] eq. (47), reconstructed (docs/paper-notes.md)",
    validate_nstsmc_gains,
)

__all__ = ["NSTSMC", "NSTSMCGains", "rbf_centres", "rbf_features", "sliding_surface",
           "equivalent_acceleration", "reaching_acceleration", "surface_gain", "weight_rate",
           "validate_nstsmc_gains"]
