"""The benchmark's Numba reference: the nominal closed loop as a Numba kernel.

What a performance-minded Python user writes for the loop of
:mod:`experiments.c_ref`: scalar code per sample compiled with
``numba.njit(fastmath=True, parallel=True)``, the samples spread over the
threads with ``numba.prange`` and each sample's time loop inside, the
sample-independent q_d, q̇_d, q̈_d and force tabulated once per run
(:func:`experiments.c_ref.reference_table`). The arithmetic is that of the C
kernel: the library's regularised signed power (one ``log|x|`` per variable),
α̇_v by hand, q̈ = a − M⁻¹Jᵀf and Γ̇ = a + ω̂ with the controller's model equal
to the plant, the divergence freeze.

The kernel compiles on first call (compile time apart in ``ftdo bench``);
:func:`unavailable` says so when numba is not installed.
"""

from __future__ import annotations

import functools
import importlib.util
import math

import numpy as np
from ftdo_jax.experiments.c_ref import initial_state, kernel_constants, reference_table

#: LLVM's fast-math flags of ``fastmath=True`` but ``nnan`` and ``ninf``, under
#: which the divergence test (a state that leaves the finite numbers) would be
#: folded away.
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


def unavailable() -> str | None:
    """Why the Numba reference cannot run here, or None."""
    if importlib.util.find_spec("numba") is None:
        return "numba is not installed: pip install 'ftdo-jax[bench]'"
    return None


def _make_kernel():
    """The compiled kernel ``step_all(kc, table, state, dt)`` (state (7, B), in place)."""
    import numba

    jit = functools.partial(numba.njit, fastmath=FASTMATH, cache=False)

    @jit
    def sig_pair(kc, x):
        # (sig^hi, sig^lo, d sig^hi, d sig^lo), hi = 2 - lo: one log, one exp
        hi, lo, a_hi, b_hi, a_lo, b_lo, eps = kc[21], kc[22], kc[23], kc[24], kc[25], kc[26], kc[33]
        ax = abs(x)
        if ax >= eps:
            plo = math.exp(lo * math.log(ax))
            r = 1.0 / plo
            sx = math.copysign(1.0, x)
            return sx * ax * ax * r, sx * plo, hi * ax * r, lo * plo / ax
        return (a_hi * x + b_hi * x * ax, a_lo * x + b_lo * x * ax,
                a_hi + 2.0 * b_hi * ax, a_lo + 2.0 * b_lo * ax)

    @jit
    def sig_obs(kc, x):
        pa, pb, a_pa, b_pa, a_pb, b_pb, eps = kc[27], kc[28], kc[29], kc[30], kc[31], kc[32], kc[33]
        ax = abs(x)
        if ax >= eps:
            lg = math.log(ax)
            sx = math.copysign(1.0, x)
            return sx * math.exp(pa * lg), sx * math.exp(pb * lg)
        return a_pa * x + b_pa * x * ax, a_pb * x + b_pb * x * ax

    @jit
    def joint(kc, j, row, q, v, gm):
        k0, k1, alpha, beta = kc[9], kc[10], kc[11], kc[12]
        e1 = q - row[j]
        de1 = v - row[2 + j]
        sh, sl, dh, dl = sig_pair(kc, e1)
        alpha_v = row[2 + j] - alpha * sh - beta * sl - k0 * e1
        dalpha_v = row[4 + j] - (alpha * dh + beta * dl + k0) * de1
        e2 = v - alpha_v
        E = v - gm
        sa, sb = sig_obs(kc, E)
        w = kc[13 + j] * E + kc[15 + j] * sa + kc[17 + j] * sb + kc[19 + j] * math.tanh(E)
        s2h, s2l, _, _ = sig_pair(kc, e2)
        return -k1 * e2 - alpha * s2h - beta * s2l + dalpha_v - w, w

    @jit
    def field(kc, row, q1, q2, v1, v2, g1, g2):
        m1, m2, l1, l2, I1, I2, r1, r2 = kc[0], kc[1], kc[2], kc[3], kc[4], kc[5], kc[6], kc[7]
        a1, w1 = joint(kc, 0, row, q1, v1, g1)
        a2, w2 = joint(kc, 1, row, q2, v2, g2)
        s1, c1, s2, c2 = math.sin(q1), math.cos(q1), math.sin(q2), math.cos(q2)
        s12, c12 = s1 * c2 + c1 * s2, c1 * c2 - s1 * s2
        m12 = m2 * (r2 * r2 + l1 * r2 * c2) + I2
        m11 = m1 * r1 * r1 + m2 * (l1 * l1 + r2 * r2 + 2.0 * l1 * r2 * c2) + I1 + I2
        m22 = m2 * r2 * r2 + I2
        j11, j12 = -(l1 * s1 + l2 * s12), -l2 * s12
        j21, j22 = l1 * c1 + l2 * c12, l2 * c12
        jf1 = j11 * row[6] + j21 * row[7]
        jf2 = j12 * row[6] + j22 * row[7]
        det = m11 * m22 - m12 * m12
        x1 = (m22 * jf1 - m12 * jf2) / det
        x2 = (m11 * jf2 - m12 * jf1) / det
        return v1, v2, a1 - x1, a2 - x2, a1 + w1, a2 + w2

    @numba.njit(fastmath=FASTMATH, parallel=True, cache=False)
    def step_all(kc, table, state, dt):
        n = state.shape[1]
        h, w6, bound = 0.5 * dt, dt / 6.0, kc[34]
        for i in numba.prange(n):
            y0, y1, y2, y3, y4, y5 = (state[0, i], state[1, i], state[2, i], state[3, i],
                                      state[4, i], state[5, i])
            div = state[6, i] != 0.0
            for s in range(table.shape[0]):
                if div:
                    break
                r0, rh, r1 = table[s, 0], table[s, 1], table[s, 2]
                a0, a1, a2, a3, a4, a5 = field(kc, r0, y0, y1, y2, y3, y4, y5)
                b0, b1, b2, b3, b4, b5 = field(kc, rh, y0 + h * a0, y1 + h * a1, y2 + h * a2,
                                               y3 + h * a3, y4 + h * a4, y5 + h * a5)
                c0, c1, c2, c3, c4, c5 = field(kc, rh, y0 + h * b0, y1 + h * b1, y2 + h * b2,
                                               y3 + h * b3, y4 + h * b4, y5 + h * b5)
                d0, d1, d2, d3, d4, d5 = field(kc, r1, y0 + dt * c0, y1 + dt * c1,
                                               y2 + dt * c2, y3 + dt * c3, y4 + dt * c4,
                                               y5 + dt * c5)
                n0 = y0 + w6 * (((a0 + 2.0 * b0) + 2.0 * c0) + d0)
                n1 = y1 + w6 * (((a1 + 2.0 * b1) + 2.0 * c1) + d1)
                n2 = y2 + w6 * (((a2 + 2.0 * b2) + 2.0 * c2) + d2)
                n3 = y3 + w6 * (((a3 + 2.0 * b3) + 2.0 * c3) + d3)
                n4 = y4 + w6 * (((a4 + 2.0 * b4) + 2.0 * c4) + d4)
                n5 = y5 + w6 * (((a5 + 2.0 * b5) + 2.0 * c5) + d5)
                # the divergence freeze
                ok = (math.isfinite(n0) and math.isfinite(n1) and math.isfinite(n2)
                      and math.isfinite(n3) and math.isfinite(n4) and math.isfinite(n5)
                      and abs(n0) <= bound and abs(n1) <= bound)
                if not ok:
                    div = True
                    break
                y0, y1, y2, y3, y4, y5 = n0, n1, n2, n3, n4, n5
            state[0, i], state[1, i], state[2, i] = y0, y1, y2
            state[3, i], state[4, i], state[5, i] = y3, y4, y5
            state[6, i] = 1.0 if div else 0.0

    return step_all


@functools.lru_cache(maxsize=1)
def kernel():
    """The compiled kernel (compiled on its first call), once per process."""
    why = unavailable()
    if why:
        raise RuntimeError(f"numba: {why}")
    return _make_kernel()


def run(case, q0, dq0=None, *, t_final: float, dt: float = 1e-3,
        q_bound: float = 100.0) -> np.ndarray:
    """The final (7, B) state (:func:`experiments.c_ref.initial_state`) after
    ``t_final / dt`` steps."""
    n_steps = int(round(t_final / dt))
    state = initial_state(q0, dq0)
    kernel()(kernel_constants(case, q_bound), reference_table(case, n_steps, dt), state,
             float(dt))
    return state


def rollout(case, q0, dq0=None, *, t_final: float, dt: float = 1e-3, q_bound: float = 100.0):
    """Fixed-step RK4 of the nominal loop with Numba over a batch; q0 (B, 2).

    Returns the final (q, q̇, Γ), each (B, 2), as
    :func:`~experiments.baselines_numpy.rollout_numpy` does."""
    state = run(case, q0, dq0, t_final=t_final, dt=dt, q_bound=q_bound)
    return state[0:2].T.copy(), state[2:4].T.copy(), state[4:6].T.copy()
