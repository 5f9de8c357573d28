"""Gradient-free baselines at an equal budget of rollouts or seconds: CMA-ES and random search.

Both minimise the same training objective (cost + constraint penalty) as the
gradient tuner, over the same unconstrained ``theta`` (flattened), on the same
training scenarios, and are scored on the same held-out set. One candidate on
a batch of B scenarios costs B rollouts; a population of P candidates is one
jitted, vmapped call of P·B rollouts (forward only). A candidate whose
objective is not finite ranks last (CMA-ES is told a large finite value).
Both are a :class:`~ftdo_jax.tune.optimise.Strategy` (ask a population,
evaluate it, tell the optimiser) driven by the tuners' one budget loop,
:func:`~ftdo_jax.tune.optimise.run_budget`.
"""

from __future__ import annotations

import functools
import math
import pickle
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from ftdo_jax.tune.objective import Breakdown, ObjectiveConfig, breakdown, is_feasible
from ftdo_jax.tune.optimise import (
    Budget,
    Evaluated,
    HeldOut,
    Strategy,
    TunerResult,
    aot_compile,
    not_run,
    run_budget,
)
from ftdo_jax.tune.params import Parametrisation, decode, flatten

from ftdo_jax._pytree import as_arrays
from ftdo_jax.gains import gains_to_dict


@functools.partial(jax.jit, static_argnames=("unflatten", "param", "cfg"))
def evaluate_population(X, scenarios, base, model, reference, *, unflatten, param, cfg):
    """The :class:`Breakdown` of each row of ``X`` (P, d): leaves of shape (P,)."""

    def one(x):
        return breakdown(decode(unflatten(x), base, param), scenarios, cfg, model, reference)

    return jax.vmap(one)(X)


def make_population_eval(unflatten: Callable, base, param: Parametrisation, cfg: ObjectiveConfig,
                         model=None, reference=None):
    """``(X: (P, d), scenarios) -> Breakdown`` with (P,) leaves (jitted)."""
    base = as_arrays(base)
    return lambda X, scenarios: evaluate_population(
        X, scenarios, base, model, reference, unflatten=unflatten, param=param, cfg=cfg)


def _row(b: Breakdown, i: int) -> Breakdown:
    return Breakdown(*(v[i] for v in b))


def _budget(budget, budget_seconds) -> Budget:
    return budget if isinstance(budget, Budget) else Budget(budget, budget_seconds)


def _population_loop(name, ask, tell, x0, theta_dtype, unflatten, base, param, cfg, batch_fn,
                     budget: Budget, batch_size, round_size, *, heldout, model, reference,
                     progress, select, save=None, restore=None):
    """CMA-ES and random search as a :class:`Strategy`: ``ask(rnd) -> X (P, d)``,
    evaluate the population (one jitted, vmapped call), ``tell(X, vals)``; the
    candidates are offered best first, the round's best is recorded. ``save``
    and ``restore``: the optimiser's own state, for checkpoints
    (:class:`Strategy`)."""
    wall0 = time.perf_counter()
    if budget.rollouts is not None and round_size * batch_size > budget.rollouts:
        return not_run(name, budget, 0.0, time.perf_counter() - wall0,
                       f"not run: one round ({round_size} x {batch_size} rollouts) exceeds the "
                       f"budget of {budget.rollouts}")
    base_arr = as_arrays(base)
    static = dict(unflatten=unflatten, param=param, cfg=cfg)
    X_probe = jnp.zeros((round_size, x0.size), theta_dtype)
    evaluate, compile_s = aot_compile(evaluate_population, X_probe, batch_fn(0), base_arr, model,
                                      reference, **static)

    def step(state, rnd, frac):
        X = np.asarray(ask(rnd), float)
        b = evaluate(jnp.asarray(X, dtype=theta_dtype), batch_fn(rnd), base_arr, model,
                     reference)
        vals = np.asarray(b.objective, dtype=float)
        vals = np.where(np.isfinite(vals), vals, np.inf)
        tell(X, vals)
        rows = [_row(b, i) for i in range(len(X))]
        order = [int(i) for i in np.argsort(vals) if np.isfinite(vals[i])]
        i = int(np.argmin(vals))
        info = {"median_objective": float(np.median(vals)),
                "n_feasible": int(sum(is_feasible(row, cfg) for row in rows))}
        gains = gains_to_dict(decode(unflatten(jnp.asarray(X[i])), base, param))
        return state, Evaluated(len(X) * batch_size,
                                [(0, [(unflatten(jnp.asarray(X[j])), rows[j]) for j in order])],
                                [(0, rows[i], gains, info)])

    strategy = Strategy(lambda: None, step, round_size * batch_size, save, restore)
    return run_budget(name, strategy, budget, cfg,
                      compile_s=compile_s, heldout=heldout, select=select,
                      progress=progress, unit="round")[0]


def run_cma(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
            batch_fn: Callable[[int], Any], budget, batch_size: int, *,
            sigma0: float = 0.3, popsize: int | None = None, seed: int = 0,
            heldout: HeldOut | None = None, model=None, reference=None,
            progress=None, select: str = "best", budget_seconds: float | None = None
            ) -> TunerResult:
    """CMA-ES (the ``cma`` package) from ``theta0`` with step ``sigma0`` (log units).

    Generation g is evaluated on ``batch_fn(g)``; it runs while a whole
    generation (popsize · batch_size rollouts) fits in ``budget`` (rollouts,
    or a :class:`Budget`) and, if given, in ``budget_seconds``.
    """
    import cma

    x0, unflatten = flatten(theta0)
    opts = {"seed": int(seed) + 1, "verbose": -9}  # cma treats seed 0 as "random"
    if popsize is not None:
        opts["popsize"] = int(popsize)
    box = {"es": cma.CMAEvolutionStrategy(np.asarray(x0, float), float(sigma0), opts)}

    def tell(X, vals):
        finite = vals[np.isfinite(vals)]
        worst = float(np.max(finite)) if finite.size else 1.0
        box["es"].tell(list(X), [float(v) if np.isfinite(v) else 10.0 * abs(worst) + 1e6
                                 for v in vals])

    return _population_loop("cma", lambda rnd: box["es"].ask(), tell, x0, x0.dtype, unflatten,
                            base, param, cfg, batch_fn, _budget(budget, budget_seconds),
                            batch_size, box["es"].popsize, heldout=heldout, model=model,
                            reference=reference, progress=progress, select=select,
                            save=lambda: pickle.dumps(box["es"]),
                            restore=lambda b: box.update(es=pickle.loads(b)))


def run_random(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
               batch_fn: Callable[[int], Any], budget, batch_size: int, *,
               spread: float = math.log(4.0), round_size: int = 10, seed: int = 0,
               heldout: HeldOut | None = None, model=None, reference=None,
               progress=None, select: str = "best", budget_seconds: float | None = None
               ) -> TunerResult:
    """Random search: θ uniform in θ0 ± ``spread`` per entry (log units for
    positive gains: a factor e^spread either way), in rounds of ``round_size``
    candidates; the first candidate of the first round is θ0 itself. Budget as
    for :func:`run_cma`; rounds are whole (a rollout budget that is not a
    multiple of a round leaves the remainder unspent)."""
    x0, unflatten = flatten(theta0)
    x0_dtype = x0.dtype
    x0n = np.asarray(x0, float)
    rng = np.random.default_rng(seed)
    bud = _budget(budget, budget_seconds)
    if bud.rollouts is not None:
        round_size = max(1, min(round_size, bud.rollouts // batch_size))

    def ask(rnd):
        X = x0n + rng.uniform(-spread, spread, size=(round_size, x0n.size))
        if rnd == 0:
            X[0] = x0n
        return X

    def restore(state):
        rng.bit_generator.state = state

    return _population_loop("random", ask, lambda X, v: None, x0, x0_dtype, unflatten, base,
                            param, cfg, batch_fn, bud, batch_size, round_size, heldout=heldout,
                            model=model, reference=reference, progress=progress, select=select,
                            save=lambda: rng.bit_generator.state, restore=restore)
