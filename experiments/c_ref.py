"""The benchmark's C reference: the nominal closed loop written by hand in C.

The same B-FTTC + FTDO loop on the paper's case as
:func:`experiments.baselines_numpy.rollout_numpy` and the library's batched
rollout (eqs. (8), (13)–(15), (19), (30)–(31), (38), (42)–(45); fixed-step
RK4), written the way a performance-minded engineer writes such a kernel:

* struct of arrays over the batch (one contiguous array per entry of q, q̇, Γ);
* samples in blocks that stay in the L1 cache, the time loop inside a block,
  and the sample loop of each step one ``#pragma omp simd`` loop, which gcc
  vectorises (``-O3 -march=native -ffast-math -fopenmp-simd``), calling
  glibc's vector math (libmvec) for exp, log, sin, cos and tanh;
* one ``log|x|`` per signed-power variable (e1, e2, E per joint), one exp for
  the controller's pair sig^{2−m/n}, sig^{m/n} (|x|^{2−p} = |x|²/|x|^p), two
  for the observer's sig^{α1}, sig^{β1}; sin(q1 + q2) and cos(q1 + q2) by
  angle addition; q_d, q̇_d, q̈_d and the force, which do not depend on the
  sample, tabulated once per run for the three stage times of every step;
* with the controller's model equal to the plant, q̈ = a − M⁻¹Jᵀf and
  Γ̇ = a + ω̂, where a is the bracket of eq. (38) (as
  :func:`ftdo_jax.closed_loop.make_vector_field` with ``model_is_plant``);
* α̇_v by hand (chain rule through eq. (15) and the signed powers);
* the divergence freeze of :func:`ftdo_jax.integrate.rollout`: a sample whose
  state leaves the finite numbers or |q| ≤ ``q_bound`` keeps its last state.

The signed power is the library's (:func:`ftdo_jax.powers.sig_powers`):
sign(x)·exp(p·log|x|) for |x| ≥ eps, ``a·x + b·x|x|`` with
a = (2 − p) eps^(p−1), b = (p − 1) eps^(p−2) inside; eps must be > 0.

The source is compiled on first use with the system C compiler (``cc``, else
``gcc`` or ``clang``), cached by a hash of the source, the compiler, the flags
and the CPU, and called through ``ctypes`` on NumPy arrays. Where the full
flags fail (no libmvec, another compiler), plainer flag sets are tried;
:func:`unavailable` says why there is no kernel at all.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

#: Compiler flag sets, tried in order; the first that compiles and loads is used.
#: ``-fno-builtin-sin -fno-builtin-cos`` keep gcc from fusing sin and cos of one
#: angle into a scalar ``sincos`` call, which would stop the sample loop from
#: vectorising.
FLAG_SETS = (
    ("-O3", "-march=native", "-ffast-math", "-fopenmp-simd", "-fno-builtin-sin",
     "-fno-builtin-cos", "-lmvec", "-lm"),
    ("-O3", "-march=native", "-ffast-math", "-fopenmp-simd", "-lm"),
    ("-O3", "-lm"),
)

#: Samples per block: the state of a block (6 arrays) stays in the L1 cache.
BLOCK = 256

#: Entries of the C struct ``K`` (:func:`kernel_constants`).
N_CONSTANTS = 35

#: Entries of a row of the reference table: q_d (2), q̇_d (2), q̈_d (2), f (2).
ROW = 8

SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

/* constants, in the order of c_ref.kernel_constants */
typedef struct {
    double m1, m2, l1, l2, I1, I2, r1, r2, g;
    double k0, k1, alpha, beta;
    double kap1[2], kap2[2], kap3[2], kap4[2];
    double hi, lo, a_hi, b_hi, a_lo, b_lo;      /* 2 - m/n, m/n */
    double pa, pb, a_pa, b_pa, a_pb, b_pb;      /* alpha1, beta1 */
    double eps, q_bound;
} K;

typedef struct { double q1, q2, v1, v2, g1, g2; } S;

/* branch-free select: both sides are computed, so no call is moved into a branch
   (which would keep the sample loop from vectorising) */
static inline uint64_t mask(int c) { return -(uint64_t)(c != 0); }
static inline double sel(uint64_t m, double a, double b) {
    uint64_t ua, ub, u;
    memcpy(&ua, &a, sizeof ua);
    memcpy(&ub, &b, sizeof ub);
    u = (ua & m) | (ub & ~m);
    double r;
    memcpy(&r, &u, sizeof r);
    return r;
}

/* sig^hi(x), sig^lo(x) (hi = 2 - lo) and their slopes; one log, one exp */
static inline void sig_pair(const K *k, double x, double *s_hi, double *s_lo,
                            double *d_hi, double *d_lo) {
    double ax = fabs(x);
    uint64_t out = mask(ax >= k->eps);
    double safe = fmax(ax, k->eps);
    double plo = exp(k->lo * log(safe));
    double r = 1.0 / plo;
    double phi = safe * safe * r;
    double sx = copysign(1.0, x);
    *s_hi = sel(out, sx * phi, k->a_hi * x + k->b_hi * x * ax);
    *s_lo = sel(out, sx * plo, k->a_lo * x + k->b_lo * x * ax);
    if (d_hi) {
        *d_hi = sel(out, k->hi * safe * r, k->a_hi + 2.0 * k->b_hi * ax);
        *d_lo = sel(out, k->lo * plo / safe, k->a_lo + 2.0 * k->b_lo * ax);
    }
}

/* sig^alpha1(x), sig^beta1(x); one log, two exps */
static inline void sig_obs(const K *k, double x, double *sa, double *sb) {
    double ax = fabs(x);
    uint64_t out = mask(ax >= k->eps);
    double L = log(fmax(ax, k->eps));
    double sx = copysign(1.0, x);
    *sa = sel(out, sx * exp(k->pa * L), k->a_pa * x + k->b_pa * x * ax);
    *sb = sel(out, sx * exp(k->pb * L), k->a_pb * x + k->b_pb * x * ax);
}

/* joint j's alpha_v derivative terms and the bracket of eq. (38) */
static inline void joint(const K *k, int j, const double *R, double q, double v, double gm,
                         double *acc, double *wh) {
    double e1 = q - R[j], de1 = v - R[2 + j];
    double sh, sl, dh, dl;
    sig_pair(k, e1, &sh, &sl, &dh, &dl);
    double alpha_v = R[2 + j] - k->alpha * sh - k->beta * sl - k->k0 * e1;
    double dalpha_v = R[4 + j] - (k->alpha * dh + k->beta * dl + k->k0) * de1;
    double e2 = v - alpha_v;
    double E = v - gm;
    double sa, sb;
    sig_obs(k, E, &sa, &sb);
    double w = k->kap1[j] * E + k->kap2[j] * sa + k->kap3[j] * sb + k->kap4[j] * tanh(E);
    double s2h, s2l;
    sig_pair(k, e2, &s2h, &s2l, 0, 0);
    *acc = -k->k1 * e2 - k->alpha * s2h - k->beta * s2l + dalpha_v - w;
    *wh = w;
}

/* the closed loop's derivative at one stage; R: this stage's table row */
static inline S field(const K *k, const double *R, S y) {
    double a1, a2, w1, w2;
    joint(k, 0, R, y.q1, y.v1, y.g1, &a1, &w1);
    joint(k, 1, R, y.q2, y.v2, y.g2, &a2, &w2);
    double s1 = sin(y.q1), c1 = cos(y.q1), s2 = sin(y.q2), c2 = cos(y.q2);
    double s12 = s1 * c2 + c1 * s2, c12 = c1 * c2 - s1 * s2;
    double m12 = k->m2 * (k->r2 * k->r2 + k->l1 * k->r2 * c2) + k->I2;
    double m11 = k->m1 * k->r1 * k->r1
                 + k->m2 * (k->l1 * k->l1 + k->r2 * k->r2 + 2.0 * k->l1 * k->r2 * c2)
                 + k->I1 + k->I2;
    double m22 = k->m2 * k->r2 * k->r2 + k->I2;
    double j11 = -(k->l1 * s1 + k->l2 * s12), j12 = -k->l2 * s12;
    double j21 = k->l1 * c1 + k->l2 * c12, j22 = k->l2 * c12;
    double f1 = R[6], f2 = R[7];
    double jf1 = j11 * f1 + j21 * f2, jf2 = j12 * f1 + j22 * f2;   /* J^T f */
    double det = m11 * m22 - m12 * m12;
    double x1 = (m22 * jf1 - m12 * jf2) / det, x2 = (m11 * jf2 - m12 * jf1) / det;
    S d = {y.v1, y.v2, a1 - x1, a2 - x2, a1 + w1, a2 + w2};
    return d;
}

static inline S axpy(double a, S x, S y) {
    S r = {y.q1 + a * x.q1, y.q2 + a * x.q2, y.v1 + a * x.v1, y.v2 + a * x.v2,
           y.g1 + a * x.g1, y.g2 + a * x.g2};
    return r;
}

/* finite, without the compiler's finite-math assumptions: exponent bits not all ones */
static inline int finite_bits(double x) {
    uint64_t u;
    memcpy(&u, &x, sizeof u);
    return (u & 0x7ff0000000000000ULL) != 0x7ff0000000000000ULL;
}

/* state: 7 arrays of n (q1, q2, dq1, dq2, G1, G2, diverged 0/1), updated in place;
   table: n_steps x 3 rows of 8 (stage times t, t + dt/2, t + dt) */
int ftdo_c_ref_rollout(int64_t n, int64_t n_steps, double dt, const double *kc,
                       const double *table, double *state, int64_t block) {
    K k;
    memcpy(&k, kc, sizeof k);
    double *q1 = state, *q2 = state + n, *v1 = state + 2 * n, *v2 = state + 3 * n;
    double *g1 = state + 4 * n, *g2 = state + 5 * n, *dv = state + 6 * n;
    const double h = 0.5 * dt, w6 = dt / 6.0;
    for (int64_t b0 = 0; b0 < n; b0 += block) {
        int64_t b1 = b0 + block < n ? b0 + block : n;
        for (int64_t s = 0; s < n_steps; ++s) {
            const double *R0 = table + s * 3 * 8, *Rh = R0 + 8, *R1 = R0 + 16;
            #pragma omp simd
            for (int64_t i = b0; i < b1; ++i) {
                S y = {q1[i], q2[i], v1[i], v2[i], g1[i], g2[i]};
                S k1 = field(&k, R0, y);
                S k2 = field(&k, Rh, axpy(h, k1, y));
                S k3 = field(&k, Rh, axpy(h, k2, y));
                S k4 = field(&k, R1, axpy(dt, k3, y));
                S acc = axpy(1.0, k4, axpy(2.0, k3, axpy(2.0, k2, k1)));
                S yn = axpy(w6, acc, y);
                int ok = finite_bits(yn.q1) & finite_bits(yn.q2) & finite_bits(yn.v1)
                         & finite_bits(yn.v2) & finite_bits(yn.g1) & finite_bits(yn.g2)
                         & (fabs(yn.q1) <= k.q_bound) & (fabs(yn.q2) <= k.q_bound);
                uint64_t keep = mask((dv[i] != 0.0) | !ok);
                q1[i] = sel(keep, y.q1, yn.q1);
                q2[i] = sel(keep, y.q2, yn.q2);
                v1[i] = sel(keep, y.v1, yn.v1);
                v2[i] = sel(keep, y.v2, yn.v2);
                g1[i] = sel(keep, y.g1, yn.g1);
                g2[i] = sel(keep, y.g2, yn.g2);
                dv[i] = sel(keep, 1.0, 0.0);
            }
        }
    }
    return 0;
}
"""


# ----------------------------------------------------------------- inputs


def _sig_coeffs(p: float, eps: float) -> tuple:
    """(a, b) of the inner polynomial a·x + b·x|x| of sig^p on |x| < eps."""
    return (2.0 - p) * eps ** (p - 1.0), (p - 1.0) * eps ** (p - 2.0)


def kernel_constants(case, q_bound: float = 100.0) -> np.ndarray:
    """The arm, the gains and the signed-power coefficients of ``case`` (a
    :class:`~experiments.baselines_numpy.PaperCase`) as one float64 vector, in
    the order of the C struct ``K``."""
    eps = float(case.eps)
    if not eps > 0.0:
        raise ValueError(f"eps: the compiled references need eps > 0, got {eps}")
    lo = case.m / case.n
    hi = 2.0 - lo
    vals = [case.m1, case.m2, case.l1, case.l2, case.I1, case.I2, case.r1, case.r2, case.g,
            case.k0, case.k1, case.alpha, case.beta,
            *case.kappa1, *case.kappa2, *case.kappa3, *case.kappa4,
            hi, lo, *_sig_coeffs(hi, eps), *_sig_coeffs(lo, eps),
            case.alpha1, case.beta1, *_sig_coeffs(case.alpha1, eps),
            *_sig_coeffs(case.beta1, eps), eps, float(q_bound)]
    if len(vals) != N_CONSTANTS:
        raise ValueError(f"case: expected {N_CONSTANTS} constants (two joints), got {len(vals)}")
    return np.asarray(vals, dtype=np.float64)


def reference_table(case, n_steps: int, dt: float) -> np.ndarray:
    """(n_steps, 3, 8) float64: q_d, q̇_d, q̈_d and the force f at the stage
    times t_k, t_k + dt/2, t_k + dt of every step (t_k = k·dt), the
    sinusoidal reference and force of ``case``."""
    t = np.arange(n_steps, dtype=np.float64) * dt
    ts = (t[:, None] + np.array([0.0, 0.5, 1.0]) * dt)[..., None]  # (n, 3, 1)
    A, w, p, o = (np.asarray(x, float) for x in (case.ref_amp, case.ref_freq, case.ref_phase,
                                                 case.ref_offset))
    fa, fw, fp = (np.asarray(x, float) for x in (case.f_amp, case.f_freq, case.f_phase))
    s, c = np.sin(w * ts + p), np.cos(w * ts + p)
    out = np.concatenate([o + A * s, A * w * c, -A * w * w * s, fa * np.sin(fw * ts + fp)],
                         axis=-1)
    return np.ascontiguousarray(out)


def initial_state(q0, dq0=None) -> np.ndarray:
    """(7, B) struct of arrays: q1, q2, q̇1, q̇2, Γ1, Γ2 (Γ(0) = q̇(0)), diverged (0)."""
    q = np.array(q0, dtype=np.float64, ndmin=2)
    dq = np.zeros_like(q) if dq0 is None else np.array(dq0, dtype=np.float64, ndmin=2)
    if q.shape[-1] != 2 or dq.shape != q.shape:
        raise ValueError(f"q0, dq0: expected (B, 2) arrays, got {q.shape} and {dq.shape}")
    return np.ascontiguousarray(np.concatenate([q.T, dq.T, dq.T, np.zeros((1, len(q)))]))


# ----------------------------------------------------------------- build


def find_compiler() -> str | None:
    """The system C compiler: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cache_dir() -> Path:
    from ftdo_jax.runtime import user_cache_dir

    return user_cache_dir("c_ref")


def _cpu_key() -> str:
    """The CPU the ``-march=native`` build is for: model name and feature flags."""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    return platform.machine() + "".join(lines)


class Kernel:
    """The compiled C reference: ``path`` of the shared library, the ``flags`` it was
    built with, ``compiler`` and ``compile_s`` (0 when it came from the cache)."""

    def __init__(self, path: Path, flags: tuple, compiler: str, compile_s: float):
        self.path, self.flags, self.compiler, self.compile_s = path, flags, compiler, compile_s
        lib = ctypes.CDLL(str(path))
        fn = lib.ftdo_c_ref_rollout
        f64 = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        fn.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_double, f64, f64, f64,
                       ctypes.c_int64]
        fn.restype = ctypes.c_int
        self._lib, self._fn = lib, fn

    def run(self, consts: np.ndarray, table: np.ndarray, state: np.ndarray, dt: float) -> None:
        """Advance ``state`` ((7, B), :func:`initial_state`) by ``len(table)`` steps, in place."""
        n = state.shape[1]
        rc = self._fn(n, table.shape[0], float(dt), consts, table, state, BLOCK)
        if rc != 0:
            raise RuntimeError(f"ftdo_c_ref_rollout returned {rc}")


def build(compiler: str | None = None) -> tuple[Kernel | None, str]:
    """Compile (or take from the cache) and load the kernel.

    Returns ``(kernel, "")``, or ``(None, reason)`` when no compiler is found or
    no flag set of :data:`FLAG_SETS` compiles and loads."""
    cc = compiler or find_compiler()
    if cc is None:
        return None, "no C compiler (cc, gcc, clang) on the PATH"
    errors = []
    for flags in FLAG_SETS:
        key = hashlib.sha256("\0".join((SOURCE, cc, *flags, _cpu_key())).encode()).hexdigest()
        path = _cache_dir() / f"c_ref-{key[:20]}.so"
        t0 = time.perf_counter()
        if not path.exists():
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            src = path.with_suffix(f".{os.getpid()}.c")
            src.write_text(SOURCE)
            compile_flags = [f for f in flags if not f.startswith("-l")]
            libs = [f for f in flags if f.startswith("-l")]
            cmd = [cc, *compile_flags, "-fPIC", "-shared", "-o", str(tmp), str(src), *libs]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            except (OSError, subprocess.TimeoutExpired) as exc:
                errors.append(f"{' '.join(flags)}: {exc}")
                continue
            finally:
                src.unlink(missing_ok=True)
            if proc.returncode != 0:
                tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
                errors.append(f"{' '.join(flags)}: {tail}")
                tmp.unlink(missing_ok=True)
                continue
            os.replace(tmp, path)
        compile_s = time.perf_counter() - t0
        try:
            return Kernel(path, flags, cc, compile_s), ""
        except OSError as exc:
            errors.append(f"{' '.join(flags)}: {exc}")
    return None, f"{os.path.basename(cc)} failed: " + "; ".join(errors)


@functools.lru_cache(maxsize=1)
def kernel() -> tuple[Kernel | None, str]:
    """:func:`build`, once per process."""
    return build()


def unavailable() -> str | None:
    """Why the C reference cannot run here (no compiler, compilation failed), or None."""
    k, why = kernel()
    return None if k is not None else why


def run(case, q0, dq0=None, *, t_final: float, dt: float = 1e-3,
        q_bound: float = 100.0) -> np.ndarray:
    """The final (7, B) state of :func:`initial_state` after ``t_final / dt`` steps."""
    k, why = kernel()
    if k is None:
        raise RuntimeError(f"c_ref: {why}")
    n_steps = int(round(t_final / dt))
    state = initial_state(q0, dq0)
    k.run(kernel_constants(case, q_bound), reference_table(case, n_steps, dt), state, dt)
    return state


def rollout(case, q0, dq0=None, *, t_final: float, dt: float = 1e-3, q_bound: float = 100.0):
    """Fixed-step RK4 of the nominal loop in C over a batch; q0 (B, 2).

    Returns the final (q, q̇, Γ), each (B, 2), as
    :func:`~experiments.baselines_numpy.rollout_numpy` does; a diverged sample
    holds its last state (row 6 of :func:`run`'s state flags it)."""
    state = run(case, q0, dq0, t_final=t_final, dt=dt, q_bound=q_bound)
    return state[0:2].T.copy(), state[2:4].T.copy(), state[4:6].T.copy()
