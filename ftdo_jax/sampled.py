"""Sampled-data control: the controller as it runs on a computer at a fixed tick.

The paper's loop evaluates the law and the observer continuously, on the exact
q and q̇, with unlimited torque. On a real arm the controller runs at a fixed
period T: at each tick t_j = j·T it reads the encoders, estimates the
velocity, computes τ once and holds it (zero-order hold) until the next tick,
often some ticks late, under a torque limit. :class:`ControlConfig` says how;
:func:`make_sampled_loop` turns a controller into the pieces the one rollout
(:func:`ftdo_jax.integrate.rollout`) runs: a plant-only vector field that
applies the held torque, and a ``tick`` that runs the controller at the ticks.

At tick j, in order:

1. **Measure**: q_m = round(q / δ)·δ with δ = 2π/N (``encoder_counts`` N; the
   exact q without it). Its derivative is 1 (straight-through) or 0
   (``quantiser_gradient``).
2. **Velocity**: the true q̇ (``"true"``), the backward difference
   v = (q_m − q_m,prev)/T (``"difference"``; 0 at the first tick), or that
   difference through a first-order low-pass of cut-off f_c,
   v ← v + a·(d − v), a = 1 − exp(−2π f_c T) (``"filtered"``, the exact
   discretisation of the continuous filter for a held input).
3. **Law**: τ_c, ċ, ω̂ = law(t_j, q_m, v, c_j) (eqs. (15)–(21), (38) for B-FTTC).
4. **Delay and limit**: τ_c joins a queue of ``delay_ticks`` K torques; the
   torque applied from t_j on is the one computed at tick j − K (zero before
   the first), clipped to ±``torque_limit``.
5. **Controller state**: explicit Euler over the period, as embedded code does
   it, c_{j+1} = c_j + T·ċ (eqs. (30)–(31) for the FTDO's Γ). With
   ``observer_torque = "applied"`` (the default) an observer sees the torque
   actually applied over the period — ċ is corrected by M⁻¹(τ_a − τ_c)
   (``Controller.torque_feedback``) — so that neither the limit nor the delay
   is mistaken for a disturbance (anti-windup); ``"commanded"`` integrates the
   law's own τ_c. A controller without such an observer (no
   ``torque_feedback``: B-FTTC alone, the PD law, the NSTSMC) integrates its
   own state as the law says, either way.

Between ticks the plant integrates with RK4 at the plant step dt; the period
is a whole number of steps. ``period = None`` is the continuous loop,
unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ftdo_jax import validate
from ftdo_jax.arm import forward_dynamics, jacobian, mass_matrix, matvec, solve_small
from ftdo_jax.closed_loop import LoopOutputs, LoopState, external_force, make_vector_field
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import time_inputs

VELOCITY = ("true", "difference", "filtered")
OBSERVER_TORQUE = ("applied", "commanded")
QUANTISER_GRADIENT = ("straight_through", "zero")


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """How the controller runs: its tick, delay, sensors and actuator limit (hashable).

    Attributes:
      period: the tick T [s], a whole multiple of the plant step; None: the
        continuous loop of the paper.
      delay_ticks: K, τ computed at tick j is applied from tick j + K.
      encoder_counts: N per revolution: the law sees q rounded to 2π/N
        (None: the exact angle).
      velocity: "true", "difference" or "filtered" (module docstring).
      velocity_cutoff_hz: f_c of the "filtered" velocity [Hz].
      torque_limit: |τ_i| ≤ this on the applied torque [N m] (None: none).
      observer_torque: "applied" (anti-windup) or "commanded".
      quantiser_gradient: "straight_through" (d q_m / dq = 1) or "zero".
    """

    period: float | None = None
    delay_ticks: int = 0
    encoder_counts: int | None = None
    velocity: str = "true"
    velocity_cutoff_hz: float = 100.0
    torque_limit: float | None = None
    observer_torque: str = "applied"
    quantiser_gradient: str = "straight_through"

    def __post_init__(self):
        p = self.period
        if p is not None and (isinstance(p, bool) or not isinstance(p, (int, float))
                              or not math.isfinite(p) or p <= 0):
            raise ConfigError("control.period", p, "must be a number > 0 [s] (or none: "
                              "the continuous loop)")
        k = self.delay_ticks
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= 1000:
            raise ConfigError("control.delay_ticks", k, "must be an integer in [0, 1000]")
        n = self.encoder_counts
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 2):
            raise ConfigError("control.encoder_counts", n, "must be an integer >= 2 "
                              "(counts per revolution), or none")
        if self.velocity not in VELOCITY:
            raise ConfigError("control.velocity", self.velocity, f"allowed: {', '.join(VELOCITY)}")
        f = self.velocity_cutoff_hz
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not math.isfinite(f) or f <= 0:
            raise ConfigError("control.velocity_cutoff_hz", f, "must be a number > 0 [Hz]")
        lim = self.torque_limit
        if lim is not None and (isinstance(lim, bool) or not isinstance(lim, (int, float))
                                or not lim > 0):
            raise ConfigError("control.torque_limit", lim, "must be a number > 0 [N m], or none")
        if self.observer_torque not in OBSERVER_TORQUE:
            raise ConfigError("control.observer_torque", self.observer_torque,
                              f"allowed: {', '.join(OBSERVER_TORQUE)}")
        if self.quantiser_gradient not in QUANTISER_GRADIENT:
            raise ConfigError("control.quantiser_gradient", self.quantiser_gradient,
                              f"allowed: {', '.join(QUANTISER_GRADIENT)}")
        if p is None and (k or n is not None or self.velocity != "true" or lim is not None):
            raise ConfigError("control.period", None, "delay, encoder counts, a velocity "
                              "estimate and a torque limit need a controller period")

    @property
    def sampled(self) -> bool:
        return self.period is not None

    def ticks(self, dt: float) -> int:
        """Plant steps per tick; ConfigError unless the period is a whole multiple of ``dt``."""
        r = self.period / dt
        steps = int(round(r))
        if steps < 1 or abs(r - steps) > 1e-9 * max(1.0, r):
            raise ConfigError("control.period", self.period,
                              f"must be a whole multiple of the plant step dt = {dt:g} s "
                              f"(it is {r:.6g} steps)")
        return steps

    @classmethod
    def from_dict(cls, d: dict | None) -> "ControlConfig":
        """From a ``[control]`` TOML table; ConfigError on unknown keys."""
        d = dict(d or {})
        validate.known_keys("control", d, (f.name for f in dataclasses.fields(cls)))
        return cls(**d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: The keys of a ``[control]`` TOML table.
CONTROL_KEYS = tuple(f.name for f in dataclasses.fields(ControlConfig))


class TickParams(NamedTuple):
    """The numbers of a sampled controller (Python numbers, or per-sample arrays
    when a study draws them: the ``sampling`` family).

    Attributes:
      steps: plant steps per tick (the period is ``steps``·dt).
      delay: K, ticks between computing a torque and applying it
        (at most the loop's ``max_delay``).
      resolution: the encoder's step 2π/N [rad] (0: exact angles).
      limit: the applied torque's bound [N m] (inf: none).
      cutoff_hz: the velocity filter's cut-off [Hz].
    """

    steps: Any
    delay: Any
    resolution: Any
    limit: Any
    cutoff_hz: Any


def tick_params(control: "ControlConfig", dt: float) -> TickParams:
    """The :class:`TickParams` of a sampled ``control`` at plant step ``dt``."""
    n = control.encoder_counts
    return TickParams(control.ticks(dt), control.delay_ticks,
                      0.0 if n is None else 2 * math.pi / n,
                      math.inf if control.torque_limit is None else float(control.torque_limit),
                      float(control.velocity_cutoff_hz))


class SampledState(NamedTuple):
    """The discrete state of a sampled controller (held between ticks).

    Attributes:
      inner: the controller's own state (the FTDO's Γ), updated at the ticks.
      queue: (K + 1, n) torques computed at the last K + 1 ticks, oldest first;
        ``queue[0]`` is applied (after the limit).
      q_prev: (n,) the measured angle of the previous tick.
      velocity: (n,) the velocity estimate of the last tick.
      omega_hat: (n,) the controller's ω̂ of the last tick.
    """

    inner: Any
    queue: Any
    q_prev: Any
    velocity: Any
    omega_hat: Any


class Loop(NamedTuple):
    """The closed loop's pieces for :func:`ftdo_jax.integrate.rollout`.

    Attributes:
      vector_field: ``f(t, y: LoopState, args: LoopArgs) -> (dy, LoopOutputs)``.
      tick: ``tick(k, t, y, args) -> y`` before step k (None: continuous loop).
      init: ``init(args, q0, dq0) -> LoopState``.
    """

    vector_field: Any
    tick: Any
    init: Any


def make_loop(controller, eps: float, *, dt: float, control: ControlConfig | None = None,
              model_is_plant: bool = False, max_delay: int | None = None) -> Loop:
    """The continuous loop (``control`` None or without a period:
    :func:`~ftdo_jax.closed_loop.make_vector_field`) or the sampled one
    (:func:`make_sampled_loop`; ``max_delay``: per-sample numbers), as the one
    rollout runs them."""
    if control is not None and control.sampled:
        return make_sampled_loop(controller, eps, control, dt, model_is_plant=model_is_plant,
                                 max_delay=max_delay)

    def init(args, q0, dq0):
        return LoopState(q0, dq0, controller.init(args.gains, q0, dq0))

    return Loop(make_vector_field(controller, eps, model_is_plant=model_is_plant), None, init)


def quantise(q, counts, gradient: str):
    """q rounded to multiples of 2π/``counts``; derivative 1 or 0 (``gradient``)."""
    return quantise_to(q, 2 * math.pi / counts, gradient)


def quantise_to(q, resolution, gradient: str):
    """q rounded to multiples of ``resolution`` (0: q itself); derivative 1 or 0."""
    safe = jnp.where(resolution > 0, resolution, 1.0)
    qm = jnp.where(resolution > 0, jnp.round(q / safe) * safe, q)
    if gradient == "zero":
        return lax.stop_gradient(qm)
    return q + lax.stop_gradient(qm - q)


def make_sampled_loop(controller, eps: float, control: ControlConfig, dt: float, *,
                      model_is_plant: bool = False, max_delay: int | None = None) -> Loop:
    """The sampled closed loop: a plant vector field with the held torque, and the tick.

    Args:
      controller: a :class:`~ftdo_jax.controllers.Controller`.
      eps: signed-power regularisation (static).
      control: a sampled :class:`ControlConfig` (``period`` set): its
        velocity estimate, observer torque and quantiser gradient, and (unless
        ``max_delay`` is given) its numbers.
      dt: the plant's RK4 step [s].
      model_is_plant: the controller's model is the plant (``args.model`` not read).
      max_delay: the numbers come per sample from ``args.control``
        (:class:`TickParams`, a study's ``sampling`` family), with delays of
        at most ``max_delay`` ticks; None: they are ``control``'s.

    Returns:
      A :class:`Loop`: ``vector_field(t, y, args)`` (the plant, with
      zero derivative for the held controller state), ``tick(k, t, y, args)``
      (runs the controller when k is a multiple of the steps per tick; the
      state unchanged otherwise) and ``init(args, q0, dq0) -> LoopState``.
    """
    if not control.sampled:
        raise ConfigError("control.period", None, "make_sampled_loop needs a period")
    per_sample = max_delay is not None
    static = None if per_sample else tick_params(control, dt)
    K = max_delay if per_sample else control.delay_ticks

    def params(args) -> TickParams:
        return args.control if per_sample else static

    def measure(q, p):
        if not per_sample and p.resolution == 0:
            return q
        return quantise_to(q, p.resolution, control.quantiser_gradient)

    def applied(queue, p):
        if per_sample:  # the command of K ticks ago, K per sample: a select, no gather
            tau = sum(jnp.where(p.delay == K - i, queue[i], 0.0) for i in range(K + 1))
        else:
            tau = queue[0]
        if not per_sample and math.isinf(p.limit):
            return tau
        return jnp.clip(tau, -p.limit, p.limit)

    @time_inputs(external_force)
    def vector_field(t, y, args, force):
        model = args.plant if model_is_plant else args.model
        tau = applied(y.ctrl.queue, params(args))
        ddq = forward_dynamics(args.plant, y.q, y.dq, tau, force)
        if model_is_plant:
            jf = matvec(jnp.swapaxes(jacobian(args.plant, y.q), 0, 1), force)
            omega = -solve_small(mass_matrix(args.plant, y.q), jf)
        else:
            omega = ddq - forward_dynamics(model, y.q, y.dq, tau)
        zero = jax.tree_util.tree_map(jnp.zeros_like, y.ctrl)
        return LoopState(y.dq, ddq, zero), LoopOutputs(args.reference(t), tau, omega,
                                                       y.ctrl.omega_hat)

    def velocity(s: SampledState, qm, dq, first, p, T):
        if control.velocity == "true":
            return dq
        diff = jnp.where(first, jnp.zeros_like(qm), (qm - s.q_prev) / T)
        if control.velocity == "difference":
            return diff
        if per_sample:
            alpha = 1.0 - jnp.exp(-2 * math.pi * p.cutoff_hz * T)
        else:
            alpha = 1.0 - math.exp(-2 * math.pi * p.cutoff_hz * T)
        return s.velocity + alpha * (diff - s.velocity)

    def run_law(k, t, y, args):
        s, p = y.ctrl, params(args)
        T = p.steps * dt
        model = args.plant if model_is_plant else args.model
        qm = measure(y.q, p)
        v = velocity(s, qm, y.dq, k == 0, p, T)
        tau_c, dc, omega_hat = controller.law(t, qm, v, s.inner, args.gains, model,
                                              args.reference, eps)
        queue = jnp.concatenate([s.queue[1:], tau_c[None]], axis=0)
        if controller.torque_feedback is not None and control.observer_torque == "applied":
            dc = controller.torque_feedback(dc, model, qm, applied(queue, p) - tau_c)
        inner = jax.tree_util.tree_map(lambda c, d: c + T * d, s.inner, dc)
        return LoopState(y.q, y.dq, SampledState(inner, queue, qm, v, omega_hat))

    def tick(k, t, y, args):
        steps = params(args).steps
        if not per_sample and steps == 1:
            return run_law(k, t, y, args)
        ticked = run_law(k, t, y, args)
        now = (k % steps) == 0
        return jax.tree_util.tree_map(lambda a, b: jnp.where(now, a, b), ticked, y)

    def init(args, q0, dq0):
        qm = measure(q0, params(args))
        v0 = dq0 if control.velocity == "true" else jnp.zeros_like(q0)
        inner = controller.init(args.gains, qm, v0)
        zeros = jnp.zeros_like(q0)
        return LoopState(q0, dq0, SampledState(inner, jnp.zeros((K + 1,) + q0.shape, q0.dtype),
                                               qm, v0, zeros))

    return Loop(vector_field, tick, init)
