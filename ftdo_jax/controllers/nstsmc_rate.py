"""NSTSMC as eq. (47) writes it: a torque-rate law with τ in the controller state.

Eq. (47) of the paper (the comparison controller of ref. [21]) gives τ̇, not τ:

    τ̇ = M ẍ_d + M k1 ẋ_d − M (Q̇ + k1 M⁻¹) τ + Ŵᵀ Z
         − (b/a) M k3⁻¹ sig^{2−a/b}(ṡ1)
         − (bg/ah) M k3⁻¹ k2 diag(|s1|^{g/h−1}) sig^{2−a/b}(ṡ1)
         − M (k4 s2 + k5 sig^{2l−1}(s2))                                  (47)

Terms, and where each comes from (e = q − q_d, all gains diagonal, per joint):

- **Q = M⁻¹**, so Q̇ = −M⁻¹ Ṁ M⁻¹ and −M Q̇ τ = Ṁ M⁻¹ τ (Ṁ along q̇ by
  forward-mode autodiff of M(q)). With y = M⁻¹ τ the model's input
  acceleration, M (ẏ + k1 y) = τ̇ + M Q̇ τ + M k1 M⁻¹ τ, which is why the
  text's bracket holds both Q̇ and k1 M⁻¹.
- **x = q̇, x_d = q̇_d** (the text does not say what x is). Then M ẍ_d = M q⃛_d
  and M k1 ẋ_d = M k1 q̈_d, and every term has the unit of τ̇ (N m/s) with k1
  in 1/s. Reading x = q instead leaves M ẍ_d in N m, the unit of τ.
- **s1 = ė + k1 e** (not written in the text): the surface whose second
  derivative, s̈1 = e⃛ + k1 ë, holds exactly the four model terms above:
  with q̈ = y + F, F = −M⁻¹(C q̇ + G) + ω, eq. (47) gives
  s̈1 = v_eq + v_r + M⁻¹ Ŵᵀ Z + Φ,  Φ = Ḟ + k1 F        (:func:`filtered_error`).
- **s2 = s1 + k2 sig^{g/h}(s1) + k3 sig^{a/b}(ṡ1)**, the fast non-singular
  terminal surface of docs/paper-notes.md, one derivative higher than in the
  static reading (:mod:`ftdo_jax.controllers.nstsmc`): the two M k3⁻¹ terms
  of (47) are its equivalent control v_eq (:func:`equivalent_acceleration`
  of (s1, ṡ1)), and −k4 s2 − k5 sig^{2l−1}(s2) its reaching term v_r.
- **Ŵᵀ Z** enters τ̇ unscaled (N m/s), as written: one 16-node RBF network
  per joint with Γ1 = Γ2 = 10·I₁₆, for the part of −M Φ the law does not
  write out.
- **Values from the text**: k1 = diag[100, 5], k2 = diag[0.001, 0.001],
  k3 = diag[0.15, 0.15], k4 = diag[50, 50], a = 0.9, b = 0.5, g = 0.6,
  h = 0.2, Γ = 10·I₁₆, 16 nodes.

Values and choices the text does not give:

- **ṡ1 needs q̈**, which the controller does not measure: it uses the model's
  acceleration q̈_m = M⁻¹(τ − C q̇ − G) at its own τ (exact up to ω), so
  ṡ1 = (q̈_m − q̈_d) + k1 ė (:func:`model_acceleration`).
- **What the network is left with** (``compensation``, static): eq. (47)
  writes no C and no G, so read literally (``"network"``) the network must
  supply −M Φ whole, gravity times k1 = 100 included. By default
  (``"model"``) the law also subtracts M Φ_m, Φ_m = Ḟ_m + k1 F_m with
  F_m = −M⁻¹(C q̇ + G) and Ḟ_m along (q̇, q̈_m) (:func:`model_compensation`),
  as the static reading knows M, C and G: the network is left with the part
  due to ω. The sliding variable then obeys
  ṡ2 = D (−k4 s2 − k5 sig^ρ(s2) + M⁻¹ŴᵀZ + Φ − Φ_law) + ω (1 + k2 (g/h)|s1|^{g/h−1}),
  D = k3 (a/b)|ṡ1|^{a/b−1}, Φ = Ḟ_m + k1 (F_m + ω), Φ_law = Φ_m (0 for
  ``"network"``); the last term is the ω that q̈_m misses, outside the
  reaching term (checked along a rollout in tests/test_nstsmc_rate.py).
- **k5 = 5, ρ = 2l − 1 = 0.2** (l = 0.6), as in the static reading, so that the
  two readings differ only in the torque-rate layer.
- **τ(0) = G(q(0))** (``tau0 = "gravity"``): the torque that holds the arm at
  rest at q(0), where eq. (46) starts it (q̇(0) = 0); ``tau0 = "zero"`` starts
  from τ(0) = 0, the arm falling under gravity at first.
- **Network**: Gaussian nodes on a 4 × 4 grid over [−1.5, 1.5]² in
  (q_j, q̇_j), width 1, Ŵ(0) = 0, as in the static reading; the plain update
  of RBF sliding-mode designs, Ŵ̇_j = −Γ (s2_j Z_j + σ Ŵ_j), with the
  σ-modification leak σ = 0.01 of the static reading. The update a Lyapunov
  function V = ½ s2ᵀs2 + ½ Σ W̃ᵀΓ⁻¹W̃ suggests, −Γ (M⁻¹ D s2)_j Z_j, is stiff
  at the start (s2(0) = −571, D(0) = 10.7 on the paper's case, from
  s1(0) = 19 and ṡ1(0) = −100).

``omega_hat`` is reported as zeros: the network works at torque-rate level,
not on the ω of eq. (10). The controller state is :class:`RateState`
(τ − τ(0), Ŵ, q(0)). Every fractional power goes through
:func:`ftdo_jax.powers.sig` with the loop's ``eps``.

On the paper's case (``ftdo reproduce``) this reading brings both joints
within 0.1 rad but not within 1e-2 rad: see docs/reproduce.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.arm import coriolis_matrix, gravity_vector, mass_matrix, matvec, solve_small
from ftdo_jax.controllers.base import Controller
from ftdo_jax.controllers.nstsmc import (
    equivalent_acceleration,
    rbf_features,
    reaching_acceleration,
    sliding_surface,
    validate_nstsmc_gains,
)
from ftdo_jax.errors import ConfigError

TAU0_CHOICES = ("gravity", "zero")
COMPENSATION_CHOICES = ("model", "network")


@pytree_dataclass(static=("nodes", "tau0", "compensation"))
class NSTSMCRateGains:
    """Gains of the torque-rate NSTSMC, eq. (47); paper values where it gives them.

    Leaves (a scalar or one value per joint, broadcast):
      k1: filtered-error gain of s1 = ė + k1 e [1/s] (paper: diag[100, 5]).
      k2, k3: gains of s2 (paper: diag[0.001, 0.001], diag[0.15, 0.15]).
      k4: linear reaching gain (paper: diag[50, 50]).
      k5, rho: power reaching term k5 sig^ρ(s2), ρ = 2l − 1 (not in the text: 5, 0.2).
      a, b, g, h: exponents, a/b ∈ (1, 2), g/h > a/b (paper: 0.9, 0.5, 0.6, 0.2).
      gamma: adaptation gain, Γ = γ I (paper: 10).
      sigma: σ-modification leak (not in the text: 0.01).
      rbf_span, rbf_width: RBF centres over [−span, span]² in (q_j, q̇_j), width.

    Static:
      nodes: nodes per joint, a perfect square (paper: 16).
      tau0: τ(0), "gravity" (G(q(0)), the arm held at rest) or "zero".
      compensation: "model" (the law also cancels −M Φ_m, the model's part of
        Φ, and the network is left with the part due to ω) or "network" (eq.
        (47) literally: the network is all the law has for C, G and ω).
    """

    k1: tuple = (100.0, 5.0)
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
    tau0: str = "gravity"
    compensation: str = "model"

    def for_joints(self, n_joints: int) -> "NSTSMCRateGains":
        """These gains on ``n_joints`` joints, by the rule of :func:`ftdo_jax.gains.per_joint`
        (k1 = (100, 5) becomes (100, 5, 5) on three joints)."""
        from ftdo_jax.gains import per_joint

        kw = {f.name: per_joint(getattr(self, f.name), n_joints)
              for f in dataclasses.fields(self) if f.name not in ("nodes", "tau0", "compensation")}
        return dataclasses.replace(self, **kw)


class RateState(NamedTuple):
    """Controller state (the engine integrates each field with its rate).

    Attributes:
      dtau: (n,) τ − τ(0) [N m], the integral of eq. (47).
      W: (n, nodes) RBF weights Ŵ.
      q0: (n,) the initial angles (rate 0), so that τ(0) = G(q(0)) can be
        formed with the controller's model, which ``init`` does not receive.
    """

    dtau: Any
    W: Any
    q0: Any


def validate_nstsmc_rate_gains(gains: NSTSMCRateGains) -> NSTSMCRateGains:
    """The static reading's checks, plus k1 > 0 and tau0; ConfigError naming the field."""
    validate_nstsmc_gains(gains)
    if gains.tau0 not in TAU0_CHOICES:
        raise ConfigError("gains.tau0", gains.tau0, f"allowed: {', '.join(TAU0_CHOICES)}")
    if gains.compensation not in COMPENSATION_CHOICES:
        raise ConfigError("gains.compensation", gains.compensation,
                          f"allowed: {', '.join(COMPENSATION_CHOICES)}")
    try:
        k1 = np.asarray(gains.k1, dtype=float)
    except Exception:  # traced
        return gains
    if not np.all(np.isfinite(k1)) or np.any(k1 <= 0):
        raise ConfigError("gains.k1", gains.k1, "must be > 0")
    return gains


def reference_jets(reference, t):
    """(q_d, q̇_d, q̈_d, q⃛_d) at time t, by nested forward-mode autodiff."""
    t = jnp.asarray(t)
    one = jnp.ones_like(t)

    def d1(s):
        return jax.jvp(reference, (s,), (one,))

    def d2(s):
        return jax.jvp(d1, (s,), (one,))

    ((qd, vd), (_, ad)), ((_, _), (_, jd)) = jax.jvp(d2, (t,), (one,))
    return qd, vd, ad, jd


def model_acceleration(model, q, dq, tau):
    """q̈ of the controller's model at its own τ: M⁻¹(τ − C q̇ − G), shape (n,)."""
    rhs = tau - matvec(coriolis_matrix(model, q, dq), dq) - gravity_vector(model, q)
    return solve_small(mass_matrix(model, q), rhs)


def model_drift(model, q, dq):
    """F_m = −M⁻¹(C q̇ + G), the model's acceleration at zero torque, shape (n,)."""
    return model_acceleration(model, q, dq, jnp.zeros_like(q))


def model_compensation(model, q, dq, ddq_m, k1):
    """Φ_m = Ḟ_m + k1 F_m, the model's part of Φ; Ḟ_m along (q̇, q̈_m) by autodiff."""
    F, dF = jax.jvp(lambda x, v: model_drift(model, x, v), (q, dq), (dq, ddq_m))
    return dF + k1 * F


def filtered_error(e, de, k1):
    """s1 = ė + k1 e, shape (n,) (its derivative ṡ1 = ë + k1 ė, same function)."""
    return de + k1 * e


def mass_rate_term(model, q, dq, y):
    """−M Q̇ τ = Ṁ M⁻¹ τ = Ṁ y, with Ṁ = dM/dt along q̇ (Q = M⁻¹)."""
    _, dM = jax.jvp(lambda x: mass_matrix(model, x), (q,), (dq,))
    return matvec(dM, y)


def torque_rate(M, ddd_qd, dd_qd, y, k1, v_eq, v_r, mdot_y, net):
    """τ̇ of eq. (47): M (q⃛_d + k1 q̈_d − k1 M⁻¹τ + v_eq + v_r) − M Q̇ τ + Ŵᵀ Z."""
    return matvec(M, ddd_qd + k1 * dd_qd - k1 * y + v_eq + v_r) + mdot_y + net


def rate_weight_rate(W, Z, s2, gains):
    """Ŵ̇_j = −Γ (s2_j Z_j + σ Ŵ_j), shape (n, nodes)."""
    return -gains.gamma * (s2[:, None] * Z + gains.sigma * W)


def initial_torque(model, q0, gains):
    """τ(0): G(q(0)) of the model for ``tau0 = "gravity"``, zeros for "zero"."""
    return jnp.zeros_like(q0) if gains.tau0 == "zero" else gravity_vector(model, q0)


def applied_torque(state, gains, model):
    """τ = τ(0) + ∫ τ̇ dt, the torque the controller applies, shape (n,)."""
    return initial_torque(model, state.q0, gains) + state.dtau


def _init(gains, q0, dq0):
    q0 = jnp.asarray(q0)
    return RateState(jnp.zeros_like(q0), jnp.zeros((q0.shape[0], int(gains.nodes)),
                                                   dtype=q0.dtype), q0)


def _law(t, q, dq, state, gains, model, reference, eps):
    qd, vd, ad, jd = reference_jets(reference, t)
    tau, W = applied_torque(state, gains, model), state.W
    M = mass_matrix(model, q)
    y = solve_small(M, tau)
    e, de = q - qd, dq - vd
    ddq_m = model_acceleration(model, q, dq, tau)
    dde = ddq_m - ad
    s1, ds1 = filtered_error(e, de, gains.k1), filtered_error(de, dde, gains.k1)
    s2 = sliding_surface(s1, ds1, gains, eps)
    Z = rbf_features(q, dq, gains)
    net = jnp.sum(W * Z, axis=-1)
    v_eq = equivalent_acceleration(s1, ds1, gains, eps)
    v_r = reaching_acceleration(s2, gains, eps)
    if gains.compensation == "model":
        net = net - matvec(M, model_compensation(model, q, dq, ddq_m, gains.k1))
    dtau = torque_rate(M, jd, ad, y, gains.k1, v_eq, v_r, mass_rate_term(model, q, dq, y), net)
    dW = rate_weight_rate(W, Z, s2, gains)
    return tau, RateState(dtau, dW, jnp.zeros_like(state.q0)), jnp.zeros_like(dq)


NSTSMC_RATE = Controller(
    "nstsmc_rate", NSTSMCRateGains, _init, _law,
    "adaptive NSTSMC with an RBF network, ref. [21] eq. (47) as a torque-rate law",
    validate_nstsmc_rate_gains,
)

__all__ = ["NSTSMC_RATE", "NSTSMCRateGains", "RateState", "applied_torque", "filtered_error",
           "initial_torque", "mass_rate_term",
           "model_acceleration", "rate_weight_rate", "reference_jets", "torque_rate",
           "validate_nstsmc_rate_gains"]
