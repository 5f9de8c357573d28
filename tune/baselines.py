"""Gradient-free baselines at an equal budget of rollouts: CMA-ES and random search.

Both minimise the same training objective (cost + constraint penalty) as the
gradient tuner, over the same unconstrained ``theta`` (flattened), on the same
training scenarios, and are scored on the same held-out set. One candidate on
a batch of B scenarios costs B rollouts; a population of P candidates is one
jitted, vmapped call of P·B rollouts (forward only). A candidate whose
objective is not finite ranks last (CMA-ES is told a large finite value).
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from ftdo_jax.tune.objective import Breakdown, ObjectiveConfig, breakdown, is_feasible
from ftdo_jax.tune.optimise import HeldOut, Incumbent, TunerResult, breakdown_to_dict
from ftdo_jax.tune.params import Parametrisation, decode, flatten

from ftdo_jax._pytree import as_arrays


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


def _offer_population(best: Incumbent, X, b: Breakdown, unflatten, cfg, rnd) -> np.ndarray:
    vals = np.asarray(b.objective, dtype=float)
    vals = np.where(np.isfinite(vals), vals, np.inf)
    for i in np.argsort(vals):
        if not np.isfinite(vals[i]):
            break
        if best.offer(unflatten(jnp.asarray(X[i])), _row(b, i), cfg, rnd):
            break  # the lowest feasible one
    return vals


def _record(history, rnd, rollouts, vals, b: Breakdown, cfg, t_start):
    i = int(np.argmin(vals))
    history.append({"round": rnd, "rollouts": rollouts, "wall_s": time.perf_counter() - t_start,
                    "best_objective": float(vals[i]),
                    "median_objective": float(np.median(vals)),
                    "n_feasible": int(sum(is_feasible(_row(b, j), cfg) for j in range(len(vals)))),
                    **{f"best_{k}": v for k, v in breakdown_to_dict(_row(b, i)).items()}})


def _curve_point(curve, heldout, best, name, rollouts):
    if heldout is not None and best.theta is not None:
        curve.append((rollouts, float(heldout(best.theta, (name, best.version)).cost)))


def run_cma(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
            batch_fn: Callable[[int], Any], budget: int, batch_size: int, *,
            sigma0: float = 0.3, popsize: int | None = None, seed: int = 0,
            heldout: HeldOut | None = None, model=None, reference=None,
            progress=None, select: str = "best") -> TunerResult:
    """CMA-ES (the ``cma`` package) from ``theta0`` with step ``sigma0`` (log units).

    Generation g is evaluated on ``batch_fn(g)``; it runs while a whole
    generation (popsize · batch_size rollouts) fits in ``budget``.
    """
    import cma

    t_start = time.perf_counter()
    x0, unflatten = flatten(theta0)
    opts = {"seed": int(seed) + 1, "verbose": -9}  # cma treats seed 0 as "random"
    if popsize is not None:
        opts["popsize"] = int(popsize)
    es = cma.CMAEvolutionStrategy(np.asarray(x0, float), float(sigma0), opts)
    evaluate = make_population_eval(unflatten, base, param, cfg, model, reference)
    best, history, curve = Incumbent(select), [], []
    rollouts, gen = 0, 0
    while rollouts + es.popsize * batch_size <= budget:
        X = np.asarray(es.ask())
        b = evaluate(jnp.asarray(X, dtype=x0.dtype), batch_fn(gen))
        rollouts += len(X) * batch_size
        vals = _offer_population(best, X, b, unflatten, cfg, gen)
        finite = vals[np.isfinite(vals)]
        worst = float(np.max(finite)) if finite.size else 1.0
        es.tell(list(X), [float(v) if np.isfinite(v) else 10.0 * abs(worst) + 1e6 for v in vals])
        _record(history, gen, rollouts, vals, b, cfg, t_start)
        _curve_point(curve, heldout, best, "cma", rollouts)
        if progress is not None:
            progress(gen, float(np.min(vals)), rollouts)
        gen += 1
    return TunerResult("cma", best.theta, best.train, rollouts, time.perf_counter() - t_start,
                       curve, history)


def run_random(theta0: dict, base, param: Parametrisation, cfg: ObjectiveConfig,
               batch_fn: Callable[[int], Any], budget: int, batch_size: int, *,
               spread: float = math.log(4.0), round_size: int = 10, seed: int = 0,
               heldout: HeldOut | None = None, model=None, reference=None,
               progress=None, select: str = "best") -> TunerResult:
    """Random search: θ uniform in θ0 ± ``spread`` per entry (log units for
    positive gains: a factor e^spread either way), in rounds of ``round_size``
    candidates; the first candidate of the first round is θ0 itself."""
    t_start = time.perf_counter()
    x0, unflatten = flatten(theta0)
    x0_dtype = x0.dtype
    x0 = np.asarray(x0, float)
    rng = np.random.default_rng(seed)
    evaluate = make_population_eval(unflatten, base, param, cfg, model, reference)
    best, history, curve = Incumbent(select), [], []
    rollouts, rnd = 0, 0
    while rollouts + batch_size <= budget:
        p = min(round_size, (budget - rollouts) // batch_size)
        X = x0 + rng.uniform(-spread, spread, size=(p, x0.size))
        if rnd == 0:
            X[0] = x0
        b = evaluate(jnp.asarray(X, dtype=x0_dtype), batch_fn(rnd))
        rollouts += p * batch_size
        vals = _offer_population(best, X, b, unflatten, cfg, rnd)
        _record(history, rnd, rollouts, vals, b, cfg, t_start)
        _curve_point(curve, heldout, best, "random", rollouts)
        if progress is not None:
            progress(rnd, float(np.min(vals)), rollouts)
        rnd += 1
    return TunerResult("random", best.theta, best.train, rollouts, time.perf_counter() - t_start,
                       curve, history)
