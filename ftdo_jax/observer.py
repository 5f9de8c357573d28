"""The fixed-time disturbance observer (FTDO), eqs. (30)–(31).

Its state is Γ (shape (n,)); with E = v − Γ (eq. 30),

    Γ̇ = M⁻¹(τ − C v − G) + ω̂,
    ω̂ = κ1 E + κ2 sig^{α1}(E) + κ3 sig^{β1}(E) + κ4 tanh(E)      (eq. 31)

so that Ė = ω − ω̂ (eq. 32). κ_i are diagonal (docs/paper-notes.md, erratum 4), stored as
one value per joint. Γ(0) = q̇(0) (docs/paper-notes.md, "Where the paper is silent"), so E(0) = 0, ω̂(0) = 0.
"""

from __future__ import annotations

import jax.numpy as jnp

from ftdo_jax.arm import forward_dynamics
from ftdo_jax.powers import sig_powers


def observer_error(dq, gamma):
    """E = v − Γ, eq. (30)."""
    return dq - gamma


def observer_estimate(E, gains, eps):
    """ω̂ of eq. (31), shape (n,)."""
    p_a, p_b = sig_powers(E, (gains.alpha1, gains.beta1), eps)
    return gains.kappa1 * E + gains.kappa2 * p_a + gains.kappa3 * p_b + gains.kappa4 * jnp.tanh(E)


def nominal_acceleration(model, q, dq, tau):
    """M⁻¹(τ − C v − G) of eq. (31), with the controller's model."""
    return forward_dynamics(model, q, dq, tau)


def observer_rate(nominal_acc, omega_hat):
    """Γ̇ of eq. (31): M⁻¹(τ − C v − G) + ω̂, given M⁻¹(τ − C v − G)
    (:func:`nominal_acceleration`; for the computed-torque law of eq. (38) it is
    eq. (38)'s bracket, exactly)."""
    return nominal_acc + omega_hat


def observer_init(dq0):
    """Γ(0) = q̇(0), so that E(0) = 0 (docs/paper-notes.md, "Where the paper is silent")."""
    return jnp.asarray(dq0)
