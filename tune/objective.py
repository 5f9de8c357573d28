"""The tuning objective: a batch of closed-loop rollouts reduced online.

For gains g and a batch of scenarios s_1 … s_B (initial state, true plant,
force; :mod:`ftdo_jax.scenarios`), the cost is

    J(g) = (1/B) Σ_b [ ∫‖e1‖² dt + λ_τ ∫‖τ‖² dt + λ_c · chattering ]_b

with the integrals and the chattering exactly as :func:`ftdo_jax.trajectory_metrics`
defines them (rectangle rule over samples 0 … N−1; chattering Σ_k Σ_j
|τ_{k+1} − τ_k| / t_final over samples 0 … N). The training objective adds
smooth penalties for the user's constraints,

    P(g) = μ · [ h(T5(g)/T_target − 1) + (1/B) Σ_b h(τ̂_peak,b/τ_max − 1)
                 + h(ρ(g)·dt / (c·2.785) − 1) ],    h(x) = softplus(κ x)/κ,

where T5 is the closed-form bound (eq. 37 + eq. 29, differentiable),
τ̂_peak = T·logsumexp(|τ|/T) ≥ max |τ| is a smooth peak torque, and ρ(g) the
fastest linear rate of the loop (:func:`ftdo_jax.simulate.fastest_rate`), so
that ρ·dt ≤ c·2.785 keeps RK4 inside its real stability interval with margin
c < 1.

Every quantity is accumulated in the ``lax.scan`` carry: memory is O(B), not
O(B·N). For reverse-mode gradients every step is wrapped in
``jax.checkpoint``: the backward pass recomputes a step's intermediates from
the carry it started from, so one carry per step is kept (O(N) carries, not
O(N) steps' intermediates). With chunks of K steps, each chunk wrapped in
``jax.checkpoint`` too, one carry per chunk plus one chunk's carries are
kept: O(N/K + K), ~ √N for K ~ √N.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.bounds import fixed_time_bounds
from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
from ftdo_jax.controllers import get_controller
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import rk4_step
from ftdo_jax.powers import DEFAULT_EPS
from ftdo_jax.reference import as_reference
from ftdo_jax.scenarios import wrap_for_scenario
from ftdo_jax.simulate import RK4_REAL_STABILITY
from ftdo_jax.soa import soa_call, tree_batched, tree_unbatch


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """Static settings of the objective (hashable, so jitted functions key on it).

    Attributes:
      t_final: horizon of every rollout [s].
      dt: RK4 step [s].
      eps: signed-power regularisation; must be > 0 for sound gradients
        (docs/paper-notes.md, "The singularity of α̇_v").
      lambda_tau: weight λ_τ of ∫‖τ‖² dt [1/(N² m² s) · rad² s].
      lambda_chattering: weight λ_c of the chattering [rad² s / (N m/s)].
      T_target: the constraint T5(g) ≤ T_target [s].
      tau_max: the constraint max_t,j |τ_j| ≤ τ_max on every scenario [N m].
      stability_margin: c, the constraint ρ(g)·dt ≤ c·2.785.
      penalty_weight: μ.
      penalty_sharpness: κ of the softplus hinge (relative violation units).
      peak_temperature: T of the smooth peak [N m].
      checkpoint_chunk: K steps per ``jax.checkpoint`` chunk; 0 = no
        chunks (one scan, each step checkpointed); "auto" = the divisor of
        N nearest √N. It bounds the memory of reverse-mode gradients; forward
        mode and forward evaluation store nothing per step either way.
      controller: the controller's registered name.
      lambda_peak: weight λ_p of the smooth peak torque τ̂_peak in the cost
        [rad² s / (N m)].
      risk: how the per-scenario costs of a batch combine: "mean", or "cvar"
        (the mean of the worst (1 − cvar_level) fraction, at least one).
      cvar_level: the CVaR level in (0, 1).
      tol: convergence tolerance on max_j |e1_j| [rad] (the convergence time).
      conv_sharpness: s of the smooth convergence time (in log |e1| units).
      ise_max: the constraint mean_b ∫‖e1‖² dt ≤ ise_max on the batch [rad² s]
        (inf: none); ``ftdo tune`` sets it from ``[tune] ise_max_ratio`` times
        the starting gains' value, so that torque is cut without losing tracking.
    """

    t_final: float = 5.0
    dt: float = 1e-3
    eps: float = DEFAULT_EPS
    lambda_tau: float = 1e-4
    lambda_chattering: float = 1e-4
    T_target: float = 2.0
    tau_max: float = 150.0
    stability_margin: float = 0.9
    penalty_weight: float = 1.0
    penalty_sharpness: float = 100.0
    peak_temperature: float = 0.25
    checkpoint_chunk: Any = "auto"
    controller: str = "bfttc_ftdo"
    lambda_peak: float = 0.0
    risk: str = "mean"
    cvar_level: float = 0.9
    tol: float = 1e-3
    conv_sharpness: float = 0.1
    ise_max: float = math.inf

    def __post_init__(self):
        for name in ("t_final", "dt", "T_target", "tau_max", "penalty_sharpness",
                     "peak_temperature", "tol", "conv_sharpness"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"objective.{name}", v, "must be a finite number > 0")
        for name in ("lambda_tau", "lambda_chattering", "penalty_weight", "lambda_peak"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise ConfigError(f"objective.{name}", v, "must be a finite number >= 0")
        if not (isinstance(self.eps, (int, float)) and self.eps > 0 and math.isfinite(self.eps)):
            raise ConfigError("objective.eps", self.eps, "must be > 0: gradients through exact "
                              "signed powers are unsound (docs/paper-notes.md); e.g. 1e-4")
        v = self.ise_max
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise ConfigError("objective.ise_max", v, "must be a number > 0 (inf: none)")
        if self.risk not in ("mean", "cvar"):
            raise ConfigError("objective.risk", self.risk, "allowed: mean, cvar")
        a = self.cvar_level
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not 0 < a < 1:
            raise ConfigError("objective.cvar_level", a, "must lie in (0, 1)")
        c = self.stability_margin
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not 0 < c <= 1:
            raise ConfigError("objective.stability_margin", c, "must lie in (0, 1]")
        get_controller(self.controller)
        n = self.n_steps
        if n < 1:
            raise ConfigError("objective.t_final", self.t_final, f"must be >= one step ({self.dt})")
        k = self.checkpoint_chunk
        if k != "auto" and (isinstance(k, bool) or not isinstance(k, int) or k < 0 or
                            (k > 0 and n % k)):
            raise ConfigError("objective.checkpoint_chunk", k,
                              f'must be "auto", 0 (off) or a positive divisor of the {n} steps')

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))

    @property
    def chunk(self) -> int:
        """Steps per checkpointed chunk (0: none)."""
        if self.checkpoint_chunk != "auto":
            return int(self.checkpoint_chunk)
        return divisor_near_sqrt(self.n_steps)

    @classmethod
    def from_dict(cls, d: dict | None) -> "ObjectiveConfig":
        d = dict(d or {})
        fields = {f.name for f in dataclasses.fields(cls)}
        for k, v in d.items():
            if k not in fields:
                raise ConfigError(f"objective.{k}", v,
                                  f"unknown key; allowed: {', '.join(sorted(fields))}")
        return cls(**d)


def divisor_near_sqrt(n: int) -> int:
    """The divisor of ``n`` closest to √n (ties: the smaller)."""
    r = math.sqrt(n)
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: (abs(d - r), d))


class RolloutTerms(NamedTuple):
    """Running integrals of one rollout (each a scalar; batched: shape (B,)).

    Attributes:
      ise: ∫‖e1‖² dt [rad² s].
      tau2: ∫‖τ‖² dt [N² m² s].
      chattering: Σ|Δτ| / t_final [N m/s].
      peak: max |τ| [N m].
      soft_peak: T·logsumexp(|τ|/T) ≥ peak [N m].
      t_conv: the convergence time, the last sample time at which
        max_j |e1_j| > tol (as :func:`ftdo_jax.metrics.convergence_time`) [s].
      soft_conv: a smooth t_conv, the time spent outside the tolerance,
        Σ_k dt·σ(z_k) with z_k = log(max_j |e1_j(t_k)| / tol) / s (rectangle
        rule over samples 0 … N−1); it equals t_conv when the error leaves
        the tolerance band once and for all [s].
    """

    ise: Any
    tau2: Any
    chattering: Any
    peak: Any
    soft_peak: Any
    t_conv: Any = 0.0
    soft_conv: Any = 0.0


class _Acc(NamedTuple):
    ise: Any
    tau2: Any
    abs_dtau: Any
    peak: Any
    lse: Any
    tau_prev: Any
    t_conv: Any = 0.0
    out_conv: Any = 0.0


def _accumulate(acc: _Acc, e1, tau, dt, temp, weight=1.0, t=None, conv=None, first=None) -> _Acc:
    """Add the sample (e1, τ) at one instant; ``weight`` = 1 for samples 0 … N−1
    (the rectangle rule), 0 for the last sample N (peak and chattering only).
    ``t`` and ``conv`` = (tol, s) add the sample to the convergence times;
    ``first`` (sample 0) adds no |Δτ| (there is no previous torque)."""
    a = jnp.abs(tau)
    t_conv, out_conv = acc.t_conv, acc.out_conv
    if conv is not None:
        tol, sharp = conv
        err = jnp.max(jnp.abs(e1))
        t_conv = jnp.where(err > tol, t, t_conv)
        z = (jnp.log(jnp.maximum(err, jnp.finfo(err.dtype).tiny)) - math.log(tol)) / sharp
        out_conv = out_conv + weight * dt * jax.nn.sigmoid(z)
    dtau = jnp.sum(jnp.abs(tau - acc.tau_prev))
    if first is not None:
        dtau = jnp.where(first, jnp.zeros_like(dtau), dtau)
    return _Acc(
        ise=acc.ise + weight * dt * jnp.sum(e1**2),
        tau2=acc.tau2 + weight * dt * jnp.sum(tau**2),
        abs_dtau=acc.abs_dtau + dtau,
        peak=jnp.maximum(acc.peak, jnp.max(a)),
        lse=jnp.logaddexp(acc.lse, jax.nn.logsumexp(a / temp)),
        tau_prev=tau,
        t_conv=t_conv,
        out_conv=out_conv,
    )


def _scan_steps(step, carry, n_steps: int, chunk: int):
    """Run ``step(carry, k) -> (carry, None)`` for k = 0 … n_steps (one more
    than the steps: the last iteration records the final sample), each step
    under ``jax.checkpoint`` (reverse mode keeps its starting carry and
    recomputes the rest), in ``jax.checkpoint``-ed chunks of ``chunk`` steps
    (0: one scan). With chunks, the last chunk runs past k = n_steps;
    ``step`` must leave the carry alone there.

    Checkpointing changes no value: forward evaluation and forward mode run
    the same steps, and reverse mode stores a carry per step (or chunk)
    instead of every step's intermediates, as
    :func:`ftdo_jax.integrate.rollout` does.
    """
    step = jax.checkpoint(step, prevent_cse=False)
    if chunk <= 0 or chunk >= n_steps:
        carry, _ = lax.scan(step, carry, jnp.arange(n_steps + 1))
        return carry
    n_chunks = n_steps // chunk + 1
    ks = jnp.arange(n_chunks * chunk)

    @jax.checkpoint
    def run_chunk(c, kk):
        c, _ = lax.scan(step, c, kk)
        return c, None

    carry, _ = lax.scan(run_chunk, carry, ks.reshape(n_chunks, chunk))
    return carry


def batch_terms(gains, scenarios, cfg: ObjectiveConfig, model=None, reference=None
                ) -> RolloutTerms:
    """The running integrals of a batch of scenarios (leading axis B), O(B) memory.

    The closed loop is that of ``simulate`` (``make_vector_field``,
    ``rk4_step``); its per-sample functions run struct of arrays, one (B,)
    array per entry (:func:`ftdo_jax.soa.soa_call`), as in
    :func:`ftdo_jax.study.batch_metrics`.

    Args:
      gains: the controller's gains (traced leaves allowed), shared by the batch.
      scenarios: a :class:`ftdo_jax.scenarios.Scenario` with a leading batch axis.
      cfg: the objective's settings.
      model: the controller's nominal arm (default ``TwoLinkArm()``).
      reference: q_d(t) (default [sin t, cos t]).

    Returns:
      :class:`RolloutTerms` of (B,) arrays.
    """
    dtype = scenarios.q0.dtype
    b, n = int(scenarios.q0.shape[0]), int(scenarios.q0.shape[-1])
    model = as_arrays(TwoLinkArm() if model is None else model, dtype)
    reference = as_arrays(as_reference(reference, n), dtype)
    proto = jax.tree_util.tree_map(lambda x: x[0], scenarios)
    ctrl, _ = wrap_for_scenario(get_controller(cfg.controller), gains, proto, cfg.dt)
    f = make_vector_field(ctrl, float(cfg.eps))
    dt, temp = float(cfg.dt), float(cfg.peak_temperature)
    conv = (float(cfg.tol), float(cfg.conv_sharpness))

    def loop_args(s):
        _, wgains = wrap_for_scenario(get_controller(cfg.controller), gains, s, cfg.dt)
        return LoopArgs(s.plant, model, wgains, reference, s.disturbance)

    def loop_init(s, args):
        y0 = LoopState(s.q0, s.dq0, ctrl.init(args.gains, s.q0, s.dq0))
        zero = jnp.zeros((), dtype)
        ninf = jnp.asarray(-jnp.inf, dtype)
        return y0, _Acc(zero, zero, zero, zero, ninf, jnp.zeros_like(s.q0), zero, zero)

    def record(acc, y, out, t, k):
        # samples 0 … N − 1 by the rectangle rule, the final sample N with weight 0;
        # iterations past N (the padding of the last checkpointed chunk) add nothing
        weight = (k < n_steps).astype(dtype)
        new = _accumulate(acc, y.q - out.q_ref, out.tau, dt, temp, weight, t=t, conv=conv,
                          first=k == 0)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(k > n_steps, a, b), acc, new)

    def vector_field(t, y, args):
        return soa_call(f, t, y, args, spread=True)

    def step(carry, k):
        # k = N only records the final sample: its step is discarded (one copy of
        # the closed loop in the program, none outside the loop)
        y, acc = carry
        t = k.astype(dtype) * dt
        y_next, out = rk4_step(vector_field, t, y, dt, args)
        y_next = jax.tree_util.tree_map(lambda a, b: jnp.where(k >= n_steps, a, b), y, y_next)
        return (y_next, soa_call(record, acc, y, out, t, k, spread=True)), None

    n_steps = cfg.n_steps
    scen = tree_batched(scenarios)
    args = soa_call(loop_args, scen)
    y0, acc0 = soa_call(loop_init, scen, args, spread=True)
    _, acc = _scan_steps(step, (y0, acc0), n_steps, cfg.chunk)
    t_fin = jnp.asarray(n_steps * dt, dtype)
    acc = tree_unbatch(acc, b)
    return RolloutTerms(acc.ise, acc.tau2, acc.abs_dtau / t_fin, acc.peak, temp * acc.lse,
                        acc.t_conv, acc.out_conv)


def rollout_terms(gains, scenario, cfg: ObjectiveConfig, model=None, reference=None
                  ) -> RolloutTerms:
    """:func:`batch_terms` of one (unbatched) scenario: :class:`RolloutTerms` of scalars."""
    one = jax.tree_util.tree_map(lambda x: x[None], scenario)
    return jax.tree_util.tree_map(lambda x: x[0], batch_terms(gains, one, cfg, model, reference))


def per_scenario_cost(terms: RolloutTerms, cfg: ObjectiveConfig, lambda_tau=None):
    """∫‖e1‖² + λ_τ ∫‖τ‖² + λ_c · chattering + λ_p · τ̂_peak, per scenario
    (``lambda_tau`` overrides cfg's, and may be traced: the Pareto tuner)."""
    lam = cfg.lambda_tau if lambda_tau is None else lambda_tau
    cost = terms.ise + lam * terms.tau2 + cfg.lambda_chattering * terms.chattering
    if cfg.lambda_peak:
        cost = cost + cfg.lambda_peak * terms.soft_peak
    return cost


def combine(per, cfg: ObjectiveConfig):
    """The batch cost of per-scenario costs ``per`` (B,): their mean, or with
    ``risk = "cvar"`` the mean of the ⌈(1 − level)·B⌉ largest (CVaR at the level)."""
    if cfg.risk == "mean":
        return jnp.mean(per)
    k = max(1, math.ceil((1.0 - cfg.cvar_level) * per.shape[0] - 1e-9))
    return jnp.mean(lax.top_k(per, k)[0])


def hinge(x, sharpness):
    """Smooth hinge softplus(κ x)/κ ≥ max(x, 0)."""
    return jax.nn.softplus(sharpness * x) / sharpness


def loop_rates(gains, eps: float):
    """The linear rates near zero error whose max is ``fastest_rate`` (differentiable).

    Observer, per joint: κ1 + κ4 + κ2·s(α1) + κ3·s(β1); control loops:
    k0 (resp. k1) + α·s(2 − m/n) + β·s(m/n); s(p) = (2 − p)·eps^(p − 1) is the
    regularised signed power's slope at 0. Returns a 1-D array.
    """
    mn = gains.m / gains.n
    slope = lambda p: (2.0 - p) * eps ** (p - 1.0)  # noqa: E731
    obs = (jnp.asarray(gains.kappa1) + jnp.asarray(gains.kappa4)
           + jnp.asarray(gains.kappa2) * slope(jnp.max(jnp.asarray(gains.alpha1)))
           + jnp.asarray(gains.kappa3) * slope(jnp.min(jnp.asarray(gains.beta1))))
    pw = jnp.max(jnp.asarray(gains.alpha)) * slope(2.0 - mn) + jnp.max(
        jnp.asarray(gains.beta)) * slope(mn)
    ctl = jnp.stack([jnp.max(jnp.asarray(gains.k0)), jnp.max(jnp.asarray(gains.k1))]) + pw
    return jnp.concatenate([jnp.ravel(obs), ctl])


class Breakdown(NamedTuple):
    """Objective and its parts (scalars, means over the batch unless stated).

    Attributes:
      objective: cost + penalty (what the tuners minimise on training).
      cost: mean of the per-scenario cost (what the held-out set scores).
      penalty: the constraint penalty.
      ise, tau2, chattering: means of the terms.
      peak: max over the batch of the peak torque [N m].
      T5: the fixed-time bound [s].
      rate_dt: ρ(g)·dt / 2.785 (RK4 stable below 1).
      n_bad: number of scenarios with a non-finite cost.
      t_conv: max over the batch of the convergence time [s].
      median_ise: median over the batch of ∫‖e1‖² dt.
    """

    objective: Any
    cost: Any
    penalty: Any
    ise: Any
    tau2: Any
    chattering: Any
    peak: Any
    T5: Any
    rate_dt: Any
    n_bad: Any
    t_conv: Any = 0.0
    median_ise: Any = 0.0


def constraint_values(gains, cfg: ObjectiveConfig):
    """(T5, ρ·dt/2.785) of ``gains``."""
    t5 = jnp.max(jnp.asarray(fixed_time_bounds(gains).T5))
    rate = jnp.max(loop_rates(gains, float(cfg.eps))) * cfg.dt / RK4_REAL_STABILITY
    return t5, rate


def breakdown(gains, scenarios, cfg: ObjectiveConfig, model=None, reference=None,
              lambda_tau=None) -> Breakdown:
    """The objective on a batch of scenarios, with its parts (``lambda_tau``, if
    given, overrides ``cfg.lambda_tau`` and may be traced)."""
    terms = batch_terms(gains, scenarios, cfg, model, reference)
    per = per_scenario_cost(terms, cfg, lambda_tau)
    t5, rate = constraint_values(gains, cfg)
    k = cfg.penalty_sharpness
    pen = cfg.penalty_weight * (
        hinge(t5 / cfg.T_target - 1.0, k)
        + jnp.mean(hinge(terms.soft_peak / cfg.tau_max - 1.0, k))
        + hinge(rate / cfg.stability_margin - 1.0, k)
    )
    if math.isfinite(cfg.ise_max):
        pen = pen + cfg.penalty_weight * hinge(jnp.mean(terms.ise) / cfg.ise_max - 1.0, k)
    cost = combine(per, cfg)
    return Breakdown(cost + pen, cost, pen, jnp.mean(terms.ise), jnp.mean(terms.tau2),
                     jnp.mean(terms.chattering), jnp.max(terms.peak), t5, rate,
                     jnp.sum(~jnp.isfinite(per)), jnp.max(terms.t_conv),
                     jnp.median(terms.ise))


def objective(gains, scenarios, cfg: ObjectiveConfig, model=None, reference=None):
    """The training objective J + P, a scalar (differentiable in ``gains``)."""
    return breakdown(gains, scenarios, cfg, model, reference).objective


def is_feasible(b: Breakdown, cfg: ObjectiveConfig) -> bool:
    """Hard constraints on concrete values: T5 ≤ T_target, every peak ≤ τ_max,
    RK4 stable with margin, mean ISE ≤ ise_max, and every rollout finite."""
    return bool(float(b.T5) <= cfg.T_target and float(b.peak) <= cfg.tau_max
                and float(b.rate_dt) <= cfg.stability_margin and int(b.n_bad) == 0
                and float(b.ise) <= cfg.ise_max and math.isfinite(float(b.cost)))
