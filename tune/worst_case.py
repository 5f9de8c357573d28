"""Worst-case search over the scenario distribution (``ftdo worst-case``).

The paper proves a settling-time bound T5 for every bounded disturbance; a
Monte Carlo study samples the distribution and may miss its worst corner.
This module searches for it: gradient ascent of a metric of the closed loop
over the scenario's parameters,

    z = (q0, q̇0, force amplitude a, frequency w, phase φ, model-error factors),

each inside the box the :class:`~ftdo_jax.scenarios.ScenarioConfig` draws it
from, from S starts at once (one jitted program vmapped over the starts,
rollouts through :func:`ftdo_jax.tune.objective.rollout_terms`). A start is a
point u ∈ [0, 1]^d of the unit box, z = lo + (hi − lo)·u; each step is a
projected signed-gradient ascent step u ← clip(u + η_t·sign(∇_u m), 0, 1)
(η_t decays linearly from ``step0`` to ``step0``/10), and each start keeps the
worst scenario it visited by the exact metric.

Metrics (the ascent follows a smooth surrogate where the metric is not smooth):

- ``convergence_time``: the last time max_j |e1_j| > tol (exact), ascended
  through the smooth time spent outside the tolerance, Σ dt·σ(log(|e1|/tol)/s)
  (``RolloutTerms.soft_conv``);
- ``ise``: ∫‖e1‖² dt (smooth);
- ``peak_torque``: max |τ| (exact), ascended through T·logsumexp(|τ|/T).

The worst found is reported against the worst of a Monte Carlo sample with as
many rollouts as the search used (drawn from another key), and, for the
convergence time, against T5.

Under a ``[control]`` table (or ``--control-period`` and the other options of
``ftdo simulate``) every rollout, of the search and of the Monte Carlo sample,
runs the sampled controller (:mod:`ftdo_jax.sampled`); the ascent's gradient
passes through the hold, and through the encoder's rounding by its
``quantiser_gradient``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax.errors import ConfigError

METRICS = ("convergence_time", "ise", "peak_torque")
#: (exact field, ascended field) of RolloutTerms per metric.
_FIELDS = {"convergence_time": ("t_conv", "soft_conv"), "ise": ("ise", "ise"),
           "peak_torque": ("peak", "soft_peak")}
#: Model-error factors of TwoLinkArm: (m1, m2, I1, I2, r1, r2).
_ARM_FIELDS = ("m1", "m2", "I1", "I2", "r1", "r2")


class Boxes(NamedTuple):
    """The searched parameters' boxes: dicts name -> (lo, hi) arrays of its shape."""

    lo: dict
    hi: dict


def scenario_boxes(cfg, n_joints: int = 2, dtype=jnp.float64, n_factors: int = 6) -> Boxes:
    """The boxes of the scenario parameters ``cfg`` varies (families on); ``n_factors``:
    the arm's model-error factors (:func:`ftdo_jax.scenarios.n_perturbed`)."""
    lo, hi = {}, {}

    def put(name, a, b):
        lo[name], hi[name] = jnp.asarray(a, dtype), jnp.asarray(b, dtype)

    if cfg.has("initial_state"):
        put("q0", _joints(cfg.q0_low, n_joints), _joints(cfg.q0_high, n_joints))
        put("dq0", _joints(cfg.dq0_low, n_joints), _joints(cfg.dq0_high, n_joints))
    if cfg.has("sinusoid"):
        put("sin_amplitude", [cfg.sin_amplitude[0]] * 2, [cfg.sin_amplitude[1]] * 2)
        put("sin_frequency", [cfg.sin_frequency[0]] * 2, [cfg.sin_frequency[1]] * 2)
        put("sin_phase", [0.0, 0.0], [2 * math.pi] * 2)
    if cfg.has("model_error") and not cfg.has("payload"):
        p = cfg.model_error_percent / 100.0
        put("factors", [1 - p] * n_factors, [1 + p] * n_factors)
    return Boxes(lo, hi)


def _joints(v, n):
    return list(v) * n if len(v) == 1 else list(v)


def to_unit(z: dict, boxes: Boxes) -> dict:
    """u = (z − lo)/(hi − lo) (0 where the box is a point)."""
    return {k: jnp.where(boxes.hi[k] > boxes.lo[k],
                         (z[k] - boxes.lo[k]) / jnp.maximum(boxes.hi[k] - boxes.lo[k], 1e-300),
                         0.0) for k in boxes.lo}


def from_unit(u: dict, boxes: Boxes) -> dict:
    return {k: boxes.lo[k] + (boxes.hi[k] - boxes.lo[k]) * u[k] for k in boxes.lo}


def scenario_params(scenarios, nominal) -> dict:
    """The searched parameters of a drawn batch (leading axis S), as a dict."""
    d = {"q0": scenarios.q0, "dq0": scenarios.dq0,
         "sin_amplitude": scenarios.disturbance.sin_amplitude,
         "sin_frequency": scenarios.disturbance.sin_frequency,
         "sin_phase": scenarios.disturbance.sin_phase}
    d["factors"] = arm_factors(scenarios.plant, nominal)
    return d


def arm_factors(plant, nominal):
    """The model-error factors of a batch of plants (leading axis S) against ``nominal``,
    in :func:`ftdo_jax.scenarios.perturb_arm`'s order: TwoLinkArm (m1, m2, I1, I2, r1, r2);
    an n-joint arm (masses, inertias, centres of mass), an inertia tensor's factor by its
    trace and a centre of mass's along its nominal direction (1 where that is zero)."""
    from ftdo_jax.arm import TwoLinkArm

    if isinstance(nominal, TwoLinkArm):
        return jnp.stack([getattr(plant, f) / getattr(nominal, f) for f in _ARM_FIELDS], axis=-1)
    out = []
    for f in ("mass", "inertia", "com"):
        p, q = getattr(plant, f), jnp.asarray(getattr(nominal, f))
        if q.ndim > 1:  # (n, 3) or (n, 3, 3) per joint: project on the nominal value
            axes = tuple(range(-q.ndim + 1, 0))
            qq = jnp.sum(q * q, axis=axes)
            out.append(jnp.where(qq > 0, jnp.sum(p * q, axis=axes) / jnp.where(qq > 0, qq, 1.0),
                                 1.0))
        else:
            out.append(p / q)
    return jnp.concatenate(out, axis=-1)


def apply_params(scenario, z: dict, nominal):
    """``scenario`` (unbatched) with the searched parameters set from ``z``."""
    from ftdo_jax.scenarios import perturb_arm

    kw = {}
    if "q0" in z:
        kw.update(q0=z["q0"], dq0=z["dq0"])
    if "sin_amplitude" in z:
        kw["disturbance"] = scenario.disturbance.replace(
            sin_amplitude=z["sin_amplitude"], sin_frequency=z["sin_frequency"],
            sin_phase=z["sin_phase"])
    if "factors" in z:
        kw["plant"] = perturb_arm(nominal, z["factors"], jnp.zeros((), z["factors"].dtype))
    return scenario.replace(**kw)


@functools.partial(jax.jit, static_argnames=("metric", "cfg", "mode"))
def ascent_step(u, scenarios, eta, gains, nominal, boxes, *, metric: str, cfg,
                mode: str = "forward"):
    """One projected signed-gradient ascent step for every start (vmapped).

    The gradient is taken as the tuner's (:func:`ftdo_jax.tune.optimise.
    value_and_grad`): by default in forward mode, one tangent per searched
    scalar (16 with every family on).

    Returns:
      ``(u', exact metric at u (S,), surrogate at u (S,), gradient norms (S,))``.
    """
    from ftdo_jax.tune.objective import rollout_terms
    from ftdo_jax.tune.optimise import value_and_grad

    smooth_f = _FIELDS[metric][1]

    def one(ui, scen):
        def f(uu):
            s = apply_params(scen, from_unit(uu, boxes), nominal)
            terms = rollout_terms(gains, s, cfg, nominal)
            return getattr(terms, smooth_f), exact_metric(terms, metric)

        (val, exact), g = value_and_grad(f, mode)(ui)
        un = {k: jnp.clip(ui[k] + eta * jnp.sign(g[k]), 0.0, 1.0) for k in ui}
        gn = jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(g)))
        return un, exact, val, gn

    return jax.vmap(one)(u, scenarios)


def exact_metric(terms, metric: str):
    """The exact ``metric`` of :class:`~ftdo_jax.tune.objective.RolloutTerms`:
    +inf for a diverged rollout (the worst case there is)."""
    return jnp.where(terms.diverged, jnp.inf, getattr(terms, _FIELDS[metric][0]))


@functools.partial(jax.jit, static_argnames=("metric", "cfg"))
def evaluate_metric(scenarios, gains, nominal, *, metric: str, cfg):
    """The exact metric of each scenario of a batch (forward only)."""
    from ftdo_jax.tune.objective import rollout_terms

    return jax.vmap(lambda s: exact_metric(rollout_terms(gains, s, cfg, nominal), metric))(
        scenarios)


def search(gains, scen_cfg, *, metric: str = "convergence_time", starts: int = 16,
           steps: int = 20, step0: float = 0.1, t_final: float = 3.0, dt: float = 1e-3,
           eps: float = 1e-4, tol: float = 1e-3, seed: int = 0, nominal=None,
           controller: str = "bfttc_ftdo", dtype=jnp.float64, progress=None,
           gradient_mode: str = "forward", control=None) -> dict:
    """Worst-case search and the equal-size Monte Carlo comparison.

    Args:
      gains: the controller's gains.
      scen_cfg: the distribution (its boxes bound the search).
      metric: one of ``METRICS``.
      starts: S, starts ascended together (drawn from the distribution, key
        ``fold_in(PRNGKey(seed), 0)``).
      steps: ascent steps; the search costs S·steps gradient rollouts.
      step0: first ascent step in unit-box coordinates.
      t_final, dt, eps, tol: the rollout.
      seed: seeds the starts; the Monte Carlo sample (S·steps scenarios) is
        drawn from ``fold_in(PRNGKey(seed), 1)``.
      gradient_mode: "forward" or "reverse" (the same gradient to round-off).
      control: a :class:`~ftdo_jax.sampled.ControlConfig`: the rollouts run the
        sampled controller (None: the continuous loop).

    Returns:
      A JSON-able dict: the worst scenarios found (sorted, worst first), the
      Monte Carlo worst and quantiles, T5, the ascent history.
    """
    from ftdo_jax.tune import checkpoint
    from ftdo_jax.tune.objective import ObjectiveConfig
    from ftdo_jax.tune.optimise import GRADIENT_MODES, aot_call, aot_compile

    from ftdo_jax import interrupt
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.arm import TwoLinkArm
    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.scenarios import draw_scenarios

    if metric not in METRICS:
        raise ConfigError("metric", metric, f"allowed: {', '.join(METRICS)}")
    if gradient_mode not in GRADIENT_MODES:
        raise ConfigError("gradient-mode", gradient_mode, f"allowed: {', '.join(GRADIENT_MODES)}")
    for name, v in (("starts", starts), ("steps", steps)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(name, v, "must be an integer >= 1")
    nominal = as_arrays(TwoLinkArm() if nominal is None else nominal, dtype)
    gains = as_arrays(gains, dtype)
    cfg = ObjectiveConfig(t_final=t_final, dt=dt, eps=eps, tol=tol, controller=controller,
                          checkpoint_chunk=0, control=control)
    key = jax.random.PRNGKey(seed)
    start = draw_scenarios(jax.random.fold_in(key, 0), starts, scen_cfg, nominal, dtype=dtype)
    from ftdo_jax.scenarios import n_perturbed

    boxes = scenario_boxes(scen_cfg, nominal.n_joints, dtype, n_factors=n_perturbed(nominal))
    z0 = {k: v for k, v in scenario_params(start, nominal).items() if k in boxes.lo}
    u = jax.vmap(lambda z: to_unit(z, boxes))(z0)
    t0 = time.perf_counter()
    # compiled once, with the tuner's per-program XLA options
    step_fn, _ = aot_compile(ascent_step, u, start, jnp.asarray(step0, dtype), gains, nominal,
                             boxes, metric=metric, cfg=cfg, mode=gradient_mode)
    best_val = np.full(starts, -np.inf)
    best_u = jax.tree_util.tree_map(np.asarray, u)
    history, start_values, k0 = [], None, 0
    store = checkpoint.current()
    slot = store.key("worst-case") if store is not None else None
    saved = store.load(slot) if store is not None else None
    if saved is not None:  # a resumed search: continue from the saved step
        u, best_val, best_u, history, start_values, k0 = (saved[n] for n in (
            "u", "best_val", "best_u", "history", "start_values", "step"))
        t0 -= saved["search_s"]
    saved_at, interrupted = time.monotonic(), False

    def save(k):
        store.save(slot, {"u": u, "best_val": best_val, "best_u": best_u, "history": history,
                         "start_values": start_values, "step": k,
                         "search_s": time.perf_counter() - t0})

    for k in range(k0, steps):
        if interrupt.requested():  # SIGINT/SIGTERM: stop between steps
            interrupted = True
            break
        if store is not None and time.monotonic() - saved_at > checkpoint.EVERY_S:
            save(k)
            saved_at = time.monotonic()
        eta = step0 * (1.0 - 0.9 * k / max(steps - 1, 1))
        u_new, exact, smooth, gn = step_fn(u, start, jnp.asarray(eta, dtype), gains, nominal,
                                           boxes)
        exact = np.asarray(exact, float)
        if k == 0:  # the metric at the starts, from the first step's own rollouts
            start_values = exact
        better = exact > best_val
        best_val = np.where(better, exact, best_val)
        best_u = {n: np.where(better.reshape((-1,) + (1,) * (np.ndim(v) - 1)), np.asarray(u[n]), v)
                  for n, v in best_u.items()}
        history.append({"step": k, "eta": eta, "max": float(exact.max()),
                        "mean": float(exact.mean()), "surrogate_mean": float(np.mean(smooth)),
                        "grad_norm_mean": float(np.mean(gn))})
        if progress is not None:
            progress(k, float(best_val.max()))
        u = u_new
    else:
        k = steps
    if store is not None:
        save(k)
    search_s = time.perf_counter() - t0
    if interrupted:
        return _partial(best_val, best_u, boxes, history, start_values, search_s, metric=metric,
                        starts=starts, steps=steps, done=k, t_final=t_final, dt=dt, tol=tol,
                        seed=seed, t5=float(fixed_time_bounds(gains).T5),
                        gradient_mode=gradient_mode, control=control)
    n_mc = starts * steps
    mc = draw_scenarios(jax.random.fold_in(key, 1), n_mc, scen_cfg, nominal, dtype=dtype)
    t1 = time.perf_counter()
    mc_vals = np.asarray(aot_call(evaluate_metric, mc, gains, nominal, metric=metric, cfg=cfg),
                         float)
    mc_s = time.perf_counter() - t1
    mc_params = scenario_params(mc, nominal)
    i_mc = int(np.nanargmax(mc_vals))
    order = np.argsort(-best_val)
    worst_z = jax.vmap(lambda uu: from_unit(uu, boxes))(
        jax.tree_util.tree_map(jnp.asarray, best_u))
    found = [{"value": float(best_val[i]), "start": int(i),
              "params": {k: np.asarray(v[i]).tolist() for k, v in worst_z.items()}}
             for i in order]
    t5 = float(fixed_time_bounds(gains).T5)
    return {
        "metric": metric, "starts": starts, "steps": steps, "rollouts": n_mc,
        "t_final": t_final, "dt": dt, "tol": tol, "seed": seed, "T5": t5,
        "gradient_mode": gradient_mode,
        "control": None if control is None else control.to_dict(),
        "worst_found": found[0]["value"], "found": found,
        "monte_carlo": {"n": n_mc, "worst": float(mc_vals[i_mc]),
                        "worst_params": {k: np.asarray(v[i_mc]).tolist()
                                         for k, v in mc_params.items() if k in boxes.lo},
                        "q50": float(np.quantile(mc_vals, 0.5)),
                        "q99": float(np.quantile(mc_vals, 0.99)),
                        "values": mc_vals.tolist()},
        "start_values": [float(x) for x in start_values],
        "boxes": {k: [np.asarray(boxes.lo[k]).tolist(), np.asarray(boxes.hi[k]).tolist()]
                  for k in boxes.lo},
        "history": history, "search_s": search_s, "monte_carlo_s": mc_s,
    }


def _partial(best_val, best_u, boxes, history, start_values, search_s, *, done, t5, **settings):
    """The result of a search stopped after ``done`` steps: the worst found so
    far, no Monte Carlo comparison, ``"interrupted": true``."""
    order = np.argsort(-best_val)
    worst_z = jax.vmap(lambda uu: from_unit(uu, boxes))(
        jax.tree_util.tree_map(jnp.asarray, best_u))
    found = [{"value": float(best_val[i]), "start": int(i),
              "params": {k: np.asarray(v[i]).tolist() for k, v in worst_z.items()}}
             for i in order] if done else []
    return {**settings, "T5": t5, "interrupted": True, "steps_done": done,
            "control": None if settings["control"] is None else settings["control"].to_dict(),
            "worst_found": found[0]["value"] if found else None, "found": found,
            "monte_carlo": None,
            "start_values": None if start_values is None else [float(x) for x in start_values],
            "history": history, "search_s": search_s}


def plot_worst_case(res: dict, path) -> str:
    """The Monte Carlo distribution of the metric, its worst, the worst found and T5."""
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.2))
    vals = np.asarray(res["monte_carlo"]["values"])
    a0.hist(vals, bins=30, color="0.7", label=f"Monte Carlo ({res['monte_carlo']['n']})")
    a0.axvline(res["monte_carlo"]["worst"], color="0.3", ls=":", label="Monte Carlo worst")
    for i, f in enumerate(res["found"]):
        a0.axvline(f["value"], color="C3", lw=1.5 if i == 0 else 0.5, alpha=1 if i == 0 else 0.4,
                   label="worst found" if i == 0 else None)
    if res["metric"] == "convergence_time":
        a0.axvline(res["T5"], color="k", ls="--", label=f"T5 = {res['T5']:.3f} s")
    a0.set_xlabel(res["metric"])
    a0.set_ylabel("count")
    a0.legend(fontsize=8)
    h = res["history"]
    a1.plot([x["step"] for x in h], [x["max"] for x in h], "-o", ms=3, label="max over starts")
    a1.plot([x["step"] for x in h], [x["mean"] for x in h], "-", label="mean over starts")
    a1.axhline(res["monte_carlo"]["worst"], color="0.3", ls=":", label="Monte Carlo worst")
    a1.set_xlabel("ascent step")
    a1.set_ylabel(res["metric"])
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    fig.suptitle(f"worst-case search: {res['starts']} starts x {res['steps']} steps against "
                 f"{res['monte_carlo']['n']} Monte Carlo samples")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


# --------------------------------------------------------------------------- CLI


def register(sub, common) -> None:
    p = sub.add_parser(
        "worst-case", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="search the scenario distribution for the worst case of given gains",
        description=__doc__)
    p.add_argument("--gains", metavar="FILE", help="gains (ftdo tune's gains.json or TOML); "
                   "default the paper's")
    p.add_argument("--config", metavar="FILE.toml", help="the distribution: a [scenarios] "
                   "table (e.g. ftdo tune's scenarios.toml), and a [control] table for the "
                   "sampled controller; default ScenarioConfig's, the continuous loop")
    p.add_argument("--arm", help="the nominal arm: two_link (default), planar:N, ur5, panda, "
                   "FILE.urdf, FILE.xml (MJCF) or FILE.toml")
    p.add_argument("--metric", default="convergence_time", choices=METRICS,
                   help="metric to maximise (default convergence_time)")
    p.add_argument("--starts", type=int, default=16, help="starts ascended together (default 16)")
    p.add_argument("--steps", type=int, default=20, help="ascent steps (default 20)")
    p.add_argument("--step0", type=float, default=0.1,
                   help="first ascent step in unit-box coordinates (default 0.1)")
    p.add_argument("--t-final", type=float, default=3.0, help="horizon [s] (default 3)")
    p.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default %(default)g)")
    p.add_argument("--tol", type=float, default=1e-3, help="convergence tolerance [rad] "
                   "(default %(default)g)")
    p.add_argument("--seed", type=int, default=0, help="seed of the starts and the Monte Carlo "
                   "(default %(default)s)")
    p.add_argument("--gradient-mode", default="forward", choices=("forward", "reverse"),
                   help="how the ascent's gradient is taken: forward (jax.jacfwd, default) "
                        "or reverse (jax.grad); the same gradient")
    p.add_argument("--out", metavar="DIR", help="output directory (required unless --resume)")
    p.add_argument("--resume", metavar="DIR", help="continue the interrupted search in DIR "
                   "from its checkpoint (its settings are read from DIR/checkpoint)")
    from ftdo_jax.commands import add_control_options

    add_control_options(p)
    p.set_defaults(func=run, parser_defaults={a.dest: a.default for a in p._actions})


def run(args) -> int:
    """``ftdo worst-case``. The output folder is locked for the run
    (:mod:`ftdo_jax.outdir`); SIGINT/SIGTERM stop the ascent at its next step
    and write the worst found so far (``"interrupted": true``, exit 130 or
    143); ``--resume DIR`` continues (:mod:`ftdo_jax.tune.checkpoint`)."""
    from ftdo_jax.tune import checkpoint

    from ftdo_jax import interrupt, outdir
    from ftdo_jax.commands import resolve_control, tables
    from ftdo_jax.config import load_gains_file, load_toml
    from ftdo_jax.gains import Gains
    from ftdo_jax.scenarios import ScenarioConfig

    if args.out is None and not args.resume:
        raise ConfigError("--out", None, "required: the output folder (or --resume DIR)")
    args = checkpoint.resumed_args(args)
    from ftdo_jax.commands import load_toml_arm
    from ftdo_jax.config import arm_from_spec

    spec = getattr(args, "arm", None)
    arm_table = load_toml_arm(spec, tables(args)) if spec and spec.endswith(".toml") else None
    nominal = (arm_from_spec(arm_table.pop("kind", "two_link"), arm_table) if arm_table is not None
               else arm_from_spec(spec or "two_link"))
    base = Gains() if nominal.n_joints == 2 else Gains().for_joints(nominal.n_joints)
    gains = load_gains_file(args.gains, base) if args.gains else base
    data = load_toml(args.config, tables(args)) if args.config else {}
    scen = ScenarioConfig.from_dict(data.get("scenarios", {}))
    for name in ("step0", "t_final", "dt", "tol"):
        v = getattr(args, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(name.replace("_", "-"), v, "must be a finite number > 0")
    control = resolve_control(args, data.get("control"), float(args.dt))
    out = outdir.hold(args.out)  # one writer per folder, to the end of the run
    if not args.resume:
        checkpoint.save_args(out, args)
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    with checkpoint.session(out, resume=bool(args.resume)), interrupt.deferred():
        res = search(gains, scen, metric=args.metric, starts=args.starts, steps=args.steps,
                     step0=args.step0, t_final=args.t_final, dt=args.dt, tol=args.tol,
                     seed=args.seed, dtype=dtype, gradient_mode=args.gradient_mode,
                     nominal=nominal, control=control, progress=lambda k, v: print(
                         f"  step {k}: worst so far {v:.6g}", file=sys.stderr))
    res["gains_file"] = args.gains
    (out / "worst_case.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    if res.get("interrupted"):
        worst = res["worst_found"]
        print(f"{args.metric}: worst found so far {'-' if worst is None else f'{worst:.6g}'} "
              f"({res['steps_done']} of {args.steps} steps; no Monte Carlo comparison)")
        return checkpoint.report_interrupted(out, "worst-case")
    plot_worst_case(res, out / "worst_case.png")
    mc = res["monte_carlo"]
    print(f"{args.metric}: worst found {res['worst_found']:.6g} "
          f"({args.starts} starts x {args.steps} steps), Monte Carlo worst {mc['worst']:.6g} "
          f"of {mc['n']} (median {mc['q50']:.6g})"
          + (f", T5 = {res['T5']:.4g} s" if args.metric == "convergence_time" else ""))
    if args.metric == "convergence_time" and res["worst_found"] > res["T5"]:
        print(f"  the bound is broken: a scenario converges after T5 "
              f"(t_final {args.t_final:g} s; see worst_case.json)")
    if control is not None:
        print("  sampled controller: " + ", ".join(
            f"{k} = {v}" for k, v in control.to_dict().items() if v is not None))
    print(f"wrote {out}/worst_case.json, worst_case.png "
          f"(search {res['search_s']:.0f} s, Monte Carlo {res['monte_carlo_s']:.0f} s)")
    return 0


__all__ = ["METRICS", "Boxes", "apply_params", "ascent_step", "plot_worst_case", "run",
           "scenario_boxes", "search"]
