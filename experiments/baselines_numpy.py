"""Independent NumPy and SciPy implementations of the paper's closed loop.

The benchmark's baselines, and an independent check of the JAX core: the same
B-FTTC + FTDO loop on the paper's case (eqs. (8), (13)–(21), (30)–(31), (38),
(42)–(45), docs/paper-notes.md errata and defaults), written from the equations the way
a user porting the paper's MATLAB would write it:

* ``rollout_numpy``: fixed-step RK4, vectorised over a batch with NumPy
  (arrays of shape (B, 2)), a Python loop over time;
* ``rollout_scipy``: ``scipy.integrate.solve_ivp`` (RK45, adaptive), one
  rollout at a time.

α̇_v is written by hand, analytically (chain rule through eq. (15) and the
signed powers), not by autodiff, so agreement with the core (which takes it by
forward-mode autodiff) checks both.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PaperCase:
    """The paper's case: Table 1 arm, gains of section 5, defaults of docs/paper-notes.md."""

    m1: float = 2.00
    m2: float = 0.85
    l1: float = 0.35
    l2: float = 0.31
    I1: float = 0.06125
    I2: float = 0.02042125
    r1: float = 0.175
    r2: float = 0.155
    g: float = 9.81
    k0: float = 0.5
    k1: float = 15.0
    alpha: float = 20.0
    beta: float = 5.0
    kappa1: tuple = (35.0, 35.0)
    kappa2: tuple = (4.0, 4.0)
    kappa3: tuple = (5.0, 5.0)
    kappa4: tuple = (100.0, 1000.0)
    alpha1: float = 0.6
    beta1: float = 2.0
    m: int = 9
    n: int = 13
    # q_d(t) = offset + amp sin(freq t + phase); f(t) = famp sin(ffreq t + fphase)
    ref_amp: tuple = (1.0, 1.0)
    ref_freq: tuple = (1.0, 1.0)
    ref_phase: tuple = (0.0, np.pi / 2)
    ref_offset: tuple = (0.0, 0.0)
    f_amp: tuple = (0.2, 0.2)
    f_freq: tuple = (1.0, 1.0)
    f_phase: tuple = (0.0, np.pi / 2)
    eps: float = 1e-4

    @classmethod
    def from_core(cls, arm=None, gains=None, eps: float = 1e-4) -> "PaperCase":
        """The case of a ``TwoLinkArm`` and ``Gains`` (numbers copied, nothing shared)."""
        kw = {"eps": float(eps)}
        for obj in (arm, gains):
            if obj is None:
                continue
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                kw[f.name] = (int(v) if f.name in ("m", "n")
                              else tuple(np.asarray(v, float).tolist()) if np.ndim(v)
                              else float(v))
        return cls(**kw)


# ------------------------------------------------------------ signed powers


def sig(x, p, eps):
    """sig^p(x) = sign(x)|x|^p; for eps > 0 the C¹ form a·x + b·x|x| on |x| < eps."""
    ax = np.abs(x)
    if eps == 0.0:
        return np.sign(x) * ax**p
    a = (2.0 - p) * eps ** (p - 1.0)
    b = (p - 1.0) * eps ** (p - 2.0)
    out = np.sign(x) * np.maximum(ax, eps) ** p
    return np.where(ax >= eps, out, a * x + b * x * ax)


def dsig(x, p, eps):
    """d sig^p(x)/dx = p|x|^(p−1); a + 2b|x| inside |x| < eps; 0 at x = 0 when eps = 0."""
    ax = np.abs(x)
    if eps == 0.0:
        safe = np.where(ax > 0, ax, 1.0)
        return np.where(ax > 0, p * safe ** (p - 1.0), 0.0)
    a = (2.0 - p) * eps ** (p - 1.0)
    b = (p - 1.0) * eps ** (p - 2.0)
    return np.where(ax >= eps, p * np.maximum(ax, eps) ** (p - 1.0), a + 2.0 * b * ax)


# ------------------------------------------------------------ arm, eqs. (42)–(45)


def arm_terms(c: PaperCase, q, dq):
    """M entries (m11, m12, m22), C q̇, G and J of the two-link arm; q, dq (..., 2)."""
    q1, q2 = q[..., 0], q[..., 1]
    c2, s2 = np.cos(q2), np.sin(q2)
    m11 = (c.m1 * c.r1**2 + c.m2 * (c.l1**2 + c.r2**2 + 2 * c.l1 * c.r2 * c2) + c.I1 + c.I2)
    m12 = c.m2 * (c.r2**2 + c.l1 * c.r2 * c2) + c.I2
    m22 = c.m2 * c.r2**2 + c.I2 + 0 * c2
    h = c.m2 * c.l1 * c.r2 * s2
    cv = np.stack([-h * dq[..., 1] * dq[..., 0] - h * (dq[..., 0] + dq[..., 1]) * dq[..., 1],
                   h * dq[..., 0] * dq[..., 0]], axis=-1)
    c1, c12 = np.cos(q1), np.cos(q1 + q2)
    s1, s12 = np.sin(q1), np.sin(q1 + q2)
    g2 = c.m2 * c.r2 * c.g * c12
    grav = np.stack([(c.m1 * c.r1 + c.m2 * c.l1) * c.g * c1 + g2, g2], axis=-1)  # erratum 1
    jac = ((-(c.l1 * s1 + c.l2 * s12), -c.l2 * s12), (c.l1 * c1 + c.l2 * c12, c.l2 * c12))
    return (m11, m12, m22), cv, grav, jac


def solve_m(mm, b):
    """M⁻¹ b for the symmetric 2×2 M = [[m11, m12], [m12, m22]]."""
    m11, m12, m22 = mm
    det = m11 * m22 - m12 * m12
    return np.stack([(m22 * b[..., 0] - m12 * b[..., 1]) / det,
                     (m11 * b[..., 1] - m12 * b[..., 0]) / det], axis=-1)


def mul_m(mm, x):
    m11, m12, m22 = mm
    return np.stack([m11 * x[..., 0] + m12 * x[..., 1], m12 * x[..., 0] + m22 * x[..., 1]], axis=-1)


# ------------------------------------------------------------ closed loop


def reference(c: PaperCase, t):
    """q_d, q̇_d, q̈_d of q_d = o + A sin(w t + φ), each (2,)."""
    A, w, p, o = (np.asarray(x, float) for x in (c.ref_amp, c.ref_freq, c.ref_phase, c.ref_offset))
    s, co = np.sin(w * t + p), np.cos(w * t + p)
    return o + A * s, A * w * co, -A * w * w * s


def force(c: PaperCase, t):
    a, w, p = (np.asarray(x, float) for x in (c.f_amp, c.f_freq, c.f_phase))
    return a * np.sin(w * t + p)


def vector_field(c: PaperCase, t, q, dq, gamma):
    """(q̇, q̈, Γ̇) of the closed loop, arrays (..., 2)."""
    hi_p, lo_p = 2.0 - c.m / c.n, c.m / c.n
    eps = c.eps
    qd, vd, ad = reference(c, t)
    e1 = q - qd                                                          # (13)
    de1 = dq - vd
    alpha_v = vd - c.alpha * sig(e1, hi_p, eps) - c.beta * sig(e1, lo_p, eps) - c.k0 * e1  # (15)
    dalpha_v = ad - (c.alpha * dsig(e1, hi_p, eps) + c.beta * dsig(e1, lo_p, eps) + c.k0) * de1
    e2 = dq - alpha_v                                                    # (19)
    E = dq - gamma                                                       # (30)
    k1, k2, k3, k4 = (np.asarray(x, float) for x in (c.kappa1, c.kappa2, c.kappa3, c.kappa4))
    omega_hat = k1 * E + k2 * sig(E, c.alpha1, eps) + k3 * sig(E, c.beta1, eps) + k4 * np.tanh(E)  # (31)
    acc = (-c.k1 * e2 - c.alpha * sig(e2, hi_p, eps) - c.beta * sig(e2, lo_p, eps)
           + dalpha_v - omega_hat)
    mm, cv, grav, jac = arm_terms(c, q, dq)
    tau = mul_m(mm, acc) + cv + grav                                     # (38), erratum 2
    f = force(c, t)
    jtf = np.stack([jac[0][0] * f[0] + jac[1][0] * f[1], jac[0][1] * f[0] + jac[1][1] * f[1]],
                   axis=-1)
    ddq = solve_m(mm, tau - cv - grav - jtf)                             # (8)
    dgamma = solve_m(mm, tau - cv - grav) + omega_hat                    # (31)
    return dq, ddq, dgamma


def rollout_numpy(c: PaperCase, q0, dq0=None, *, t_final: float, dt: float = 1e-3):
    """Fixed-step RK4 over a batch; q0 (B, 2). Returns the final (q, q̇, Γ), each (B, 2)."""
    q = np.array(q0, dtype=float, ndmin=2)
    dq = np.zeros_like(q) if dq0 is None else np.array(dq0, dtype=float, ndmin=2)
    gamma = dq.copy()  # Γ(0) = q̇(0)
    y = (q, dq, gamma)
    n_steps = int(round(t_final / dt))

    def f(t, y):
        return vector_field(c, t, *y)

    for k in range(n_steps):
        t = k * dt
        k1 = f(t, y)
        k2 = f(t + dt / 2, tuple(a + dt / 2 * b for a, b in zip(y, k1, strict=True)))
        k3 = f(t + dt / 2, tuple(a + dt / 2 * b for a, b in zip(y, k2, strict=True)))
        k4 = f(t + dt, tuple(a + dt * b for a, b in zip(y, k3, strict=True)))
        y = tuple(a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                  for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True))
    return y


def rollout_scipy(c: PaperCase, q0, dq0=None, *, t_final: float, rtol: float = 1e-6,
                  atol: float = 1e-9, method: str = "RK45"):
    """``solve_ivp`` one rollout at a time; q0 (B, 2). Returns final (q, q̇, Γ) and
    the total number of right-hand-side evaluations."""
    from scipy.integrate import solve_ivp

    q0 = np.array(q0, dtype=float, ndmin=2)
    dq0 = np.zeros_like(q0) if dq0 is None else np.array(dq0, dtype=float, ndmin=2)

    def rhs(t, y):
        dq, ddq, dgamma = vector_field(c, t, y[0:2], y[2:4], y[4:6])
        return np.concatenate([dq, ddq, dgamma])

    out, nfev = [], 0
    for i in range(q0.shape[0]):
        y0 = np.concatenate([q0[i], dq0[i], dq0[i]])
        sol = solve_ivp(rhs, (0.0, t_final), y0, method=method, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on sample {i}: {sol.message}")
        out.append(sol.y[:, -1])
        nfev += sol.nfev
    y = np.asarray(out)
    return (y[:, 0:2], y[:, 2:4], y[:, 4:6]), nfev
