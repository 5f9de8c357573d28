"""The tuning objective: a batch of closed-loop rollouts reduced online.

For gains g and a batch of scenarios s_1 … s_B (initial state, true plant,
force; :mod:`ftdo_jax.scenarios`), the cost is

    J(g) = (1/B) Σ_b [ ∫‖e1‖² dt + λ_τ ∫‖τ‖² dt + λ_c · chattering + λ_p · τ̂_peak
                      + λ_ss ∫_{t ≥ t_ss} ‖e1‖² dt + λ_cs · chattering_ss ]_b

with the integrals and the chattering exactly as :func:`ftdo_jax.trajectory_metrics`
defines them (rectangle rule over samples 0 … N−1; chattering Σ_k Σ_j
|τ_{k+1} − τ_k| / t_final over samples 0 … N; chattering_ss the same sum over
the steps that start at t ≥ t_ss, per second of that window). The last two
terms weigh the steady state after t_ss (e.g. T5): the residual error band and
the chattering that a sampled controller (``control``) leaves there; they are
off (weight 0) by default. The training objective adds
smooth penalties for the user's constraints,

    P(g) = μ · [ h(T5(g)/T_target − 1) + (1/B) Σ_b h(τ̂_peak,b/τ_max − 1)
                 + h(ρ(g)·dt / (c·2.785) − 1) ],    h(x) = softplus(κ x)/κ,

where T5 is the closed-form bound (eq. 37 + eq. 29, differentiable),
τ̂_peak = T·logsumexp(|τ|/T) ≥ max |τ| is a smooth peak torque, and ρ(g) the
fastest linear rate of the loop (:func:`ftdo_jax.stability.loop_rates`), so
that ρ·dt ≤ c·2.785 keeps RK4 inside its real stability interval with margin
c < 1.

Every quantity is an online sum of :mod:`ftdo_jax.online` (the study's
accumulator) in the one rollout's carry: memory is O(B), not O(B·N). For
reverse-mode gradients every step runs under ``jax.checkpoint``, in
checkpointed chunks of K steps (:func:`ftdo_jax.integrate.rollout`): one carry
per chunk plus one chunk's carries are kept, O(N/K + K), ~ √N for K ~ √N.
A rollout that diverges (non-finite, or |q| > ``q_bound``) freezes at its
last good state, and its cost is +inf.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ftdo_jax import validate
from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.batch import closed_loop_batch
from ftdo_jax.bounds import fixed_time_bounds
from ftdo_jax.controllers import get_controller
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import Recorder
from ftdo_jax.online import sums_recorder
from ftdo_jax.reference import as_reference
from ftdo_jax.sampled import ControlConfig
from ftdo_jax.scenarios import sampled_control, scenario_setup, wrap_for_scenario
from ftdo_jax.stability import RK4_REAL_STABILITY, loop_rates


def packaged_defaults() -> dict:
    """The objective's defaults as ``ftdo tune`` ships them, read from the
    packaged ``default.toml`` (``ftdo_jax/tune/default.toml``): its
    ``[objective]`` table, and ``[tune] objective`` and ``cvar_level`` (how
    the batch's costs combine) as ``risk`` and ``cvar_level``."""
    import tomllib
    from importlib.resources import files

    data = tomllib.loads((files("ftdo_jax.tune") / "default.toml").read_text())
    return {**data["objective"], "risk": data["tune"]["objective"],
            "cvar_level": data["tune"]["cvar_level"]}


#: :class:`ObjectiveConfig`'s defaults (:func:`packaged_defaults`): the library
#: and ``ftdo tune`` read them from the one file.
DEFAULTS = packaged_defaults()


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """Static settings of the objective (hashable, so jitted functions key on it).

    The defaults are :data:`DEFAULTS`, read from the packaged ``default.toml``
    (the file ``ftdo tune`` runs on), for every key that file names; ``tol``,
    ``conv_sharpness``, ``ise_max`` and ``q_bound`` default here.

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
      q_bound: |q| beyond this [rad] counts as divergence (as in ``simulate``);
        a diverged rollout's cost is +inf.
      lambda_ise_ss: weight λ_ss of the steady-state ISE ∫_{t ≥ t_ss} ‖e1‖² dt.
      lambda_chattering_ss: weight λ_cs of the steady-state chattering
        [rad² s / (N m/s)].
      t_ss: start of the steady-state window [s] (< t_final when a
        steady-state weight is on).
      control: a :class:`~ftdo_jax.sampled.ControlConfig` (``[control]``): the
        rollouts run the sampled controller; None: the continuous loop. The
        stability constraint is then explicit Euler's at the period,
        ρ·T ≤ c·2, instead of RK4's at dt.
    """

    t_final: float = DEFAULTS["t_final"]
    dt: float = DEFAULTS["dt"]
    eps: float = DEFAULTS["eps"]
    lambda_tau: float = DEFAULTS["lambda_tau"]
    lambda_chattering: float = DEFAULTS["lambda_chattering"]
    T_target: float = DEFAULTS["T_target"]
    tau_max: float = DEFAULTS["tau_max"]
    stability_margin: float = DEFAULTS["stability_margin"]
    penalty_weight: float = DEFAULTS["penalty_weight"]
    penalty_sharpness: float = DEFAULTS["penalty_sharpness"]
    peak_temperature: float = DEFAULTS["peak_temperature"]
    checkpoint_chunk: Any = DEFAULTS["checkpoint_chunk"]
    controller: str = DEFAULTS["controller"]
    lambda_peak: float = DEFAULTS["lambda_peak"]
    risk: str = DEFAULTS["risk"]
    cvar_level: float = DEFAULTS["cvar_level"]
    lambda_ise_ss: float = DEFAULTS["lambda_ise_ss"]
    lambda_chattering_ss: float = DEFAULTS["lambda_chattering_ss"]
    t_ss: float = DEFAULTS["t_ss"]
    tol: float = 1e-3
    conv_sharpness: float = 0.1
    ise_max: float = math.inf
    q_bound: float = 100.0
    control: Any = None

    def __post_init__(self):
        for name in ("t_final", "dt", "T_target", "tau_max", "penalty_sharpness",
                     "peak_temperature", "tol", "conv_sharpness", "q_bound"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"objective.{name}", v, "must be a finite number > 0")
        for name in ("lambda_tau", "lambda_chattering", "penalty_weight", "lambda_peak",
                     "lambda_ise_ss", "lambda_chattering_ss"):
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
        v = self.t_ss
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v < 0 or (self.steady_state and v >= self.t_final):
            raise ConfigError("objective.t_ss", v, "must be a number >= 0 [s], below "
                              f"t_final = {self.t_final:g} s when a steady-state weight is on")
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
        c = self.control
        if c is not None:
            if not isinstance(c, ControlConfig):
                raise ConfigError("objective.control", type(c).__name__,
                                  "must be a ControlConfig (a [control] table) or none")
            if c.sampled:
                c.ticks(self.dt)

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))

    @property
    def steady_state(self) -> bool:
        """Whether the cost weighs the steady state (λ_ss or λ_cs > 0): the
        rollouts then also keep its sums."""
        return bool(self.lambda_ise_ss or self.lambda_chattering_ss)

    @property
    def chunk(self) -> int:
        """Steps per checkpointed chunk (0: none)."""
        if self.checkpoint_chunk != "auto":
            return int(self.checkpoint_chunk)
        return divisor_near_sqrt(self.n_steps)

    @classmethod
    def from_dict(cls, d: dict | None) -> "ObjectiveConfig":
        d = dict(d or {})
        validate.known_keys("objective", d, (f.name for f in dataclasses.fields(cls)))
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
      diverged: the rollout diverged (non-finite, or |q| beyond ``q_bound``);
        its state, and so its terms, froze at the last good step.
      ise_ss: ∫_{t ≥ t_ss} ‖e1‖² dt (rectangle rule over the samples
        t_ss ≤ t_k < t_final) [rad² s]; 0 unless kept (``steady_state``).
      chattering_ss: Σ|Δτ| over the steps that start at t ≥ t_ss, per second
        of them [N m/s] (as :func:`ftdo_jax.trajectory_metrics`); 0 unless kept.
    """

    ise: Any
    tau2: Any
    chattering: Any
    peak: Any
    soft_peak: Any
    t_conv: Any = 0.0
    soft_conv: Any = 0.0
    diverged: Any = False
    ise_ss: Any = 0.0
    chattering_ss: Any = 0.0


#: Arms of at least this many joints take the compact RK4 step in the objective's
#: rollout (:func:`ftdo_jax.integrate.rk4_step`): one copy of the vector field in
#: the program instead of two, the same values. A gradient through a 6-joint
#: spatial arm's dynamics is compile-bound (docs/spatial.md, "Tuning").
COMPACT_JOINTS = 4
#: The online sums of :mod:`ftdo_jax.online` that the objective's terms need.
TERM_SUMS = ("last_over", "sum_sq", "peak", "chatter", "prev_tau", "tau_sq", "lse", "soft_out")
#: ... and those of the steady-state terms (``ObjectiveConfig.steady_state``).
STEADY_SUMS = ("ss_chatter", "ss_ise")


def terms_recorder(cfg: ObjectiveConfig, n_joints: int, dtype, *,
                   steady_state: bool | None = None) -> Recorder:
    """The :class:`~ftdo_jax.integrate.Recorder` of the objective's terms: the
    online sums of :mod:`ftdo_jax.online` (the study's accumulator), turned into
    :class:`RolloutTerms` (without ``diverged``, which the rollout adds).

    With ``steady_state`` (default ``cfg.steady_state``) it also keeps the
    steady-state sums after ``cfg.t_ss``: the chattering over that window and
    Σ_{t_ss ≤ t_k < t_N} ‖e1‖²."""
    dt, temp = float(cfg.dt), float(cfg.peak_temperature)
    steady = cfg.steady_state if steady_state is None else steady_state

    def finish(acc, n_steps):
        t_fin = jnp.asarray(n_steps, dtype) * dt
        t_conv = jnp.maximum(acc.last_over, 0).astype(dtype) * dt
        zero = jnp.zeros_like(acc.peak)
        terms = RolloutTerms(dt * acc.sum_sq, dt * acc.tau_sq, acc.chatter / t_fin, acc.peak,
                             temp * acc.lse, t_conv, dt * acc.soft_out, ise_ss=zero,
                             chattering_ss=zero)
        if steady:
            ss = acc.ss_chatter / (jnp.maximum(acc.ss_count, 1).astype(dtype) * dt)
            terms = terms._replace(chattering_ss=ss, ise_ss=dt * acc.ss_ise)
        return terms

    return sums_recorder(n_joints, dtype, TERM_SUMS + (STEADY_SUMS if steady else ()), finish,
                         tol=float(cfg.tol), temperature=temp,
                         sharpness=float(cfg.conv_sharpness), t_ss=float(cfg.t_ss))


def batch_terms(gains, scenarios, cfg: ObjectiveConfig, model=None, reference=None, *,
                layout: str = "soa", steady_state: bool | None = None) -> RolloutTerms:
    """The running integrals of a batch of scenarios (leading axis B), O(B) memory.

    The one rollout of the closed loop (:func:`ftdo_jax.batch.closed_loop_batch`,
    the study's) with :func:`terms_recorder`; every step under
    ``jax.checkpoint``, in checkpointed chunks of ``cfg.chunk`` steps.

    Args:
      gains: the controller's gains (traced leaves allowed), shared by the batch.
      scenarios: a :class:`ftdo_jax.scenarios.Scenario` with a leading batch axis.
      cfg: the objective's settings.
      model: the controller's nominal arm (default ``TwoLinkArm()``).
      reference: q_d(t) (default [sin t, cos t]).
      layout: ``"soa"`` (struct of arrays) or ``"vmap"``.
      steady_state: keep the steady-state terms (default ``cfg.steady_state``).

    Returns:
      :class:`RolloutTerms` of (B,) arrays.
    """
    dtype = scenarios.q0.dtype
    n = int(scenarios.q0.shape[-1])
    model = as_arrays(TwoLinkArm() if model is None else model, dtype)
    reference = as_arrays(as_reference(reference, n), dtype)
    proto = jax.tree_util.tree_map(lambda x: x[0], scenarios)
    ctrl, _ = wrap_for_scenario(get_controller(cfg.controller), gains, proto, cfg.dt)
    control = sampled_control(cfg.control, proto, cfg.dt)
    r = closed_loop_batch(ctrl, float(cfg.eps), scenario_setup(cfg.controller, cfg.dt, control),
                          scenarios, (gains, model, reference),
                          recorder=terms_recorder(cfg, n, dtype, steady_state=steady_state),
                          dt=float(cfg.dt),
                          n_steps=cfg.n_steps, layout=layout, q_bound=float(cfg.q_bound),
                          include_final=True, checkpoint=cfg.chunk or True, control=control,
                          max_delay=proto.max_delay, compact=n >= COMPACT_JOINTS)
    return r.record._replace(diverged=r.diverged)


def rollout_terms(gains, scenario, cfg: ObjectiveConfig, model=None, reference=None
                  ) -> RolloutTerms:
    """:func:`batch_terms` of one (unbatched) scenario: :class:`RolloutTerms` of scalars."""
    one = jax.tree_util.tree_map(lambda x: x[None], scenario)
    return jax.tree_util.tree_map(lambda x: x[0], batch_terms(gains, one, cfg, model, reference))


def per_scenario_cost(terms: RolloutTerms, cfg: ObjectiveConfig, lambda_tau=None,
                      lambda_chattering=None):
    """∫‖e1‖² + λ_τ ∫‖τ‖² + λ_c · chattering + λ_p · τ̂_peak + λ_ss ∫_{t≥t_ss} ‖e1‖²
    + λ_cs · chattering_ss, per scenario (``lambda_tau`` and ``lambda_chattering``
    override cfg's, and may be traced: the Pareto tuner); +inf for a diverged
    rollout, so that it counts in ``Breakdown.n_bad``."""
    lam = cfg.lambda_tau if lambda_tau is None else lambda_tau
    lam_c = cfg.lambda_chattering if lambda_chattering is None else lambda_chattering
    cost = terms.ise + lam * terms.tau2 + lam_c * terms.chattering
    if cfg.lambda_peak:
        cost = cost + cfg.lambda_peak * terms.soft_peak
    if cfg.lambda_ise_ss:
        cost = cost + cfg.lambda_ise_ss * terms.ise_ss
    if cfg.lambda_chattering_ss:
        cost = cost + cfg.lambda_chattering_ss * terms.chattering_ss
    return jnp.where(terms.diverged, jnp.inf, cost)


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
      ise_ss, chattering_ss: means of the steady-state terms (0 unless the
        cost weighs them).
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
    ise_ss: Any = 0.0
    chattering_ss: Any = 0.0


#: Explicit Euler's stability limit on the negative real axis: |λ T| ≤ 2.
EULER_REAL_STABILITY = 2.0


def constraint_values(gains, cfg: ObjectiveConfig):
    """(T5, ρ·dt/2.785) of ``gains`` (ρ·T/2 for a sampled controller of period T,
    whose state is integrated by explicit Euler)."""
    t5 = jnp.max(jnp.asarray(fixed_time_bounds(gains).T5))
    rho = jnp.max(loop_rates(gains, float(cfg.eps)))
    if cfg.control is not None and cfg.control.sampled:
        return t5, rho * cfg.control.period / EULER_REAL_STABILITY
    return t5, rho * cfg.dt / RK4_REAL_STABILITY


def breakdown(gains, scenarios, cfg: ObjectiveConfig, model=None, reference=None,
              lambda_tau=None, lambda_chattering=None) -> Breakdown:
    """The objective on a batch of scenarios, with its parts (``lambda_tau`` and
    ``lambda_chattering``, if given, override cfg's and may be traced)."""
    terms = batch_terms(gains, scenarios, cfg, model, reference)
    per = per_scenario_cost(terms, cfg, lambda_tau, lambda_chattering)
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
                     jnp.median(terms.ise), jnp.mean(terms.ise_ss),
                     jnp.mean(terms.chattering_ss))


def objective(gains, scenarios, cfg: ObjectiveConfig, model=None, reference=None):
    """The training objective J + P, a scalar (differentiable in ``gains``)."""
    return breakdown(gains, scenarios, cfg, model, reference).objective


def is_feasible(b: Breakdown, cfg: ObjectiveConfig) -> bool:
    """Hard constraints on concrete values: T5 ≤ T_target, every peak ≤ τ_max,
    RK4 stable with margin, mean ISE ≤ ise_max, and every rollout finite."""
    return bool(float(b.T5) <= cfg.T_target and float(b.peak) <= cfg.tau_max
                and float(b.rate_dt) <= cfg.stability_margin and int(b.n_bad) == 0
                and float(b.ise) <= cfg.ise_max and math.isfinite(float(b.cost)))
