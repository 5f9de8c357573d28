"""Backstepping fixed-time tracking control, eqs. (13)–(21) and (38).

    e1 = x − x_d                                                  (13)
    α_v = v_d − α sig^{2−m/n}(e1) − β sig^{m/n}(e1) − k0 e1       (15)
    e2 = v − α_v                                                  (19)
    τ = M[−k1 e2 − α sig^{2−m/n}(e2) − β sig^{m/n}(e2) + α̇_v − ω̂] + C v + G
                                                              (21), (38)

with ω̂ = 0 in eq. (21) and the FTDO's estimate in eq. (38) (docs/paper-notes.md
erratum 2: the text's −ω̃ must be −ω̂). α̇_v is the exact derivative of eq.
(15) along the motion, by forward-mode autodiff of α_v(t, q) with tangent
(1, q̇), so it goes through the same signed powers and ``eps``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ftdo_jax.arm import inverse_dynamics, mass_matrix, solve_small
from ftdo_jax.controllers.base import Controller
from ftdo_jax.gains import Gains
from ftdo_jax.observer import observer_error, observer_estimate, observer_init, observer_rate
from ftdo_jax.powers import sig_powers


def tracking_error(t, q, reference):
    """e1 = x − x_d, eq. (13)."""
    return q - reference(t)


def kinematic_law(t, q, gains, reference, eps):
    """α_v of eq. (15), shape (n,)."""
    qd, vd = jax.jvp(reference, (t,), (jnp.ones_like(t),))
    e1 = q - qd
    hi, lo = sig_powers(e1, (2.0 - gains.mn, gains.mn), eps)
    return vd - gains.alpha * hi - gains.beta * lo - gains.k0 * e1


def kinematic_law_and_rate(t, q, dq, gains, reference, eps):
    """(α_v, α̇_v): eq. (15) and its derivative along (1, q̇)."""
    return jax.jvp(
        lambda s, x: kinematic_law(s, x, gains, reference, eps),
        (t, q),
        (jnp.ones_like(t), dq),
    )


def backstepping_acceleration(e2, dalpha_v, omega_hat, gains, eps):
    """The bracket of eq. (38): −k1 e2 − α sig^{2−m/n}(e2) − β sig^{m/n}(e2) + α̇_v − ω̂."""
    hi, lo = sig_powers(e2, (2.0 - gains.mn, gains.mn), eps)
    return -gains.k1 * e2 - gains.alpha * hi - gains.beta * lo + dalpha_v - omega_hat


def backstepping_torque(model, q, dq, e2, dalpha_v, omega_hat, gains, eps):
    """τ of eq. (38) (eq. (21) when ω̂ = 0)."""
    return inverse_dynamics(model, q, dq, backstepping_acceleration(e2, dalpha_v, omega_hat,
                                                                   gains, eps))


def _bfttc_init(gains, q0, dq0):
    return ()


def _bfttc_accel(t, q, dq, cstate, gains, model, reference, eps):
    alpha_v, dalpha_v = kinematic_law_and_rate(t, q, dq, gains, reference, eps)
    omega_hat = jnp.zeros_like(dq)
    return backstepping_acceleration(dq - alpha_v, dalpha_v, omega_hat, gains, eps), (), omega_hat


def _bfttc_law(t, q, dq, cstate, gains, model, reference, eps):
    acc, dc, omega_hat = _bfttc_accel(t, q, dq, cstate, gains, model, reference, eps)
    return inverse_dynamics(model, q, dq, acc), dc, omega_hat


def _bfttc_ftdo_init(gains, q0, dq0):
    return observer_init(dq0)


def _bfttc_ftdo_accel(t, q, dq, gamma, gains, model, reference, eps):
    """Eq. (38)'s bracket and the observer rate of eq. (31). With τ from eq. (38),
    M⁻¹(τ − C v − G) of eq. (31) is the bracket itself, exactly (same model)."""
    alpha_v, dalpha_v = kinematic_law_and_rate(t, q, dq, gains, reference, eps)
    omega_hat = observer_estimate(observer_error(dq, gamma), gains, eps)
    acc = backstepping_acceleration(dq - alpha_v, dalpha_v, omega_hat, gains, eps)
    return acc, observer_rate(acc, omega_hat), omega_hat


def _bfttc_ftdo_law(t, q, dq, gamma, gains, model, reference, eps):
    acc, dgamma, omega_hat = _bfttc_ftdo_accel(t, q, dq, gamma, gains, model, reference, eps)
    return inverse_dynamics(model, q, dq, acc), dgamma, omega_hat


BFTTC = Controller(
    "bfttc", Gains, _bfttc_init, _bfttc_law,
    "B-FTTC without observer, eqs. (15), (19), (21)", accel=_bfttc_accel,
)
def _ftdo_torque_feedback(dgamma, model, q, dtau):
    """Γ̇ of eq. (31) with the applied torque τ + Δτ: Γ̇ + M⁻¹Δτ."""
    return dgamma + solve_small(mass_matrix(model, q), dtau)


BFTTC_FTDO = Controller(
    "bfttc_ftdo", Gains, _bfttc_ftdo_init, _bfttc_ftdo_law,
    "B-FTTC with FTDO compensation, eqs. (15), (19), (31), (38)", accel=_bfttc_ftdo_accel,
    torque_feedback=_ftdo_torque_feedback,
)
