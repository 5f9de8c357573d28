"""Scenarios for robustness studies, drawn from a PRNG key.

A scenario is everything a study varies from one closed-loop run to the next:
the initial state, the true plant (the controller keeps its nominal model), the
end-effector force, and optional measurement noise and actuator saturation.
``draw_scenarios(key, n, config)`` draws a batch (a :class:`Scenario` whose
leaves all have a leading axis of length n); sample i is drawn from
``jax.random.fold_in(key, i)`` alone, so it is the same whatever n, the chunk
it falls in, or the device that runs it.

Families (``ScenarioConfig.families``, combinable):

- ``sinusoid``: the paper's force f_i = a_i sin(w_i t + φ_i), with a_i, w_i
  uniform in their ranges and φ_i uniform in [0, 2π), per force axis;
- ``multisine``: K band-limited components per axis, frequencies uniform in the
  band, amplitudes uniform, phases uniform;
- ``step``: a constant force switched on at a random time;
- ``pulse``: a constant force on during [t_on, t_on + width);
- ``model_error``: the plant's masses, inertias and centres of mass scaled by
  (1 + δ), δ uniform in ±p % independently per parameter (lengths and g are
  kept: the kinematics are known);
- ``payload``: a point mass at the tip of the last link, uniform in its range;
- ``initial_state``: q0 and q̇0 uniform in boxes;
- ``noise``: Gaussian measurement noise on q and q̇ fed to the control law,
  piecewise constant over each step, seeded per step with ``fold_in``;
- ``saturation``: |τ| ≤ τ_max on the applied torque.

All forces are pure functions of t (one :class:`ScenarioForce` pytree holds the
sum of every family; unused parts are zero), so no per-step randomness is
needed except for noise. Noise and saturation are controller wrappers
(:func:`with_measurement_noise`, :func:`with_saturation`): the core closed
loop is untouched.

Example:
  >>> import jax
  >>> from ftdo_jax import Gains
  >>> from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios, simulate_scenario
  >>> batch = draw_scenarios(jax.random.PRNGKey(0), 8, ScenarioConfig())
  >>> one = jax.tree_util.tree_map(lambda x: x[0], batch)
  >>> traj = simulate_scenario(one, Gains(), controller="bfttc_ftdo", t_final=0.1)
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax import validate
from ftdo_jax._pytree import as_arrays, pytree_dataclass
from ftdo_jax.arm import TwoLinkArm, check_arm
from ftdo_jax.closed_loop import LoopArgs
from ftdo_jax.controllers import Controller, get_controller
from ftdo_jax.errors import ConfigError
from ftdo_jax.planar import PlanarArm, n_perturbation_factors, perturb_planar_arm
from ftdo_jax.runtime import unroll_threefry
from ftdo_jax.sampled import ControlConfig, TickParams
from ftdo_jax.spatial import SpatialArm, perturb_spatial_arm
from ftdo_jax.spatial import n_perturbation_factors as spatial_perturbation_factors
from ftdo_jax.stability import check_stable_dt
from ftdo_jax.tracing import concrete_array, is_concrete

DISTURBANCE_FAMILIES = ("sinusoid", "multisine", "step", "pulse")
#: The families drawn from the split of a sample's key (their order fixes the draws).
_SPLIT_FAMILIES = (*DISTURBANCE_FAMILIES, "model_error", "payload", "initial_state", "noise",
                   "saturation")
FAMILIES = (*_SPLIT_FAMILIES, "sampling")
#: ``fold_in`` of a sample's key for the ``sampling`` family (a stream of its own,
#: so the other families' draws are those of earlier versions).
_SAMPLING_STREAM = 0x53414D50

# --------------------------------------------------------------------------- forces


#: The terms of a :class:`ScenarioForce`.
FORCE_TERMS = ("sinusoid", "multisine", "step")


@pytree_dataclass(static=("terms",))
class ScenarioForce:
    """f(t) = sinusoid + multi-sine + step/pulse, shape (2,) (a pure function of t).

    Attributes:
      sin_amplitude, sin_frequency, sin_phase: (2,) the paper's sinusoid per axis.
      ms_amplitude, ms_frequency, ms_phase: (K, 2) multi-sine components.
      step_value: (2,) the step or pulse force [N].
      step_on, step_off: () the force is step_value for step_on ≤ t < step_off
        (step_off = +inf for a step).
      terms: static, the terms that are evaluated (a subset of
        :data:`FORCE_TERMS`); the others are zero by construction and cost
        nothing per step (:func:`draw_scenario` lists the families drawn).
    """

    sin_amplitude: Any = (0.0, 0.0)
    sin_frequency: Any = (0.0, 0.0)
    sin_phase: Any = (0.0, 0.0)
    ms_amplitude: Any = ((0.0, 0.0),)
    ms_frequency: Any = ((0.0, 0.0),)
    ms_phase: Any = ((0.0, 0.0),)
    step_value: Any = (0.0, 0.0)
    step_on: Any = 0.0
    step_off: Any = 0.0
    terms: tuple = FORCE_TERMS

    def __call__(self, t):
        f = jnp.zeros_like(jnp.asarray(self.sin_amplitude) * t)
        if "sinusoid" in self.terms:
            f = jnp.asarray(self.sin_amplitude) * jnp.sin(
                jnp.asarray(self.sin_frequency) * t + jnp.asarray(self.sin_phase))
        if "multisine" in self.terms:
            f = f + jnp.sum(jnp.asarray(self.ms_amplitude) * jnp.sin(
                jnp.asarray(self.ms_frequency) * t + jnp.asarray(self.ms_phase)), axis=0)
        if "step" in self.terms:
            on = (t >= self.step_on) & (t < self.step_off)
            f = f + jnp.where(on, jnp.asarray(self.step_value), 0.0)
        return f


def force_amplitude(force: ScenarioForce):
    """An upper bound on max_i |f_i(t)| over all t [N] (a scalar per force)."""
    a = (jnp.abs(jnp.asarray(force.sin_amplitude))
         + jnp.sum(jnp.abs(jnp.asarray(force.ms_amplitude)), axis=-2)
         + jnp.abs(jnp.asarray(force.step_value)))
    return jnp.max(a, axis=-1)


# --------------------------------------------------------------------------- scenario


@pytree_dataclass
class SamplingDraw:
    """A scenario's sampled controller (the ``sampling`` family).

    Attributes:
      period: () the controller's tick [s] (run as the nearest whole number of
        plant steps, at least one).
      delay: () int, ticks between computing a torque and applying it.
      resolution: () the encoder's step 2π/2^bits [rad].
      limit: () the applied torque's bound [N m].
    """

    period: Any
    delay: Any
    resolution: Any
    limit: Any


@pytree_dataclass(static=("noisy", "saturated", "max_delay"))
class Scenario:
    """One closed-loop run of a study (batched: a leading axis on every leaf).

    Attributes:
      q0, dq0: (n,) initial joint angles [rad] and rates [rad/s].
      plant: the true arm (perturbed by model error and payload).
      disturbance: a :class:`ScenarioForce`, callable t -> f (2,).
      noise_key: (2,) uint32 key data of the measurement noise.
      noise_q, noise_dq: () standard deviations of the noise on q [rad] and
        q̇ [rad/s].
      tau_max: () actuator limit [N m] (+inf when unsaturated).
      sampling: a :class:`SamplingDraw` (the ``sampling`` family), else None.
      noisy, saturated: static flags, whether the noise / saturation wrappers
        apply.
      max_delay: static, the largest delay the ``sampling`` family draws
        (None: the family is off).
    """

    q0: Any
    dq0: Any
    plant: Any
    disturbance: Any
    noise_key: Any
    noise_q: Any
    noise_dq: Any
    tau_max: Any
    sampling: Any = None
    noisy: bool = False
    saturated: bool = False
    max_delay: int | None = None


# --------------------------------------------------------------------------- config


def _pair(v, name):
    """A (low, high) range of floats with low <= high."""
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(name, v, "must be a pair [low, high]")
    lo, hi = v
    for x in (lo, hi):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ConfigError(name, v, "must hold two finite numbers")
    if lo > hi:
        raise ConfigError(name, list(v), "low must be <= high")
    return (float(lo), float(hi))


def _box(v, name):
    """A per-joint box: a scalar (broadcast) or a list of numbers."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = (v,)
    if not isinstance(v, (list, tuple)) or not v:
        raise ConfigError(name, v, "must be a number or a list of numbers, one per joint")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ConfigError(name, v, "must hold finite numbers")
    return tuple(float(x) for x in v)


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """Static settings of a scenario family (hashable; all ranges are [low, high]).

    Attributes:
      families: which families are drawn (see the module docstring).
      sin_amplitude: per-axis amplitude range of the sinusoid [N].
      sin_frequency: its angular frequency range [rad/s].
      multisine_components: K, the number of components per axis.
      multisine_amplitude: amplitude range of each component [N].
      multisine_band: angular frequency band [rad/s].
      step_amplitude: range of each axis of the step/pulse force [N].
      step_time: range of the switch-on time [s].
      pulse_width: range of the pulse duration [s].
      model_error_percent: p, δ uniform in ±p % (0 ≤ p < 100).
      payload_mass: range of the tip payload [kg].
      q0, dq0: the initial state when ``initial_state`` is off (per joint).
      q0_low, q0_high, dq0_low, dq0_high: the boxes of ``initial_state``
        (a number broadcasts to every joint).
      noise_q, noise_dq: noise standard deviations [rad], [rad/s].
      noise_hold: the noise is held constant over intervals of this length [s]
        (the integration step by default: one draw per step).
      tau_max: actuator limit [N m].
      sampling_period: range of the sampled controller's tick [s], drawn
        log-uniformly (``sampling``; the loop's ``[control]`` gives the
        velocity estimate and the observer's torque).
      sampling_delay: range of its delay [ticks], integers, both ends included.
      sampling_bits: range of its encoder's resolution [bits per revolution],
        integers, both ends included.
      sampling_torque_limit: range of its torque limit [N m].
    """

    families: tuple = ("sinusoid", "model_error", "initial_state")
    sin_amplitude: tuple = (0.0, 0.4)
    sin_frequency: tuple = (0.5, 2.0)
    multisine_components: int = 4
    multisine_amplitude: tuple = (0.0, 0.1)
    multisine_band: tuple = (0.5, 10.0)
    step_amplitude: tuple = (-0.4, 0.4)
    step_time: tuple = (0.5, 5.0)
    pulse_width: tuple = (0.1, 1.0)
    model_error_percent: float = 20.0
    payload_mass: tuple = (0.0, 0.2)
    q0: tuple = (0.2,)  # one value: every joint (so the defaults fit any arm)
    dq0: tuple = (0.0,)
    q0_low: tuple = (-1.0,)
    q0_high: tuple = (1.0,)
    dq0_low: tuple = (-0.5,)
    dq0_high: tuple = (0.5,)
    noise_q: float = 1e-4
    noise_dq: float = 1e-3
    noise_hold: float | None = None
    tau_max: float = 50.0
    sampling_period: tuple = (5e-4, 5e-3)
    sampling_delay: tuple = (0, 2)
    sampling_bits: tuple = (12, 20)
    sampling_torque_limit: tuple = (50.0, 500.0)

    def __post_init__(self):
        fams = self.families
        if isinstance(fams, str):
            fams = (fams,)
        if not isinstance(fams, (list, tuple)):
            raise ConfigError("families", fams, f"must be a list; allowed: {', '.join(FAMILIES)}")
        for f in fams:
            if f not in FAMILIES:
                raise ConfigError("family", f, f"unknown; allowed: {', '.join(FAMILIES)}")
        if "step" in fams and "pulse" in fams:
            raise ConfigError("family", ["step", "pulse"],
                              "step and pulse share one force term; choose one")
        set_ = object.__setattr__
        set_(self, "families", tuple(dict.fromkeys(fams)))
        for name in ("sin_amplitude", "sin_frequency", "multisine_amplitude", "multisine_band",
                     "step_amplitude", "step_time", "pulse_width", "payload_mass"):
            set_(self, name, _pair(getattr(self, name), name))
        for name in ("sin_amplitude", "multisine_amplitude", "pulse_width", "payload_mass",
                     "sin_frequency", "multisine_band"):
            if getattr(self, name)[0] < 0:
                raise ConfigError(name, list(getattr(self, name)), "must be >= 0")
        k = self.multisine_components
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ConfigError("multisine_components", k, "must be an integer >= 1")
        p = self.model_error_percent
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0 <= p < 100):
            raise ConfigError("model_error_percent", p, "must lie in [0, 100)")
        set_(self, "model_error_percent", float(p))
        for name in ("q0", "dq0", "q0_low", "q0_high", "dq0_low", "dq0_high"):
            set_(self, name, _box(getattr(self, name), name))
        for lo_name, hi_name in (("q0_low", "q0_high"), ("dq0_low", "dq0_high")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if len(lo) != len(hi) and 1 not in (len(lo), len(hi)):
                raise ConfigError(hi_name, list(hi), f"must have as many values as {lo_name}")
            n = max(len(lo), len(hi))
            lo, hi = (lo * n if len(lo) == 1 else lo), (hi * n if len(hi) == 1 else hi)
            if any(a > b for a, b in zip(lo, hi, strict=True)):
                raise ConfigError(f"{lo_name}/{hi_name}", [list(lo), list(hi)],
                                  "box low must be <= high in every joint")
            set_(self, lo_name, lo)
            set_(self, hi_name, hi)
        for name in ("noise_q", "noise_dq", "tau_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or (
                    name == "tau_max" and v <= 0):
                raise ConfigError(name, v, "must be a number > 0" if name == "tau_max"
                                  else "must be a number >= 0")
            set_(self, name, float(v))
        h = self.noise_hold
        if h is not None and (isinstance(h, bool) or not isinstance(h, (int, float))
                              or not math.isfinite(h) or h <= 0):
            raise ConfigError("noise_hold", h, "must be a number > 0 (or omitted: the step)")
        for name in ("sampling_period", "sampling_torque_limit"):
            set_(self, name, _pair(getattr(self, name), name))
            if getattr(self, name)[0] <= 0:
                raise ConfigError(name, list(getattr(self, name)), "must be > 0")
        for name, (lo, hi) in (("sampling_delay", (0, 1000)), ("sampling_bits", (2, 40))):
            v = getattr(self, name)
            if (not isinstance(v, (list, tuple)) or len(v) != 2 or any(
                    isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi for x in v)
                    or v[0] > v[1]):
                raise ConfigError(name, v, f"must be a pair [low, high] of integers in "
                                  f"[{lo}, {hi}], low <= high")
            set_(self, name, (int(v[0]), int(v[1])))

    @classmethod
    def from_dict(cls, d: dict | None) -> "ScenarioConfig":
        """A config from a dict (a ``[scenarios]`` TOML table); ConfigError on bad keys."""
        d = dict(d or {})
        fields = {f.name for f in dataclasses.fields(cls)}
        for k, v in d.items():
            if k not in fields:
                raise ConfigError(f"scenarios.{k}", v,
                                  f"unknown key; allowed: {', '.join(sorted(fields))}")
            if isinstance(v, list):
                d[k] = tuple(v)
        return cls(**d)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}

    def has(self, family: str) -> bool:
        return family in self.families

    def checked(self, n: int) -> "ScenarioConfig":
        """This config, checked for ``n`` joints: per-joint boxes of one value
        or ``n``, finite numbers (``tau_max`` = inf means no actuator limit),
        at most :data:`~ftdo_jax.validate.MAX_MULTISINE` multisine components."""
        for f in ("q0", "dq0", "q0_low", "q0_high", "dq0_low", "dq0_high"):
            v = getattr(self, f)
            if len(v) not in (1, n):
                raise ConfigError(f"scenarios.{f}", list(v),
                                  f"must have one value per joint ({n}) or one value")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "tau_max" or isinstance(v, str) or v is None:
                continue
            a = concrete_array(v)
            if a is not None and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise ConfigError(f"scenarios.{f.name}", a.tolist(),
                                  "must be finite (no NaN or inf)")
        if self.multisine_components > validate.MAX_MULTISINE:
            raise ConfigError("scenarios.multisine_components", self.multisine_components,
                              f"allowed: at most {validate.MAX_MULTISINE} components per axis")
        return self


#: The keys of a ``[scenarios]`` table: the fields of :class:`ScenarioConfig`.
SCENARIO_KEYS = tuple(f.name for f in dataclasses.fields(ScenarioConfig))


def _joint_box(values, n, name):
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise ConfigError(name, list(values), f"must have one value per joint ({n}) or one value")
    return values


# --------------------------------------------------------------------------- model error


@functools.singledispatch
def perturb_arm(arm, factors, payload):
    """The plant: ``arm`` with masses, inertias, centres of mass scaled by ``factors``
    and a point ``payload`` [kg] at the tip."""
    raise ConfigError("arm", type(arm).__name__,
                      "model_error/payload scenarios support TwoLinkArm, PlanarArm and SpatialArm only")


perturb_arm.register(PlanarArm)(perturb_planar_arm)
perturb_arm.register(SpatialArm)(perturb_spatial_arm)


def n_perturbed(arm) -> int:
    """How many factors :func:`perturb_arm` takes for ``arm``."""
    if isinstance(arm, TwoLinkArm):
        return 6
    if isinstance(arm, PlanarArm):
        return n_perturbation_factors(arm)
    if isinstance(arm, SpatialArm):
        return spatial_perturbation_factors(arm)
    raise ConfigError("arm", type(arm).__name__,
                      "model_error/payload scenarios support TwoLinkArm, PlanarArm and SpatialArm only")


@perturb_arm.register
def _(arm: TwoLinkArm, factors, payload):
    """Factors for (m1, m2, I1, I2, r1, r2); the payload at the tip of link 2 is
    merged into link 2 (mass, centre of mass and inertia by the parallel-axis rule)."""
    m1, m2, I1, I2, r1, r2 = (v * f for v, f in zip(
        (arm.m1, arm.m2, arm.I1, arm.I2, arm.r1, arm.r2), factors, strict=True))
    m2p = m2 + payload
    r2p = (m2 * r2 + payload * arm.l2) / m2p
    I2p = I2 + m2 * (r2 - r2p) ** 2 + payload * (arm.l2 - r2p) ** 2
    return arm.replace(m1=m1, I1=I1, r1=r1, m2=m2p, I2=I2p, r2=r2p)


# --------------------------------------------------------------------------- drawing


def _uniform(key, shape, rng, dtype):
    lo, hi = rng
    return jax.random.uniform(key, shape, dtype, minval=lo, maxval=hi)


def draw_scenario(key, config: ScenarioConfig, nominal_arm=None, dtype=None) -> Scenario:
    """One scenario from ``key`` (unbatched). Each family uses its own sub-key,
    so switching a family on or off leaves the others' draws unchanged."""
    cfg = config
    arm = TwoLinkArm() if nominal_arm is None else nominal_arm
    dtype = jnp.result_type(float) if dtype is None else dtype
    n = arm.n_joints
    ks = dict(zip(_SPLIT_FAMILIES, jax.random.split(key, len(_SPLIT_FAMILIES)), strict=True))
    u = functools.partial(_uniform, dtype=dtype)
    zeros2 = jnp.zeros(2, dtype)
    two_pi = (0.0, 2 * math.pi)

    # disturbance
    kw = {}
    if cfg.has("sinusoid"):
        k = jax.random.split(ks["sinusoid"], 3)
        kw.update(sin_amplitude=u(k[0], (2,), cfg.sin_amplitude),
                  sin_frequency=u(k[1], (2,), cfg.sin_frequency),
                  sin_phase=u(k[2], (2,), two_pi))
    else:
        kw.update(sin_amplitude=zeros2, sin_frequency=zeros2, sin_phase=zeros2)
    K = cfg.multisine_components
    if cfg.has("multisine"):
        k = jax.random.split(ks["multisine"], 3)
        kw.update(ms_amplitude=u(k[0], (K, 2), cfg.multisine_amplitude),
                  ms_frequency=u(k[1], (K, 2), cfg.multisine_band),
                  ms_phase=u(k[2], (K, 2), two_pi))
    else:
        z = jnp.zeros((1, 2), dtype)
        kw.update(ms_amplitude=z, ms_frequency=z, ms_phase=z)
    inf = jnp.asarray(jnp.inf, dtype)
    if cfg.has("pulse"):
        k = jax.random.split(ks["pulse"], 3)
        on = u(k[1], (), cfg.step_time)
        kw.update(step_value=u(k[0], (2,), cfg.step_amplitude), step_on=on,
                  step_off=on + u(k[2], (), cfg.pulse_width))
    elif cfg.has("step"):
        k = jax.random.split(ks["step"], 2)
        kw.update(step_value=u(k[0], (2,), cfg.step_amplitude),
                  step_on=u(k[1], (), cfg.step_time), step_off=inf)
    else:
        kw.update(step_value=zeros2, step_on=jnp.zeros((), dtype), step_off=jnp.zeros((), dtype))
    terms = tuple(t for t, on in zip(FORCE_TERMS, (cfg.has("sinusoid"), cfg.has("multisine"),
                                                    cfg.has("step") or cfg.has("pulse")),
                                      strict=True) if on)
    force = ScenarioForce(**kw, terms=terms)

    # plant
    from ftdo_jax._pytree import as_arrays

    plant = as_arrays(arm, dtype)
    if cfg.has("model_error") or cfg.has("payload"):
        p = cfg.model_error_percent / 100.0
        n_f = n_perturbed(arm)
        factors = (1.0 + u(ks["model_error"], (n_f,), (-p, p))) if cfg.has("model_error") \
            else jnp.ones(n_f, dtype)
        payload = u(ks["payload"], (), cfg.payload_mass) if cfg.has("payload") \
            else jnp.zeros((), dtype)
        plant = perturb_arm(plant, factors, payload)

    # initial state
    if cfg.has("initial_state"):
        k = jax.random.split(ks["initial_state"], 2)
        lo_q, hi_q = (jnp.asarray(_joint_box(b, n, nm), dtype) for b, nm in
                      ((cfg.q0_low, "q0_low"), (cfg.q0_high, "q0_high")))
        lo_v, hi_v = (jnp.asarray(_joint_box(b, n, nm), dtype) for b, nm in
                      ((cfg.dq0_low, "dq0_low"), (cfg.dq0_high, "dq0_high")))
        q0 = jax.random.uniform(k[0], (n,), dtype, lo_q, hi_q)
        dq0 = jax.random.uniform(k[1], (n,), dtype, lo_v, hi_v)
    else:
        q0 = jnp.asarray(_joint_box(cfg.q0, n, "q0"), dtype)
        dq0 = jnp.asarray(_joint_box(cfg.dq0, n, "dq0"), dtype)

    sampling = draw_sampling(jax.random.fold_in(key, _SAMPLING_STREAM), cfg, dtype) \
        if cfg.has("sampling") else None
    noisy, saturated = cfg.has("noise"), cfg.has("saturation")
    return Scenario(
        q0=q0, dq0=dq0, plant=plant, disturbance=force,
        noise_key=jax.random.key_data(ks["noise"]) if _is_typed_key(ks["noise"]) else ks["noise"],
        noise_q=jnp.asarray(cfg.noise_q if noisy else 0.0, dtype),
        noise_dq=jnp.asarray(cfg.noise_dq if noisy else 0.0, dtype),
        tau_max=jnp.asarray(cfg.tau_max if saturated else jnp.inf, dtype),
        sampling=sampling, noisy=noisy, saturated=saturated,
        max_delay=cfg.sampling_delay[1] if cfg.has("sampling") else None,
    )


def draw_sampling(key, cfg: ScenarioConfig, dtype) -> SamplingDraw:
    """The ``sampling`` family's draw: a log-uniform tick, integer delay and
    encoder bits, a uniform torque limit."""
    k = jax.random.split(key, 4)
    lo, hi = (math.log(x) for x in cfg.sampling_period)
    period = jnp.exp(_uniform(k[0], (), (lo, hi), dtype))
    delay = jax.random.randint(k[1], (), cfg.sampling_delay[0], cfg.sampling_delay[1] + 1)
    bits = jax.random.randint(k[2], (), cfg.sampling_bits[0], cfg.sampling_bits[1] + 1)
    resolution = (2 * math.pi) * jnp.exp2(-bits.astype(dtype))
    limit = _uniform(k[3], (), cfg.sampling_torque_limit, dtype)
    return SamplingDraw(period, delay.astype(jnp.int32), resolution, limit)


def _is_typed_key(k) -> bool:
    return jnp.issubdtype(k.dtype, jax.dtypes.prng_key)


def sample_keys(key, indices):
    """Per-sample keys: ``fold_in(key, i)`` for each global sample index i."""
    unroll_threefry()  # the same bits, cheaper to compile (ftdo_jax.runtime)
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(indices, jnp.uint32))


#: Scenarios drawn per compiled call by :func:`draw_scenarios`.
DRAW_BLOCK = 256


def check_draw_inputs(n, config, nominal_arm, start, dtype) -> None:
    """The arguments of :func:`draw_scenarios`: counts within 32-bit sample
    indices, a concrete nominal arm, a config that fits its joints, a dtype
    JAX computes in."""
    n = validate.integer("n", n, lo=0, hi=validate.MAX_SAMPLES)
    start = validate.integer("start", start, lo=0, hi=validate.MAX_SAMPLES)
    if start + n > validate.MAX_SAMPLES + 1:
        raise ConfigError("start", start, f"start + n must be <= 2^32 (32-bit sample indices); "
                          f"got start + n = {start + n}")
    a = TwoLinkArm() if nominal_arm is None else nominal_arm
    if is_concrete(a):
        check_arm(a, "nominal_arm")
    if config is not None:
        if not isinstance(config, ScenarioConfig):
            raise ConfigError("scenarios", type(config).__name__, "must be a ScenarioConfig")
        config.checked(a.n_joints)
    if dtype is not None:
        validate.check_x64(validate.dtype_name("dtype", dtype))


def draw_scenarios(key, n: int, config: ScenarioConfig | None = None, nominal_arm=None, *,
                   start: int = 0, dtype=None) -> Scenario:
    """A batch of ``n`` scenarios, samples ``start … start + n − 1`` of ``key``.

    Sample i depends only on ``fold_in(key, i)``: the batch is the same
    whatever n or chunking (``draw_scenarios(key, 10)[7]`` equals
    ``draw_scenarios(key, 3, start=7)[0]``). The samples are drawn
    :data:`DRAW_BLOCK` at a time, so one compiled program per configuration
    and dtype serves every n and start.

    Args:
      key: a PRNG key (``jax.random.PRNGKey(seed)`` or ``jax.random.key(seed)``).
      n: number of scenarios (>= 0).
      config: a :class:`ScenarioConfig` (default: sinusoid, ±20 % model error,
        initial states in [−1, 1]² × [−0.5, 0.5]²).
      nominal_arm: the controller's nominal arm (default ``TwoLinkArm()``).
      start: index of the first sample.
      dtype: float dtype of the leaves (default JAX's default float).

    Returns:
      A :class:`Scenario` whose every leaf has a leading axis of length n.
    """
    check_draw_inputs(n, config, nominal_arm, start, dtype)  # ConfigError for bad input
    config = ScenarioConfig() if config is None else config
    n = int(n)
    if not is_concrete(key):  # under a trace: one program of this n
        idx = start + jnp.arange(n, dtype=jnp.uint32)
        return draw_from_indices(key, idx, config, nominal_arm, dtype)
    # blocks of DRAW_BLOCK indices: one compiled draw serves every n (the padding
    # past n is drawn and dropped; each sample depends only on its own index)
    blocks = []
    for first in range(0, max(n, 1), DRAW_BLOCK):
        idx = (start + first + np.arange(DRAW_BLOCK, dtype=np.uint64)).astype(np.uint32)
        block = draw_from_indices(key, idx, config, nominal_arm, dtype)
        m = min(DRAW_BLOCK, n - first)
        blocks.append(jax.tree_util.tree_map(lambda x, m=m: np.asarray(x)[:m], block))
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.concatenate(xs)), *blocks)



def draw_from_indices(key, indices, config, nominal_arm=None, dtype=None) -> Scenario:
    """Scenarios for the given global sample indices (jitted; traceable, used by studies)."""
    dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
    arm = as_arrays(TwoLinkArm() if nominal_arm is None else nominal_arm, dtype)
    return _draw_jit(key, jnp.asarray(indices, jnp.uint32), arm, config=config, dtype=dtype)


@functools.partial(jax.jit, static_argnames=("config", "dtype"))
def _draw_jit(key, indices, arm, *, config, dtype):
    keys = sample_keys(key, indices)
    return jax.vmap(lambda k: draw_scenario(k, config, arm, dtype))(keys)


def scenario_parameters(scenario: Scenario) -> dict:
    """Per-sample scenario parameters as a dict of arrays (for ``samples.npz``);
    traceable, so a study computes them inside its jitted chunk."""
    out = {"q0": scenario.q0, "dq0": scenario.dq0,
           "force_amplitude": force_amplitude(scenario.disturbance)}
    for prefix, part in (("force", scenario.disturbance), ("plant", scenario.plant)):
        static = getattr(part, "__pytree_static__", ())
        for f in dataclasses.fields(part):
            if f.name not in static:
                out[f"{prefix}_{f.name}"] = getattr(part, f.name)
    out.update(noise_q=scenario.noise_q, noise_dq=scenario.noise_dq, tau_max=scenario.tau_max)
    if scenario.sampling is not None:
        d = scenario.sampling
        out.update(sampling_period=d.period, sampling_delay=d.delay,
                   sampling_resolution=d.resolution, sampling_torque_limit=d.limit)
    return out


# --------------------------------------------------------------------------- wrappers


@pytree_dataclass(static=("hold",))
class NoisyGains:
    """Gains of a controller wrapped by :func:`with_measurement_noise`.

    Attributes:
      inner: the wrapped controller's gains.
      key: () a typed PRNG key (``jax.random.wrap_key_data``).
      sigma_q, sigma_dq: () noise standard deviations.
      hold: the noise is constant on [k·hold, (k+1)·hold) and seeded with
        ``fold_in(key, k)`` (static).
    """

    inner: Any
    key: Any
    sigma_q: Any
    sigma_dq: Any
    hold: float = 1e-3


@pytree_dataclass
class SaturatedGains:
    """Gains of a controller wrapped by :func:`with_saturation`: ``inner`` and ``tau_max`` ()."""

    inner: Any
    tau_max: Any


def measurement_noise(t, q, dq, gains: NoisyGains):
    """(q + n_q(t), q̇ + n_q̇(t)): Gaussian noise, piecewise constant in t, step k
    seeded with ``fold_in(key, k)``, k = ⌊t / hold⌋ (with a 1e-6 guard so that
    t = k·hold computed in floating point lands in step k)."""
    unroll_threefry()  # the same bits, cheaper to compile (ftdo_jax.runtime)
    k = jnp.floor(t / gains.hold + 1e-6).astype(jnp.int32)
    key = jax.random.fold_in(gains.key, k)
    z = jax.random.normal(key, (2,) + q.shape, q.dtype)
    return q + gains.sigma_q * z[0], dq + gains.sigma_dq * z[1]


@functools.lru_cache(maxsize=None)
def with_measurement_noise(controller: Controller) -> Controller:
    """``controller`` fed noisy measurements; its gains become :class:`NoisyGains`.

    The plant and the metrics see the true state; only the law (and its
    observer) sees the noise. The same wrapped object is returned for the same
    controller, so jitted callers cache on it.
    """
    ctrl = get_controller(controller)

    def init(gains, q0, dq0):
        qm, dqm = measurement_noise(jnp.zeros((), q0.dtype), q0, dq0, gains)
        return ctrl.init(gains.inner, qm, dqm)

    def law(t, q, dq, cstate, gains, model, reference, eps):
        qm, dqm = measurement_noise(t, q, dq, gains)
        return ctrl.law(t, qm, dqm, cstate, gains.inner, model, reference, eps)

    return Controller(f"{ctrl.name}+noise", NoisyGains, init, law,
                      f"{ctrl.description}, with measurement noise",
                      torque_feedback=ctrl.torque_feedback)


@functools.lru_cache(maxsize=None)
def with_saturation(controller: Controller) -> Controller:
    """``controller`` with its torque clipped to |τ_i| ≤ τ_max; gains become
    :class:`SaturatedGains`.

    The controller's own state (e.g. the FTDO's Γ) still integrates the
    commanded torque, so an observer sees the saturation deficit as part of ω.
    """
    ctrl = get_controller(controller)

    def law(t, q, dq, cstate, gains, model, reference, eps):
        tau, dc, omega_hat = ctrl.law(t, q, dq, cstate, gains.inner, model, reference, eps)
        return jnp.clip(tau, -gains.tau_max, gains.tau_max), dc, omega_hat

    return Controller(f"{ctrl.name}+sat", SaturatedGains,
                      lambda gains, q0, dq0: ctrl.init(gains.inner, q0, dq0), law,
                      f"{ctrl.description}, with actuator saturation",
                      torque_feedback=ctrl.torque_feedback)


def wrap_for_scenario(controller, gains, scenario: Scenario, dt: float):
    """The (controller, gains) pair that runs ``scenario``: noise and saturation
    wrappers as the scenario's static flags say."""
    ctrl = get_controller(controller)
    if scenario.saturated:
        ctrl, gains = with_saturation(ctrl), SaturatedGains(gains, scenario.tau_max)
    if scenario.noisy:
        hold = float(dt)
        ctrl = with_measurement_noise(ctrl)
        # a typed key, so that as_arrays (in simulate) does not cast it to float
        key = jax.random.wrap_key_data(scenario.noise_key)
        gains = NoisyGains(gains, key, scenario.noise_q, scenario.noise_dq, hold)
    return ctrl, gains


def scenario_setup(controller, dt: float, control=None, *, shared_plant: bool = False):
    """``setup(scenario, (gains, model, reference)) -> (LoopArgs, q0, dq0)`` of one
    scenario, for :func:`ftdo_jax.batch.closed_loop_batch`: the true plant, the
    scenario's force, the gains wrapped as the scenario asks
    (:func:`wrap_for_scenario`) and, for the ``sampling`` family, its sampled
    controller's numbers (the velocity filter's cut-off from ``control``).

    ``shared_plant``: the shared inputs are ``(gains, model, reference, plant)``
    and ``plant`` is the true plant of every sample (the nominal arm of draws
    that no family perturbs), in place of each scenario's own copy of it: the
    same values, but a batch then computes the plant's parameter products
    once instead of per sample."""

    def setup(s, shared):
        gains, model, reference = shared[:3]
        plant = shared[3] if shared_plant else s.plant
        _, wgains = wrap_for_scenario(controller, gains, s, dt)
        ticks = None if s.sampling is None else sampling_params(s.sampling, dt, control)
        return (LoopArgs(plant, model, wgains, reference, s.disturbance, ticks), s.q0,
                s.dq0)

    return setup


def sampled_control(control, scenario: Scenario, dt: float):
    """The loop's :class:`~ftdo_jax.sampled.ControlConfig` for ``scenario``: a
    ``sampling`` scenario runs a sampled controller whatever ``control`` says
    (its velocity estimate and observer torque from ``control`` if sampled,
    else the defaults; its numbers from the draw), others run ``control``."""
    if scenario.max_delay is None:
        return control
    return control if control is not None and control.sampled else ControlConfig(period=dt)


def sampling_params(draw: SamplingDraw, dt: float, control=None) -> TickParams:
    """The :class:`~ftdo_jax.sampled.TickParams` of a ``sampling`` draw at plant step ``dt``."""
    steps = jnp.maximum(jnp.round(draw.period / dt), 1.0).astype(jnp.int32)
    cutoff = 100.0 if control is None else float(control.velocity_cutoff_hz)
    return TickParams(steps, draw.delay, draw.resolution, draw.limit, cutoff)


def sampling_control(draw: SamplingDraw, dt: float, control=None) -> ControlConfig:
    """One concrete ``sampling`` draw as a :class:`~ftdo_jax.sampled.ControlConfig`
    (for ``simulate``): the same tick, delay, encoder and limit."""
    base = ControlConfig(period=dt) if control is None or not control.sampled else control
    steps = max(int(round(float(draw.period) / dt)), 1)
    bits = int(round(math.log2(2 * math.pi / float(draw.resolution))))
    return dataclasses.replace(base, period=steps * dt, delay_ticks=int(draw.delay),
                               encoder_counts=2**bits, torque_limit=float(draw.limit))


def simulate_scenario(scenario: Scenario, gains=None, *, controller="bfttc_ftdo", model=None,
                      t_final: float, dt: float = 1e-3, eps: float | None = None,
                      reference=None, noise_hold: float | None = None, control=None, **kw):
    """One (unbatched) scenario through :func:`ftdo_jax.simulate`.

    Args:
      scenario: one :class:`Scenario` (no batch axis; vmap this for a batch).
      gains: the controller's gains (default its defaults).
      controller: a name or :class:`Controller`.
      model: the controller's nominal arm (default ``TwoLinkArm()``).
      t_final, dt, eps, reference: as for ``simulate``.
      noise_hold: hold interval of the measurement noise (default ``dt``).
      control: the loop's :class:`~ftdo_jax.sampled.ControlConfig` (a
        ``sampling`` scenario runs its own draw, :func:`sampling_control`).
      **kw: passed to ``simulate`` (``save_every``, ``q_bound``, ``check_dt``).

    Returns:
      A :class:`~ftdo_jax.simulate.Trajectory` of the true plant.
    """
    from ftdo_jax.powers import DEFAULT_EPS
    from ftdo_jax.simulate import simulate

    ctrl = get_controller(controller)
    n = scenario.q0.shape[-1]
    if model is None and not isinstance(scenario.plant, TwoLinkArm):
        raise ConfigError("model", None, f"the scenario's plant is a {type(scenario.plant).__name__}"
                          f" with {n} joints; pass model=, the nominal arm of the draw")
    if gains is None:
        gains = ctrl.gains_type()
        if n != 2 and hasattr(gains, "for_joints"):
            gains = gains.for_joints(n)  # the default gains on the scenario's joints
    model = TwoLinkArm() if model is None else model
    eps = DEFAULT_EPS if eps is None else eps
    if scenario.sampling is not None:
        control = sampling_control(scenario.sampling, dt, control)
    sampled = control is not None and control.sampled
    if kw.get("check_dt", True) and not sampled:  # simulate cannot check through the wrappers
        check_stable_dt(gains, dt, eps)
    wctrl, wgains = wrap_for_scenario(ctrl, gains, scenario,
                                      dt if noise_hold is None else noise_hold)
    return simulate(scenario.plant, wgains, scenario.q0, scenario.dq0, t_final=t_final, dt=dt,
                    controller=wctrl, eps=eps, reference=reference,
                    disturbance=scenario.disturbance, model=model, control=control, **kw)


__all__ = [
    "FAMILIES", "NoisyGains", "SCENARIO_KEYS", "SamplingDraw", "SaturatedGains", "Scenario",
    "ScenarioConfig", "draw_sampling", "sampled_control", "sampling_control", "sampling_params",
    "ScenarioForce", "check_draw_inputs", "draw_from_indices", "draw_scenario", "draw_scenarios", "force_amplitude", "measurement_noise",
    "perturb_arm", "sample_keys", "scenario_parameters", "scenario_setup",
    "simulate_scenario",
    "with_measurement_noise", "with_saturation", "wrap_for_scenario",
]
