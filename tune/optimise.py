"""Gradient-based tuning: optax.chain(clip_by_global_norm, adam) on the objective.

The whole update (value, gradient through the checkpointed rollouts of the
vmapped batch, optimiser step) is one jitted function of
``(theta, opt_state, scenarios)``; the Python loop around it only feeds
scenarios, checks the gradient and records the history. A non-finite
gradient stops the run with :class:`NonFiniteGradient`, naming the step and
the parameter, before the gains are touched.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from ftdo_jax.tune.objective import Breakdown, ObjectiveConfig, breakdown, is_feasible
from ftdo_jax.tune.params import Parametrisation, decode

from ftdo_jax._pytree import as_arrays
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import gains_to_dict

_global_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm


class NonFiniteGradient(FloatingPointError):
    """The gradient of the objective is NaN or infinite."""

    def __init__(self, step: int, param: str, value):
        self.step, self.param, self.value = step, param, value
        super().__init__(
            f"non-finite gradient at step {step} in parameter {param!r} (value {value}); "
            "the run stopped before updating the gains (check eps > 0, the step dt and "
            "the stability margin)")


@dataclasses.dataclass(frozen=True)
class OptimiserConfig:
    """Settings of the gradient tuner.

    Attributes:
      steps: number of updates.
      learning_rate: peak Adam step (in log-gain units).
      schedule: "cosine" (linear warm-up, then cosine decay) or "constant".
      warmup_steps: steps of linear warm-up (cosine only).
      final_lr_fraction: the decayed rate, as a fraction of the peak.
      clip_norm: the global gradient norm is clipped to this.
    """

    steps: int = 60
    learning_rate: float = 0.05
    schedule: str = "cosine"
    warmup_steps: int = 5
    final_lr_fraction: float = 0.1
    clip_norm: float = 1.0

    def __post_init__(self):
        for name in ("steps", "warmup_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "steps" else 0):
                raise ConfigError(f"tune.{name}", v, "must be an integer >= "
                                  + ("1" if name == "steps" else "0"))
        for name in ("learning_rate", "clip_norm", "final_lr_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                raise ConfigError(f"tune.{name}", v, "must be a finite number > 0")
        if self.schedule not in ("cosine", "constant"):
            raise ConfigError("tune.schedule", self.schedule, "allowed: cosine, constant")


def make_schedule(cfg: OptimiserConfig) -> optax.Schedule:
    """The learning-rate schedule of ``cfg``."""
    if cfg.schedule == "constant":
        return optax.constant_schedule(cfg.learning_rate)
    warm = min(cfg.warmup_steps, max(cfg.steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=cfg.learning_rate * cfg.final_lr_fraction, peak_value=cfg.learning_rate,
        warmup_steps=warm, decay_steps=max(cfg.steps, warm + 1),
        end_value=cfg.learning_rate * cfg.final_lr_fraction)


def make_optimiser(cfg: OptimiserConfig) -> optax.GradientTransformation:
    """``optax.chain(clip_by_global_norm, adam(schedule))``."""
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(make_schedule(cfg)))


def theta_breakdown(theta, scenarios, base, model, reference, *, param: Parametrisation,
                    cfg: ObjectiveConfig) -> Breakdown:
    """The :class:`Breakdown` of ``decode(theta, base, param)`` on ``scenarios``."""
    return breakdown(decode(theta, base, param), scenarios, cfg, model, reference)


#: Jitted :func:`theta_breakdown` (one compilation per (param, cfg) and shapes).
evaluate_theta = jax.jit(theta_breakdown, static_argnames=("param", "cfg"))


@functools.partial(jax.jit, static_argnames=("param", "cfg", "opt_cfg"))
def update_step(theta, opt_state, scenarios, base, model, reference, *,
                param: Parametrisation, cfg: ObjectiveConfig, opt_cfg: OptimiserConfig):
    """One jitted tuner step: value and gradient of the objective on the (vmapped)
    batch, then the optimiser's update.

    Returns:
      ``(theta', opt_state', Breakdown at theta, grads, global grad norm)``.
    """
    def loss(th):
        b = theta_breakdown(th, scenarios, base, model, reference, param=param, cfg=cfg)
        return b.objective, b

    (_, b), grads = jax.value_and_grad(loss, has_aux=True)(theta)
    updates, opt_state = make_optimiser(opt_cfg).update(grads, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state, b, grads, _global_norm(grads)


def first_non_finite(grads: dict):
    """``(label, value)`` of the first non-finite entry of ``grads``, or None."""
    for name in sorted(grads):
        a = np.asarray(grads[name])
        bad = ~np.isfinite(a)
        if bad.any():
            if a.ndim == 0:
                return name, float(a)
            i = int(np.flatnonzero(bad.ravel())[0])
            return f"{name}[{i}]", float(a.ravel()[i])
    return None


class Incumbent:
    """The chosen candidate so far: the feasible one with the lowest training objective.

    ``select = "best"`` (a fixed training set) compares every candidate seen.
    ``select = "latest"`` (fresh batches: objectives of different rounds are on
    different scenarios and do not compare) keeps the best feasible candidate
    of the latest round that had one.
    """

    def __init__(self, select: str = "best"):
        if select not in ("best", "latest"):
            raise ConfigError("select", select, "allowed: best, latest")
        self.select = select
        self.theta = None
        self.train: Breakdown | None = None
        self.value = math.inf
        self.round = -1
        self.version = 0

    def offer(self, theta, b: Breakdown, cfg: ObjectiveConfig, round_: int = 0) -> bool:
        v = float(b.objective)
        if not is_feasible(b, cfg):
            return False
        newer = self.select == "latest" and round_ > self.round
        if newer or v < self.value:
            self.theta, self.train, self.value, self.round = theta, b, v, round_
            self.version += 1
            return True
        return False


class TunerResult(NamedTuple):
    """What a tuner returns.

    Attributes:
      name: "gradient", "cma" or "random".
      theta: the chosen parameters (None if no candidate was feasible).
      train: the training :class:`Breakdown` of ``theta``.
      rollouts: training rollouts used.
      wall_s: wall time [s] (compilation included).
      curve: list of (rollouts used, held-out cost of the incumbent).
      history: per-step / per-round records (JSON-able).
    """

    name: str
    theta: Any
    train: Any
    rollouts: int
    wall_s: float
    curve: list
    history: list


def breakdown_to_dict(b: Breakdown) -> dict:
    return {k: float(v) for k, v in b._asdict().items()}


class HeldOut:
    """Scores gains on the held-out scenarios (a jitted batch; never trained on)."""

    def __init__(self, scenarios, base, param, cfg, model=None, reference=None):
        self.scenarios = scenarios
        self._args = (as_arrays(base), model, reference)
        self._static = {"param": param, "cfg": cfg}
        self._cache: dict = {}

    def __call__(self, theta, key=None) -> Breakdown:
        if key is not None and key in self._cache:
            return self._cache[key]
        b = evaluate_theta(theta, self.scenarios, *self._args, **self._static)
        if key is not None:
            self._cache[key] = b
        return b


def run_gradient(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
                 opt_cfg: OptimiserConfig, batch_fn: Callable[[int], Any], *,
                 heldout: HeldOut | None = None, eval_every: int = 10, model=None,
                 reference=None, progress=None, batch_size: int | None = None,
                 select: str = "best") -> TunerResult:
    """Tune by Adam on the objective.

    Args:
      theta0: starting parameters (e.g. ``encode(Gains(), param)``).
      base: gains supplying m, n and the untuned leaves.
      param: the parametrisation.
      cfg: objective settings.
      opt_cfg: optimiser settings.
      batch_fn: ``step -> scenarios`` (the same batch each step for a fixed
        training set; a new one for fresh batches).
      heldout: if given, the incumbent's held-out cost is recorded every
        ``eval_every`` steps and at the end.
      progress: optional callable ``(step, objective, grad_norm)``.
      batch_size: rollouts per step (default: the batch's leading size).
      select: "best" (fixed training set) or "latest" (fresh batches); see
        :class:`Incumbent`.

    Raises:
      NonFiniteGradient: naming the step and the parameter.
    """
    t_start = time.perf_counter()
    theta = jax.tree_util.tree_map(jnp.asarray, theta0)
    opt_state = make_optimiser(opt_cfg).init(theta)
    base_arr = as_arrays(base)
    best = Incumbent(select)
    history, curve = [], []
    rollouts = 0
    for step in range(opt_cfg.steps):
        scenarios = batch_fn(step)
        bsz = batch_size or int(jax.tree_util.tree_leaves(scenarios)[0].shape[0])
        new_theta, new_state, b, grads, gnorm = update_step(
            theta, opt_state, scenarios, base_arr, model, reference,
            param=param, cfg=cfg, opt_cfg=opt_cfg)
        rollouts += bsz
        bad = first_non_finite(grads)
        best.offer(theta, b, cfg, step)
        history.append({
            "step": step, "rollouts": rollouts, **breakdown_to_dict(b),
            "grad_norm": float(gnorm), "feasible": is_feasible(b, cfg),
            "wall_s": time.perf_counter() - t_start,
            "gains": gains_to_dict(decode(theta, base, param)),
        })
        if bad is not None:
            exc = NonFiniteGradient(step, *bad)
            exc.history = history
            raise exc
        theta, opt_state = new_theta, new_state
        if progress is not None:
            progress(step, float(b.objective), float(gnorm))
        if heldout is not None and best.theta is not None and (
                (step + 1) % eval_every == 0 or step == opt_cfg.steps - 1):
            curve.append((rollouts, float(heldout(best.theta, ("gradient", best.version)).cost)))
    return TunerResult("gradient", best.theta, best.train, rollouts,
                       time.perf_counter() - t_start, curve, history)
