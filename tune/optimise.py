"""The tuners' budget loop, and gradient-based tuning (Adam through the rollouts).

Every tuner (the gradient tuners here, CMA-ES and random search in
:mod:`ftdo_jax.tune.baselines`) is a :class:`Strategy`, a state and a
``step`` function in optax's style, driven by one loop, :func:`run_budget`:
take a step, evaluate it, offer its candidates to the :class:`Incumbent`,
record it, check the :class:`Budget` (seconds, rollouts, steps). The loop
writes one history schema (:class:`Record`, the same keys for every tuner)
and one curve shape (:class:`CurvePoint`).

A gradient step (value, gradient through the rollouts of the batch,
optimiser update) is one jitted function; a non-finite gradient stops the
run with :class:`NonFiniteGradient`, naming the step and the parameter,
before the gains are touched.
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
from ftdo_jax.tune import checkpoint
from ftdo_jax.tune.objective import Breakdown, ObjectiveConfig, breakdown, is_feasible
from ftdo_jax.tune.params import Parametrisation, decode

from ftdo_jax import interrupt
from ftdo_jax._pytree import as_arrays
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import gains_to_dict
from ftdo_jax.runtime import tuner_compiler_options
from ftdo_jax.spatial import SpatialArm, program_options
from ftdo_jax.tracing import is_concrete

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
      gradient_mode: how the gradient is taken (:func:`value_and_grad`):
        "forward" (one tangent per tuned parameter) or "reverse".
    """

    steps: int = 60
    learning_rate: float = 0.05
    schedule: str = "cosine"
    warmup_steps: int = 5
    final_lr_fraction: float = 0.1
    clip_norm: float = 1.0
    gradient_mode: str = "forward"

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
        if self.gradient_mode not in GRADIENT_MODES:
            raise ConfigError("tune.gradient_mode", self.gradient_mode,
                              "allowed: " + ", ".join(GRADIENT_MODES))


#: How :func:`value_and_grad` differentiates the objective.
GRADIENT_MODES = ("forward", "reverse")


def value_and_grad(loss: Callable, mode: str = "forward") -> Callable:
    """``theta -> ((value, aux), grads)`` for ``loss(theta) -> (value, aux)``.

    Both modes give the same gradient (to round-off). ``"reverse"`` is
    ``jax.value_and_grad``: one forward pass that stores the carry at every
    step (``ObjectiveConfig.checkpoint_chunk`` > 0: at every chunk), then a
    backward scan over every step that recomputes each step's intermediates
    from its carry. ``"forward"`` is
    ``jax.jacfwd``: a single pass over the steps carrying one tangent per
    scalar of ``theta`` (a dozen gains), vmapped, so nothing is stored and
    no second scan runs; memory is independent of the horizon. With few
    parameters and long, sequential rollouts this is the cheaper of the two,
    in time and in compilation.
    """
    if mode == "reverse":
        return jax.value_and_grad(loss, has_aux=True)
    if mode != "forward":
        raise ValueError(f"gradient mode {mode!r}; allowed: {', '.join(GRADIENT_MODES)}")

    def with_value(theta):
        value, aux = loss(theta)
        return value, (value, aux)

    def vg(theta):
        grads, (value, aux) = jax.jacfwd(with_value, has_aux=True)(theta)
        return (value, aux), grads

    return vg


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

    (_, b), grads = value_and_grad(loss, opt_cfg.gradient_mode)(theta)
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


class CurvePoint(NamedTuple):
    """A point of a tuner's curve: the incumbent's held-out cost after some training.

    ``result.json`` stores each point as the list ``[rollouts, heldout_cost,
    seconds]`` (:data:`CURVE_COLUMNS`).

    Attributes:
      rollouts: training rollouts used.
      heldout_cost: held-out cost of the incumbent.
      seconds: tuning seconds used (compilation and held-out scoring excluded).
    """

    rollouts: int
    heldout_cost: float
    seconds: float


#: The columns of a curve point, in order.
CURVE_COLUMNS = CurvePoint._fields


class Record(NamedTuple):
    """One entry of a tuner's history, the same keys for every tuner.

    A history is a list of ``Record._asdict()`` (JSON-able, ``history.json``):
    one per step (gradient step, CMA-ES generation, random-search round) and
    member (the batched gradient tuner's members each have one).

    Attributes:
      step: index of the step, generation or round (from 0).
      member: the member (0 but for the batched gradient tuner).
      rollouts: training rollouts used, this step included.
      seconds: tuning seconds used at the end of the step (compilation and
        held-out scoring excluded).
      objective: training objective of the step's candidate: the gradient
        tuners' point where the gradient was taken, the population's best.
      feasible: whether that candidate meets every constraint.
      incumbent: training objective of the incumbent after the step (None
        while no candidate was feasible).
      train: the candidate's training :class:`Breakdown`, as a dict.
      gains: the candidate's gains (:func:`ftdo_jax.gains.gains_to_dict`).
      info: what only this tuner has: ``lr``, ``grad_norm`` (and
        ``candidate_objectives``, ``lambda_tau``) for the gradient tuners,
        ``median_objective`` and ``n_feasible`` for a population.
    """

    step: int
    member: int
    rollouts: int
    seconds: float
    objective: float
    feasible: bool
    incumbent: float | None
    train: dict
    gains: dict
    info: dict


#: The keys of every history entry, in order.
HISTORY_KEYS = Record._fields


class TunerResult(NamedTuple):
    """What a tuner returns.

    Attributes:
      name: "gradient", "cma" or "random".
      theta: the chosen parameters (None if no candidate was feasible).
      train: the training :class:`Breakdown` of ``theta``.
      rollouts: training rollouts used.
      wall_s: wall time [s] (compilation and held-out scoring included).
      curve: list of :class:`CurvePoint`.
      history: list of :class:`Record` dicts.
      compile_s: time spent compiling the tuner's jitted step [s].
      ran: False when not one step / generation / round fitted in the budget.
      seconds: tuning time used, compilation and held-out scoring excluded [s].
      note: why the tuner did not run ("" when it ran).
      interrupted: True when a stop request (SIGINT, SIGTERM:
        :mod:`ftdo_jax.interrupt`) ended the run early; the result is the
        incumbent so far.
    """

    name: str
    theta: Any
    train: Any
    rollouts: int
    wall_s: float
    curve: list
    history: list
    compile_s: float = 0.0
    ran: bool = True
    seconds: float = 0.0
    note: str = ""
    interrupted: bool = False


class Budget(NamedTuple):
    """What a tuner may spend: training rollouts and/or seconds (None: no limit).

    Seconds are the tuner's own time: compilation and held-out scoring are
    excluded. A round (step, generation) is started only if, at the duration
    of the previous round, it ends within the budget; a round that ends past
    the seconds budget is discarded (its candidates are not offered).
    """

    rollouts: int | None = None
    seconds: float | None = None

    def allows(self, used_rollouts: int, round_rollouts: int, elapsed: float,
               last_round_s: float) -> bool:
        if self.rollouts is not None and used_rollouts + round_rollouts > self.rollouts:
            return False
        return self.seconds is None or elapsed + last_round_s <= self.seconds

    def over_time(self, elapsed: float) -> bool:
        return self.seconds is not None and elapsed > self.seconds


class Clock:
    """Seconds since start, with :meth:`paused` stretches (held-out scoring) left out."""

    def __init__(self):
        self.start = time.perf_counter()
        self._paused = 0.0

    def __call__(self) -> float:
        return time.perf_counter() - self.start - self._paused

    def wall(self) -> float:
        return time.perf_counter() - self.start

    def set(self, seconds: float) -> None:
        """Continue from ``seconds`` already used (a resumed run)."""
        self.start, self._paused = time.perf_counter() - seconds, 0.0

    class _Pause:
        def __init__(self, clock):
            self.clock = clock

        def __enter__(self):
            self.t0 = time.perf_counter()

        def __exit__(self, *exc):
            self.clock._paused += time.perf_counter() - self.t0

    def paused(self):
        return Clock._Pause(self)


#: The abstract value of an argument (shape, dtype, weak type).
_typeof = getattr(jax, "typeof", None) or jax.core.get_aval


def compiler_options(*args, **static) -> dict:
    """The per-program XLA options of a tuner program called with ``args``:
    the tuner's (:func:`ftdo_jax.runtime.tuner_compiler_options`), and, where
    an argument holds a spatial arm, its arm's
    (:func:`ftdo_jax.spatial.program_options`: XLA's ``FAST_COMPILE`` CPU
    preset)."""
    arms = [x for x in jax.tree_util.tree_leaves((args, static), is_leaf=_is_spatial)
            if _is_spatial(x)]
    options = tuner_compiler_options()
    if arms:
        options.update(program_options(arms[0]))
    return options


def _is_spatial(x) -> bool:
    return isinstance(x, SpatialArm)


def aot_compile(fn, *args, **static):
    """``(compiled, seconds)``: ``fn`` (jitted) lowered and compiled for ``args``
    with the tuner's per-program XLA options (:func:`compiler_options`); call
    ``compiled`` with the non-static arguments only."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args, **static).compile(compiler_options(*args, **static))
    return compiled, time.perf_counter() - t0


#: aot_call's programs, by function, argument shapes and static arguments.
_AOT_PROGRAMS: dict = {}


def aot_call(fn, *args, **static):
    """``fn(*args, **static)`` for a jitted tuner function, run by its program
    compiled with :func:`aot_compile` (the tuner's per-program options: on a
    spatial arm XLA's ``FAST_COMPILE`` preset), once per function, argument
    shapes and static arguments. Traced arguments (``fn`` inside another
    transformation) call ``fn`` itself."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    if not is_concrete(leaves):
        return fn(*args, **static)
    key = (fn, tree, tuple(map(_typeof, leaves)), tuple(sorted(static.items())))
    if key not in _AOT_PROGRAMS:
        _AOT_PROGRAMS[key] = aot_compile(fn, *args, **static)[0]
    return _AOT_PROGRAMS[key](*args)


def not_run(name: str, budget: Budget, compile_s: float, wall_s: float, why: str) -> TunerResult:
    """The result of a tuner that could not run one round within ``budget``."""
    return TunerResult(name, None, None, 0, wall_s, [], [], compile_s, False, 0.0, why)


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
        b = aot_call(evaluate_theta, theta, self.scenarios, *self._args, **self._static)
        if key is not None:
            self._cache[key] = b
        return b


class Evaluated(NamedTuple):
    """What one step of a :class:`Strategy` evaluated.

    Attributes:
      rollouts: training rollouts the step used.
      offers: ``[(slot, [(theta, Breakdown), ...]), ...]``: each list is
        offered in order to incumbent ``slot`` until one is taken.
      records: ``[(member, Breakdown, gains dict, info dict), ...]``: the
        step's :class:`Record` entries, less what the loop adds.
      error: raised by the loop once the step is recorded (a
        :class:`NonFiniteGradient`), or None.
    """

    rollouts: int
    offers: list
    records: list
    error: Exception | None = None


class Strategy(NamedTuple):
    """An optimiser as :func:`run_budget` drives it, in optax's style.

    Attributes:
      init: ``() -> state``.
      step: ``(state, step, fraction) -> (state', Evaluated)``: evaluate step
        ``step`` from ``state``; ``fraction`` is the share of the budget used
        when the step starts (of the seconds, else of the steps the cap or
        the rollout budget allows), for schedules that follow the budget.
        The loop keeps ``state'`` only if the step ends within the budget.
      rollouts: training rollouts of one step (the budget admits a step only
        if they fit).
      save, restore: ``() -> extra`` and ``extra -> None``, for a strategy
        that keeps state outside ``state`` (CMA-ES's ``es``, a NumPy
        generator): what a checkpoint saves and a resumed run restores.
    """

    init: Callable[[], Any]
    step: Callable[[Any, int, float], tuple]
    rollouts: int
    save: Callable[[], Any] | None = None
    restore: Callable[[Any], None] | None = None


def run_budget(name: str, strategy: Strategy, budget: Budget, cfg: ObjectiveConfig, *,
               step_cap: int | None = None, compile_s: float = 0.0,
               heldout: HeldOut | None = None, eval_every: int = 1, incumbents: int = 1,
               select: str = "best", progress=None, unit: str = "step") -> list[TunerResult]:
    """Run ``strategy`` within ``budget`` and at most ``step_cap`` steps; keep the incumbent.

    Each step: ``strategy.step``, then (if it ended within the budget) count
    its rollouts, offer its candidates, record it (one :class:`Record` per
    member), raise its error if any, keep its state, call ``progress(records)``
    with the step's records, and every ``eval_every`` steps score each
    incumbent on ``heldout`` (a :class:`CurvePoint`; the clock paused). The
    curve ends with the final incumbent's point.

    A step starts only if, at the duration of the previous step, it ends
    within the budget (:meth:`Budget.allows`); a step that ends past the
    seconds budget is discarded. The clock starts here, after compilation
    (``compile_s``, reported).

    A stop request (:func:`ftdo_jax.interrupt.requested`: SIGINT or SIGTERM
    inside :func:`ftdo_jax.interrupt.deferred`) is honoured between steps:
    the results so far are returned, marked ``interrupted``. Inside a
    :func:`ftdo_jax.tune.checkpoint.session` the loop's state is saved every
    few seconds and when it stops, and a resumed session continues from it.

    Args:
      name: the tuner's name (results, held-out cache keys).
      cfg: the objective's settings (feasibility of the candidates).
      incumbents: how many incumbents (slots of :attr:`Evaluated.offers`):
        one per member when the members solve different problems.
      select: "best" or "latest"; see :class:`Incumbent`.
      unit: what a step is called in the note of a tuner that did not run.

    Returns:
      One :class:`TunerResult` per incumbent (not run if no step fitted).
    """
    bests = [Incumbent(select) for _ in range(incumbents)]
    curves: list[list[CurvePoint]] = [[] for _ in bests]
    history: list[dict] = []
    state = strategy.init()
    total = step_cap if step_cap is not None else (
        budget.rollouts // strategy.rollouts if budget.rollouts is not None else 1)
    run = object()  # this run's part of the held-out cache keys
    clock = Clock()
    rollouts, step, last = 0, 0, 0.0
    store = checkpoint.current()
    key = store.key(name) if store is not None else None
    saved = store.load(key) if store is not None else None
    if saved is not None:  # a resumed run: continue from the saved state
        state, bests, curves, history = (saved[k] for k in ("state", "bests", "curves",
                                                              "history"))
        rollouts, step, last = saved["rollouts"], saved["step"], saved["last"]
        clock.set(saved["seconds"])
        if strategy.restore is not None:
            strategy.restore(saved["extra"])
    saved_at = time.monotonic()

    def save():
        store.save(key, {"state": state, "bests": bests,
                         "curves": curves, "history": history, "rollouts": rollouts,
                         "step": step, "last": last, "seconds": clock(),
                         "extra": strategy.save() if strategy.save is not None else None})

    def score():
        now = clock()  # the tuning time of this point; scoring is not tuning time
        with clock.paused():
            for i, best in enumerate(bests):
                if best.theta is not None and (not curves[i] or curves[i][-1].rollouts != rollouts):
                    cost = float(heldout(best.theta, (name, run, i, best.version)).cost)
                    curves[i].append(CurvePoint(rollouts, cost, now))

    interrupted = False
    while budget.allows(rollouts, strategy.rollouts, clock(), last) and (
            step_cap is None or step < step_cap):
        if interrupt.requested():
            interrupted = True
            break
        t_step = clock()
        frac = t_step / budget.seconds if budget.seconds is not None else step / max(total - 1, 1)
        new_state, ev = strategy.step(state, step, frac)
        last = clock() - t_step
        if budget.over_time(clock()):
            break  # this step ended past the budget: not counted
        rollouts += ev.rollouts
        for slot, cands in ev.offers:
            for theta, b in cands:
                if bests[slot].offer(theta, b, cfg, step):
                    break
        now = clock()
        records = []
        for m, b, gains, info in ev.records:
            best = bests[m if incumbents > 1 else 0]
            records.append(Record(
                step, m, rollouts, now, float(b.objective), is_feasible(b, cfg),
                best.value if best.theta is not None else None, breakdown_to_dict(b), gains,
                info)._asdict())
        history.extend(records)
        if ev.error is not None:
            ev.error.history = history
            raise ev.error
        state = new_state
        if progress is not None:
            progress(records)
        step += 1
        if heldout is not None and step % eval_every == 0:
            score()
        if store is not None and time.monotonic() - saved_at > checkpoint.EVERY_S:
            save()
            saved_at = time.monotonic()
    if store is not None:
        save()  # where it stopped (before the final point, which a resumed run adds again)
    if heldout is not None:
        score()
    wall = clock.wall() + compile_s
    if step == 0 or rollouts == 0:
        why = (f"interrupted before its first {unit}" if interrupted else
               f"not run: one {unit} does not fit in the budget")
        return [not_run(name, budget, compile_s, wall, why)._replace(interrupted=interrupted)
                for _ in bests]
    return [TunerResult(name, best.theta, best.train, rollouts, wall, curve, history, compile_s,
                        True, clock(), interrupted=interrupted)
            for best, curve in zip(bests, curves, strict=True)]


def _batch_size(scenarios, batch_size: int | None) -> int:
    return batch_size or int(jax.tree_util.tree_leaves(scenarios)[0].shape[0])


def run_gradient(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
                 opt_cfg: OptimiserConfig, batch_fn: Callable[[int], Any], *,
                 heldout: HeldOut | None = None, eval_every: int = 10, model=None,
                 reference=None, progress=None, batch_size: int | None = None,
                 select: str = "best") -> TunerResult:
    """Tune by Adam on the objective, ``opt_cfg.steps`` steps on the optax schedule.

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
      progress: optional callable, given each step's :class:`Record` dicts.
      batch_size: rollouts per step (default: the batch's leading size).
      select: "best" (fixed training set) or "latest" (fresh batches); see
        :class:`Incumbent`.

    The step is compiled for the first batch before the clock starts; a
    batch of another shape compiles it again, within the tuning time.

    Raises:
      NonFiniteGradient: naming the step and the parameter.
    """
    theta = jax.tree_util.tree_map(jnp.asarray, theta0)
    opt_state = make_optimiser(opt_cfg).init(theta)
    schedule = make_schedule(opt_cfg)
    base_arr = as_arrays(base)
    static = dict(param=param, cfg=cfg, opt_cfg=opt_cfg)
    programs = {}  # update_step compiled once per batch shape (aot_compile)

    def program(args):
        shapes = (jax.tree_util.tree_structure(args),
                  tuple(map(_typeof, jax.tree_util.tree_leaves(args))))
        if shapes not in programs:
            programs[shapes] = aot_compile(update_step, *args, **static)
        return programs[shapes][0]

    scen0 = batch_fn(0)
    program((theta, opt_state, scen0, base_arr, model, reference))
    compile_s = sum(c for _, c in programs.values())

    def step(state, k, frac):
        theta, opt_state = state
        scen = scen0 if k == 0 else batch_fn(k)
        args = (theta, opt_state, scen, base_arr, model, reference)
        new_theta, new_state, b, grads, gnorm = program(args)(*args)
        bad = first_non_finite(grads)
        info = {"lr": float(schedule(k)), "grad_norm": float(gnorm)}
        return (new_theta, new_state), Evaluated(
            _batch_size(scen, batch_size), [(0, [(theta, b)])],
            [(0, b, gains_to_dict(decode(theta, base, param)), info)],
            None if bad is None else NonFiniteGradient(k, *bad))

    strategy = Strategy(lambda: (theta, opt_state), step, _batch_size(scen0, batch_size))
    return run_budget("gradient", strategy, Budget(), cfg, step_cap=opt_cfg.steps,
                      compile_s=compile_s, heldout=heldout, eval_every=eval_every,
                      select=select, progress=progress)[0]


# --------------------------------------------------------------------------- batched Adam


def lr_factor(frac: float, step: int, cfg: OptimiserConfig) -> float:
    """The schedule as a fraction of the peak rate, at budget fraction ``frac`` ∈ [0, 1]
    and step ``step``: linear warm-up over ``warmup_steps`` steps, then (cosine) a
    cosine decay in ``frac`` to ``final_lr_fraction``."""
    lo = cfg.final_lr_fraction
    if cfg.schedule == "constant":
        return 1.0
    warm = 1.0 if cfg.warmup_steps <= 0 else min(1.0, lo + (1 - lo) * step / cfg.warmup_steps)
    frac = min(max(frac, 0.0), 1.0)
    return warm * (lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * frac)))


def _batched_optimiser(clip_norm: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(clip_norm), optax.scale_by_adam())


@functools.partial(jax.jit, static_argnames=("param", "cfg", "clip_norm", "mode"))
def batched_update_step(thetas, opt_states, lrs, lambdas, scenarios, base, model, reference,
                        *, param: Parametrisation, cfg: ObjectiveConfig, clip_norm: float,
                        mode: str = "forward"):
    """One Adam step of R independent members in one vmapped program.

    Member r has parameters ``thetas[r]`` (every leaf with a leading axis R),
    its own Adam state, learning rate ``lrs[r]`` and weights ``lambdas[r]`` =
    (λ_τ of ∫‖τ‖² dt, λ_c of the chattering) (the Pareto tuner sweeps them;
    otherwise all equal cfg's). Each member's gradient is clipped by its own
    global norm.

    Returns:
      ``(thetas', opt_states', Breakdown (R,) at thetas, grads, grad norms (R,))``.
    """
    opt = _batched_optimiser(clip_norm)

    def one(theta, state, lr, lam):
        def loss(th):
            b = breakdown(decode(th, base, param), scenarios, cfg, model, reference, lam[0],
                          lam[1])
            return b.objective, b

        (_, b), grads = value_and_grad(loss, mode)(theta)
        updates, state = opt.update(grads, state, theta)
        updates = jax.tree_util.tree_map(lambda u: -lr * u, updates)
        return optax.apply_updates(theta, updates), state, b, grads, _global_norm(grads)

    return jax.vmap(one)(thetas, opt_states, lrs, lambdas)


def stack(trees: list):
    """Stack pytrees along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def member(tree, r: int):
    """Member ``r`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda x: x[r], tree)


def lr_spread(lr: float, members: int, spread: float = 4.0) -> np.ndarray:
    """``members`` learning rates log-spaced over [lr/√spread, lr·√spread] (lr alone for 1)."""
    if members == 1:
        return np.asarray([lr])
    return lr * np.geomspace(1 / math.sqrt(spread), math.sqrt(spread), members)


def run_gradient_batch(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
                       opt_cfg: OptimiserConfig, batch_fn: Callable[[int], Any],
                       budget: Budget, *, lrs=None, lambda_taus=None, lambda_chatterings=None,
                       heldout: HeldOut | None = None, eval_every: int = 10, model=None,
                       reference=None, progress=None, batch_size: int | None = None,
                       select: str = "best", name: str = "gradient",
                       step_cap: int | None = None):
    """Adam on R members at once (one vmapped program), within a rollout and/or
    time budget; the learning-rate schedule follows the budget fraction used.

    Args:
      theta0: starting parameters, shared by every member.
      lrs: (R,) peak learning rates (default: ``opt_cfg.learning_rate`` alone).
      lambda_taus: (R,) per-member λ_τ (default: ``cfg.lambda_tau`` for all).
        With distinct λ_τ the members solve different problems:
        :func:`run_gradient_batch` then returns one result per member.
      lambda_chatterings: (R,) per-member λ_c (default: ``cfg.lambda_chattering``
        for all); with ``lambda_taus`` only.
      budget: rollouts (R·B per step) and/or seconds; ``step_cap`` (default
        ``opt_cfg.steps`` when the budget has no rollout limit and no seconds)
        caps the steps.
      Other arguments as for :func:`run_gradient`.

    Returns:
      A :class:`TunerResult` (the best feasible candidate of any member), or,
      with ``lambda_taus`` given, a list of them (one per member).

    Raises:
      NonFiniteGradient: naming the step and the parameter.
    """
    lrs = np.asarray([opt_cfg.learning_rate] if lrs is None else lrs, float)
    R = len(lrs)
    per_member = lambda_taus is not None
    lams = np.asarray([cfg.lambda_tau] * R if lambda_taus is None else lambda_taus, float)
    if len(lams) != R:
        raise ConfigError("lambda_taus", list(lams), f"must have {R} values, one per member")
    lam_c = np.asarray([cfg.lambda_chattering] * R if lambda_chatterings is None
                       else lambda_chatterings, float)
    if len(lam_c) != R or (lambda_chatterings is not None and not per_member):
        raise ConfigError("lambda_chatterings", list(lam_c),
                          f"must have {R} values, one per member, with lambda_taus")
    theta0 = jax.tree_util.tree_map(jnp.asarray, theta0)
    dtype = jax.tree_util.tree_leaves(theta0)[0].dtype
    thetas = stack([theta0] * R)
    states = jax.vmap(_batched_optimiser(opt_cfg.clip_norm).init)(thetas)
    base_arr = as_arrays(base)
    scen0 = batch_fn(0)
    bsz = _batch_size(scen0, batch_size)
    static = dict(param=param, cfg=cfg, clip_norm=float(opt_cfg.clip_norm),
                  mode=opt_cfg.gradient_mode)
    lams_a = jnp.asarray(np.stack([lams, lam_c], axis=1), dtype)
    step_fn, compile_s = aot_compile(batched_update_step, thetas, states, jnp.asarray(lrs, dtype),
                                     lams_a, scen0, base_arr, model, reference, **static)

    def step(state, k, frac):
        thetas, states = state
        lr_t = jnp.asarray(lrs * lr_factor(frac, k, opt_cfg), dtype)
        scen = scen0 if k == 0 else batch_fn(k)
        new_thetas, new_states, b, grads, gnorm = step_fn(thetas, states, lr_t, lams_a, scen,
                                                          base_arr, model, reference)
        offers, records, error = [], [], None
        for r in range(R):
            th, br = member(thetas, r), Breakdown(*(v[r] for v in b))
            offers.append((r if per_member else 0, [(th, br)]))
            records.append((r, br, gains_to_dict(decode(th, base, param)),
                            {"lr": float(lr_t[r]), "lambda_tau": float(lams[r]),
                             "lambda_chattering": float(lam_c[r]),
                             "grad_norm": float(gnorm[r])}))
            bad = first_non_finite(member(grads, r))
            if bad is not None and error is None:
                error = NonFiniteGradient(k, *bad)
        return (new_thetas, new_states), Evaluated(R * bsz, offers, records, error)

    cap = step_cap if step_cap is not None else (
        None if (budget.rollouts is not None or budget.seconds is not None) else opt_cfg.steps)
    results = run_budget(name, Strategy(lambda: (thetas, states), step, R * bsz), budget, cfg,
                         step_cap=cap, compile_s=compile_s, heldout=heldout,
                         eval_every=eval_every, incumbents=R if per_member else 1,
                         select=select, progress=progress)
    return results if per_member else results[0]


# --------------------------------------------------------------------------- Adam + vmapped step sizes


@functools.partial(jax.jit, static_argnames=("param", "cfg", "clip_norm", "mode"))
def search_step(theta, opt_state, scales, scenarios, base, model, reference, *,
                param: Parametrisation, cfg: ObjectiveConfig, clip_norm: float,
                mode: str = "forward"):
    """One step of Adam with the step size chosen among K in one vmapped program.

    The gradient of the objective at ``theta`` gives Adam's direction d (clipped
    gradient, bias-corrected moments); the K candidates θ − s_k·d,
    s_k = ``scales[k]``, are evaluated forward on the same batch, vmapped.

    Returns:
      ``(candidates (K-stacked theta), opt_state', Breakdown at theta,
      Breakdown (K,) of the candidates, grads, grad norm)``.
    """
    opt = _batched_optimiser(clip_norm)

    def loss(th):
        b = breakdown(decode(th, base, param), scenarios, cfg, model, reference)
        return b.objective, b

    (_, b), grads = value_and_grad(loss, mode)(theta)
    d, opt_state = opt.update(grads, opt_state, theta)
    cands = jax.vmap(lambda s: jax.tree_util.tree_map(lambda t, u: t - s * u, theta, d))(scales)
    bc = jax.vmap(lambda th: breakdown(decode(th, base, param), scenarios, cfg, model,
                                       reference))(cands)
    return cands, opt_state, b, bc, grads, _global_norm(grads)


def run_gradient_search(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
                        opt_cfg: OptimiserConfig, batch_fn: Callable[[int], Any],
                        budget: Budget, *, n_scales: int = 4, scale_range: float = 4.0,
                        heldout: HeldOut | None = None, eval_every: int = 1, model=None,
                        reference=None, progress=None, batch_size: int | None = None,
                        select: str = "best", name: str = "gradient",
                        step_cap: int | None = None) -> TunerResult:
    """Adam whose step size is picked each step among ``n_scales`` candidates.

    Step t evaluates the gradient at θ_t (B rollouts, forward or reverse mode) and the K
    candidates θ_t − s_k·d_t with s_k = lr_t·r^(k/(K−1) − 1/2) for k = 0 … K−1,
    r = ``scale_range`` (K·B forward rollouts, one vmapped call inside the same
    jitted program). θ_{t+1} is the candidate with the lowest training
    objective (feasible ones first) and lr_{t+1} its step size, so the rate
    adapts to the problem (a trust region on Adam's direction), starting from
    ``opt_cfg.learning_rate``; if no candidate is lower than θ_t, θ stays and
    the rate shrinks to the smallest one tried. Every candidate is offered to
    the incumbent.
    Budget as for :func:`run_gradient_batch`, (K + 1)·B rollouts a step.

    Raises:
      NonFiniteGradient: naming the step and the parameter.
    """
    theta = jax.tree_util.tree_map(jnp.asarray, theta0)
    dtype = jax.tree_util.tree_leaves(theta)[0].dtype
    opt_state = _batched_optimiser(opt_cfg.clip_norm).init(theta)
    base_arr = as_arrays(base)
    scen0 = batch_fn(0)
    bsz = _batch_size(scen0, batch_size)
    K = int(n_scales)
    ratios = (np.asarray([1.0]) if K == 1 else
              scale_range ** (np.arange(K) / (K - 1) - 0.5))
    static = dict(param=param, cfg=cfg, clip_norm=float(opt_cfg.clip_norm),
                  mode=opt_cfg.gradient_mode)
    step_fn, compile_s = aot_compile(search_step, theta, opt_state, jnp.asarray(ratios, dtype),
                                     scen0, base_arr, model, reference, **static)

    def step(state, k, frac):
        theta, opt_state, lr = state
        scen = scen0 if k == 0 else batch_fn(k)
        scales = lr * ratios
        cands, new_state, b, bc, grads, gnorm = step_fn(theta, opt_state,
                                                        jnp.asarray(scales, dtype), scen,
                                                        base_arr, model, reference)
        vals = np.asarray(bc.objective, float)
        rows = [Breakdown(*(v[j] for v in bc)) for j in range(K)]
        feas = np.asarray([is_feasible(row, cfg) for row in rows])
        order = np.argsort(np.where(np.isfinite(vals), vals, np.inf) + np.where(feas, 0, 1e300))
        j = int(order[0])
        if np.isfinite(vals[j]) and vals[j] < float(b.objective):
            nxt = (member(cands, j), new_state, float(scales[j]))
        else:
            nxt = (theta, new_state, float(scales[0]))  # no candidate improves: a shorter step
        bad = first_non_finite(grads)
        info = {"lr": lr, "grad_norm": float(gnorm), "candidate_objectives": vals.tolist()}
        return nxt, Evaluated(
            (K + 1) * bsz,
            [(0, [(theta, b)]), (0, [(member(cands, int(i)), rows[int(i)]) for i in order])],
            [(0, b, gains_to_dict(decode(theta, base, param)), info)],
            None if bad is None else NonFiniteGradient(k, *bad))

    cap = step_cap if step_cap is not None else (
        None if (budget.rollouts is not None or budget.seconds is not None) else opt_cfg.steps)
    strategy = Strategy(lambda: (theta, opt_state, float(opt_cfg.learning_rate)), step,
                        (K + 1) * bsz)
    return run_budget(name, strategy, budget, cfg, step_cap=cap, compile_s=compile_s,
                      heldout=heldout, eval_every=eval_every, select=select,
                      progress=progress)[0]
