"""``ftdo tune``: tune the gains by gradient descent through the simulator, and
compare with CMA-ES and random search at an equal budget of rollouts.

Outputs in ``--out DIR``: ``gains.json`` (the gradient tuner's gains; load it
with ``--gains``), ``gains_<tuner>.json`` for every tuner, ``history.json``,
``result.json`` and ``tuning.png`` (held-out cost against rollouts used).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import json
import math
import sys
import time
from pathlib import Path

from ftdo_jax.errors import ConfigError
from ftdo_jax.progress import CompileNotice, compiling

#: The default configuration (:func:`default_config_file`, installed with the
#: package as ``ftdo_jax/tune/default.toml``, is the same, as a file to copy).
DEFAULTS: dict = {
    "tune": {
        "steps": 40,
        "train_size": 8,
        "heldout_size": 32,
        "fresh_batches": False,
        "seed": 0,
        "baselines": ["cma"],
        "tune_exponents": False,
        "alpha1_range": [0.1, 0.95],
        "beta1_range": [1.05, 3.0],
        "learning_rate": 0.15,
        "schedule": "cosine",
        "warmup_steps": 5,
        "final_lr_fraction": 0.1,
        "clip_norm": 1.0,
        "gradient_mode": "forward",
        "eval_every_rollouts": 80,
        "cma_sigma0": 0.3,
        "cma_popsize": 8,
        "random_spread": 1.0,
        "random_round": 10,
        "mn_pairs": [],
        "budget_seconds": 90.0,
        "gradient": "search",
        "search_scales": 4,
        "search_range": 8.0,
        "gradient_members": 1,
        "member_lr_spread": 4.0,
        "objective": "mean",
        "cvar_level": 0.9,
        "pareto": 0,
        "pareto_lambda_range": [1e-7, 1e-4],
        "validate_n": 512,
        "validate_t_final": 5.0,
        "validate_seed": 1000,
        "ise_max_ratio": 0.0,
    },
    "objective": {
        "t_final": 3.0,
        "dt": 1e-3,
        "eps": 1e-4,
        "lambda_tau": 0.0,
        "lambda_chattering": 0.0,
        "lambda_peak": 1.2e-4,
        "T_target": 1.745,
        "tau_max": 1e5,
        "stability_margin": 0.9,
        "penalty_weight": 1.0,
        "penalty_sharpness": 100.0,
        "peak_temperature": 0.25,
        "checkpoint_chunk": 0,
        "controller": "bfttc_ftdo",
    },
    "scenarios": {},  # ScenarioConfig's defaults, the same as ftdo montecarlo's
}

BASELINES = ("cma", "random")


def _register_sections():
    import ftdo_jax.scenarios  # noqa: F401  (registers the [scenarios] table)
    from ftdo_jax.config import register_section

    register_section("tune", tuple(DEFAULTS["tune"]) + ("budget",))
    register_section("objective", tuple(DEFAULTS["objective"]))


def default_config_file():
    """The packaged ``default.toml`` (package data of ``ftdo_jax.tune``), found
    through ``importlib.resources``, so it works from an installed wheel."""
    from importlib.resources import files

    return files("ftdo_jax.tune") / "default.toml"


def load_config(path=None) -> dict:
    """DEFAULTS, updated table by table from ``path`` (validated by ``load_toml``);
    with no ``path``, from :func:`default_config_file`."""
    from ftdo_jax.config import load_toml

    _register_sections()
    cfg = copy.deepcopy(DEFAULTS)
    if not path and default_config_file().is_file():
        path = str(default_config_file())
    if path:
        data = load_toml(path)
        for table, values in data.items():
            cfg.setdefault(table, {}).update(values)
    return cfg


def _int(v, name, lo=1):
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(name, v, f"must be an integer >= {lo}")
    return v


def _num(v, name):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(name, v, "must be a finite number > 0")
    return float(v)


def mn_pairs(v, base) -> list:
    """The (m, n) pairs of the outer search: ``[]`` means the starting gains' own."""
    if not isinstance(v, (list, tuple)):
        raise ConfigError("tune.mn_pairs", v, "must be a list of [m, n] pairs")
    out = []
    for pair in v:
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ConfigError("tune.mn_pairs", v, "must be a list of [m, n] pairs")
        out.append((pair[0], pair[1]))
    return list(dict.fromkeys(out)) or [(base.m, base.n)]


def parse_baselines(v) -> tuple:
    """``"cma,random"`` or a list -> a tuple of known names ("" or "none": no baseline)."""
    if isinstance(v, str):
        v = [] if v.strip().lower() in ("", "none") else [x.strip() for x in v.split(",")]
    if not isinstance(v, (list, tuple)):
        raise ConfigError("tune.baselines", v, f"must be a list; allowed: {', '.join(BASELINES)}")
    for b in v:
        if b not in BASELINES:
            raise ConfigError("baseline", b, f"unknown; allowed: {', '.join(BASELINES)}")
    if "cma" in v and importlib.util.find_spec("cma") is None:
        raise ConfigError("baseline", "cma", "needs the cma package: pip install 'ftdo-jax[baselines]'")
    return tuple(dict.fromkeys(v))


def register(sub, common) -> None:
    _register_sections()  # so that any command accepts a config file with these tables
    p = sub.add_parser(
        "tune", parents=[common],
        help="tune the gains through the simulator (Adam), against CMA-ES and random search",
        description="Tune k0, k1, alpha, beta, kappa1..4 (optionally alpha1, beta1) by gradient "
                    "descent through batched closed-loop rollouts, under T5 <= T_target and "
                    "peak |tau| <= tau_max; compare with CMA-ES and random search at an equal "
                    "budget of rollouts, scored on held-out scenarios.")
    p.add_argument("--config", metavar="FILE.toml", help="settings ([tune], [objective], "
                   "[scenarios], [gains] = starting gains, [arm] = nominal arm); "
                   f"default: {default_config_file()}")
    p.add_argument("--steps", type=int, help="gradient steps (default 40; or --budget / batch)")
    p.add_argument("--budget", type=int, metavar="ROLLOUTS",
                   help="training rollouts per tuner (default steps x train_size)")
    p.add_argument("--baseline", metavar="LIST", help="comma list of baselines: cma,random "
                   "(default both; 'none' for none)")
    p.add_argument("--budget-seconds", type=float, metavar="S",
                   help="tuning seconds per tuner, compilation excluded (default: [tune] "
                        "budget_seconds = 60 unless --steps or --budget is given)")
    p.add_argument("--pareto", type=int, metavar="K",
                   help="tune K weightings of tracking against torque (lambda_tau log-spaced) "
                        "in one vmapped program; writes pareto.json and pareto.png")
    p.add_argument("--validate-n", type=int, metavar="N",
                   help="scenarios of the held-out study in result.md (default 512; 0: none)")
    p.add_argument("--seed", type=int, help="seed of the scenarios and the baselines")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.set_defaults(func=run)


def _settings(args) -> dict:
    cfg = load_config(args.config)
    t = cfg["tune"]
    if args.seed is not None:
        t["seed"] = args.seed
    if args.baseline is not None:
        t["baselines"] = args.baseline
    b = _int(t["train_size"], "tune.train_size")
    budget = args.budget if args.budget is not None else t.get("budget")
    if budget is not None:
        budget = _int(budget, "budget", lo=b)
    steps = _int(args.steps, "steps") if args.steps is not None else _int(t["steps"], "tune.steps")
    t.update(steps=steps, budget=budget, baselines=parse_baselines(t["baselines"]))
    check_settings(cfg)
    return cfg


def check_settings(cfg: dict) -> None:
    """Types, ranges, RK4 stability and memory of a tuning run, before anything runs.

    Flags must be booleans (``tune_exponents = "yes"`` is refused), ranges
    pairs of finite numbers, the objective's horizon a whole number of steps,
    its step within RK4's stability limit for the starting gains (as
    ``ftdo simulate`` checks it), the starting gains one value per joint of the
    nominal arm, and the gradient's estimated memory within the limit.
    """
    from ftdo_jax import validate
    from ftdo_jax.config import arm_from_spec
    from ftdo_jax.gains import Gains, gains_from_dict, validate_gains
    from ftdo_jax.scenarios import ScenarioConfig

    t, o = cfg["tune"], cfg["objective"]
    for k in ("fresh_batches", "tune_exponents"):
        if k in t:
            validate.boolean(f"tune.{k}", t[k])
    for k in ("alpha1_range", "beta1_range", "pareto_lambda_range"):
        if k in t:
            validate.numbers(f"tune.{k}", t[k], shapes=[(2,)],
                             what="a pair [low, high] of finite numbers")
    validate.integer("tune.seed", t.get("seed", 0), lo=0, hi=validate.MAX_SEED)
    for k, lo in (("train_size", 1), ("heldout_size", 1), ("eval_every_rollouts", 1),
                  ("random_round", 1), ("cma_popsize", 2), ("warmup_steps", 0),
                  ("validate_n", 0)):
        if k in t:
            validate.integer(f"tune.{k}", t[k], lo=lo)
    for k in ("learning_rate", "cma_sigma0", "random_spread", "clip_norm", "final_lr_fraction",
              "budget_seconds"):
        if t.get(k) is not None:
            validate.number(f"tune.{k}", t[k], lo=0, lo_open=True)
    if "schedule" in t:
        validate.string("tune.schedule", t["schedule"], ("cosine", "constant"))
    n_steps = validate.steps(o["t_final"], o["dt"], t_name="objective.t_final",
                             dt_name="objective.dt")
    eps = validate.number("objective.eps", o["eps"], lo=0, lo_open=True)
    k = o.get("checkpoint_chunk", "auto")
    if k != "auto":
        k = validate.integer("objective.checkpoint_chunk", k, lo=0)
    nominal = arm_from_spec("two_link", cfg.get("arm"))
    nj = nominal.n_joints
    base = Gains().for_joints(nj) if nj != 2 else Gains()
    base = validate_gains(gains_from_dict(cfg["gains"], base) if "gains" in cfg else base, nj)
    validate.stable_dt(base, float(o["dt"]), eps, name="objective.dt")
    for pair in mn_pairs(t.get("mn_pairs", []), base):
        validate_gains(dataclasses.replace(base, m=pair[0], n=pair[1]), nj)
    b = int(t.get("train_size", 1))
    steps = int(t.get("steps") or 0)
    budget = t.get("budget") or steps * b
    work = (steps * b + budget * len(t.get("baselines") or ())) * n_steps
    if work > validate.MAX_SAMPLE_STEPS:
        raise ConfigError("steps", steps, f"{work:.3g} sample-steps of training; allowed: at "
                          f"most {validate.MAX_SAMPLE_STEPS:.0e}")
    validate.scenario_config(ScenarioConfig.from_dict(cfg["scenarios"]), nj)
    kept = n_steps if k == 0 else 2 * int(math.sqrt(n_steps)) + 1 if k == "auto" \
        else n_steps // k + k
    batch = max(b, int(t.get("heldout_size", 1)), int(t.get("cma_popsize", 1)) * b)
    validate.check_memory("tune.train_size", b, 4.0 * batch * kept * 40 * nj * 8,
                          f"the gradient through {batch} rollouts of {n_steps} steps")


def _tqdm(enabled, **kw):
    from tqdm import tqdm

    return tqdm(disable=not enabled, file=sys.stderr, dynamic_ncols=True, **kw)


def _budget(args, t) -> tuple:
    """``(gradient budget, gradient step cap or None, baselines' budget or None)``.

    ``--budget-seconds`` (or ``[tune] budget_seconds``, unless ``--steps`` or
    ``--budget`` is given) limits every tuner's tuning seconds; ``--budget``
    every tuner's rollouts; ``--steps`` the gradient steps. With only a step
    count the baselines get the rollouts the gradient tuner used (None here).
    """
    from ftdo_jax.tune.optimise import Budget

    secs = args.budget_seconds
    if secs is None and args.steps is None and args.budget is None:
        secs = t.get("budget_seconds") or None
    if secs is not None:
        secs = _num(secs, "budget_seconds")
    rollouts = t["budget"]
    if rollouts is None and secs is None:
        return Budget(), t["steps"], None
    cap = args.steps if args.steps is not None else None
    return Budget(rollouts, secs), cap, Budget(rollouts, secs)


def scenarios_toml(scen_cfg) -> str:
    """``[scenarios]`` of ``scen_cfg`` as TOML (every key, so the file is the whole
    distribution: ``ftdo montecarlo --config scenarios.toml`` draws from it)."""
    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    lines = ["# The scenario distribution `ftdo tune` trained and scored on.",
             "# Validate tuned gains on it: ftdo montecarlo --config scenarios.toml --gains ...",
             "[scenarios]"]
    for k, v in scen_cfg.to_dict().items():
        if v is not None:
            lines.append(f"{k} = {fmt(v)}")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    import jax
    import numpy as np
    from ftdo_jax.tune.baselines import run_cma, run_random
    from ftdo_jax.tune.objective import ObjectiveConfig, is_feasible
    from ftdo_jax.tune.optimise import (
        Budget,
        HeldOut,
        NonFiniteGradient,
        OptimiserConfig,
        breakdown_to_dict,
        evaluate_theta,
        lr_spread,
        run_gradient_batch,
        run_gradient_search,
    )
    from ftdo_jax.tune.params import decode, encode, make_parametrisation

    from ftdo_jax.config import arm_from_spec
    from ftdo_jax.gains import Gains, gains_from_dict, gains_to_dict, validate_gains
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios
    from ftdo_jax.simulate import max_stable_dt

    cfg = _settings(args)
    t = cfg["tune"]
    risk = t["objective"]
    if risk not in ("mean", "cvar"):
        raise ConfigError("tune.objective", risk, "allowed: mean, cvar")
    obj_cfg = ObjectiveConfig.from_dict({**cfg["objective"], "risk": risk,
                                         "cvar_level": t["cvar_level"]})
    scen_cfg = ScenarioConfig.from_dict(cfg["scenarios"])
    opt_cfg = OptimiserConfig(
        steps=t["steps"], learning_rate=_num(t["learning_rate"], "tune.learning_rate"),
        schedule=t["schedule"], warmup_steps=t["warmup_steps"],
        final_lr_fraction=t["final_lr_fraction"], clip_norm=t["clip_norm"],
        gradient_mode=t["gradient_mode"])
    param = make_parametrisation(bool(t["tune_exponents"]), t["alpha1_range"], t["beta1_range"])
    nominal = arm_from_spec("two_link", cfg.get("arm"))
    base = gains_from_dict(cfg["gains"]) if "gains" in cfg else Gains()
    base = validate_gains(base.for_joints(nominal.n_joints), nominal.n_joints)
    theta0 = encode(base, param)
    B, H = _int(t["train_size"], "tune.train_size"), _int(t["heldout_size"], "tune.heldout_size")
    seed = _int(t["seed"], "tune.seed", lo=0)
    budget, cap, base_budget = _budget(args, t)
    fresh = bool(t["fresh_batches"])
    eval_every = _int(t["eval_every_rollouts"], "tune.eval_every_rollouts")
    kind = t["gradient"]
    if kind not in ("search", "adam"):
        raise ConfigError("tune.gradient", kind, "allowed: search, adam")
    K = _int(t["search_scales"], "tune.search_scales")
    R = _int(t["gradient_members"], "tune.gradient_members")
    pareto = args.pareto if args.pareto is not None else t["pareto"]
    pareto = _int(pareto, "pareto", lo=0)
    n_val = args.validate_n if args.validate_n is not None else t["validate_n"]
    n_val = _int(n_val, "validate_n", lo=0)
    val_seed = _int(t["validate_seed"], "tune.validate_seed", lo=0)
    val_t = _num(t["validate_t_final"], "tune.validate_t_final")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dtype = np.float64 if args.dtype == "float64" else np.float32

    key = jax.random.PRNGKey(seed)
    train_key, held_key = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
    fixed_train = draw_scenarios(train_key, B, scen_cfg, nominal, dtype=dtype)
    heldout_set = draw_scenarios(held_key, H, scen_cfg, nominal, dtype=dtype)
    (out / "scenarios.toml").write_text(scenarios_toml(scen_cfg))

    def batch_fn(i):
        if not fresh or i == 0:
            return fixed_train
        return draw_scenarios(train_key, B, scen_cfg, nominal, start=i * B, dtype=dtype)

    common = dict(model=nominal, reference=None, select="latest" if fresh else "best")
    heldout = HeldOut(heldout_set, base, param, obj_cfg, model=nominal)
    show = not args.no_progress
    t_total = time.perf_counter()

    if pareto:
        from ftdo_jax.tune.pareto import run_pareto_command

        return run_pareto_command(
            pareto, theta0, base, param, obj_cfg, opt_cfg, batch_fn, budget, cap, heldout,
            out, t=t, nominal=nominal, scen_cfg=scen_cfg, show=show, t_total=t_total)

    def describe(name, res, gains_base=base, scorer=None):
        scorer = heldout if scorer is None else scorer
        if res is not None and not res.ran:
            return {"tuner": name, "ran": False, "rollouts": 0, "wall_s": res.wall_s,
                    "compile_s": res.compile_s, "note": res.history[0]["note"]}
        if res is None or res.theta is None:
            return {"tuner": name, "ran": True, "feasible": False,
                    "rollouts": 0 if res is None else res.rollouts,
                    "wall_s": 0.0 if res is None else res.wall_s,
                    "note": "no feasible candidate found"}
        gains = decode(res.theta, gains_base, param)
        held_b = scorer(res.theta, (name, "final"))
        return {
            "tuner": name, "ran": True, "rollouts": res.rollouts, "seconds": res.seconds,
            "compile_s": res.compile_s, "wall_s": res.wall_s,
            "train": breakdown_to_dict(res.train), "heldout": breakdown_to_dict(held_b),
            "feasible_train": is_feasible(res.train, obj_cfg),
            "feasible_heldout": is_feasible(held_b, obj_cfg),
            "max_stable_dt": max_stable_dt(gains, obj_cfg.eps),
            "gains": gains_to_dict(gains),
        }

    with compiling("the objective, on the starting gains"):
        paper_train = evaluate_theta(theta0, fixed_train, heldout._args[0], nominal, None,
                                     param=param, cfg=obj_cfg)
    ratio = t["ise_max_ratio"]
    if ratio:
        # tracking no worse than the start's: mean training ISE <= ratio x the start's
        ratio = _num(ratio, "tune.ise_max_ratio")
        obj_cfg = dataclasses.replace(obj_cfg, ise_max=ratio * float(paper_train.ise))
        heldout = HeldOut(heldout_set, base, param, obj_cfg, model=nominal)
    from ftdo_jax.tune.optimise import TunerResult

    paper_res = TunerResult("paper", theta0, paper_train, 0, 0.0, [], [])
    results = {"paper": describe("paper", paper_res)}
    paper_cost = results["paper"]["heldout"]["cost"]
    curves, histories = {}, {}

    def curve_dicts(res, offset=(0, 0.0)):
        return [[offset[0] + r, c, offset[1] + s] for r, s, c in res.curve]

    # gradient tuner, once per (m, n) pair (the budget split between the pairs)
    pairs = mn_pairs(t["mn_pairs"], base)
    bases = [validate_gains(dataclasses.replace(base, m=m, n=n), nominal.n_joints)
             for m, n in pairs]
    split = Budget(None if budget.rollouts is None else budget.rollouts // len(pairs),
                   None if budget.seconds is None else budget.seconds / len(pairs))
    pair_steps = None if cap is None else max(1, cap // len(pairs))
    curve = [[0, paper_cost, 0.0]]
    hist, runs, offset, secs, wall, comp = [], [], 0, 0.0, 0.0, 0.0
    for (m, n), base_mn in zip(pairs, bases, strict=True):
        held_mn = heldout if (m, n) == (base.m, base.n) else HeldOut(
            heldout_set, base_mn, param, obj_cfg, model=nominal)
        label = "gradient" if len(pairs) == 1 else f"gradient m/n={m}/{n}"
        bar = _tqdm(show, total=pair_steps, desc=label)
        note = CompileNotice("the tuner's update step").start()

        def grad_progress(step, value, gnorm, bar=bar, note=note):
            note.stop()
            bar.set_postfix(cost=f"{value:.5g}", grad=f"{gnorm:.3g}")
            bar.update(1)

        kw = dict(heldout=held_mn, progress=grad_progress, batch_size=B, step_cap=pair_steps,
                  **common)
        try:
            if kind == "search":
                res = run_gradient_search(
                    theta0, base_mn, param, obj_cfg, opt_cfg, batch_fn, split, n_scales=K,
                    scale_range=_num(t["search_range"], "tune.search_range"),
                    eval_every=max(1, eval_every // ((K + 1) * B)), **kw)
            else:
                res = run_gradient_batch(
                    theta0, base_mn, param, obj_cfg, opt_cfg, batch_fn, split,
                    lrs=lr_spread(opt_cfg.learning_rate, R, _num(t["member_lr_spread"],
                                                                 "tune.member_lr_spread")),
                    eval_every=max(1, eval_every // (R * B)), **kw)
        except NonFiniteGradient as exc:
            bar.close()
            _write_json(out / "history.json", {"gradient": hist + exc.history})
            print(f"ftdo: {exc} (m/n = {m}/{n})", file=sys.stderr)
            return 1
        bar.close()
        note.stop()
        hist += [{**h, "m": m, "n": n} for h in res.history]
        curve += curve_dicts(res, (offset, secs))
        offset += res.rollouts
        secs += res.seconds
        wall += res.wall_s
        comp += res.compile_s
        runs.append((res, base_mn, held_mn))
    ran = [r for r in runs if r[0].ran]
    feasible = [r for r in ran if r[0].theta is not None]
    histories["gradient"] = hist
    if feasible:
        res, base_mn, held_mn = min(feasible, key=lambda r: float(r[0].train.objective))
        results["gradient"] = describe("gradient", res._replace(
            rollouts=offset, seconds=secs, wall_s=wall, compile_s=comp), base_mn, held_mn)
    elif ran:
        results["gradient"] = describe("gradient", None)
    else:
        results["gradient"] = describe("gradient", runs[0][0])
    if ran:
        curves["gradient"] = curve
    grad_rollouts = offset

    if base_budget is None:
        base_budget = Budget(max(grad_rollouts, 1), None)  # the gradient tuner's rollouts
    for name in t["baselines"]:
        bar = _tqdm(show, total=base_budget.rollouts, desc=name)
        note = CompileNotice(f"the {name} candidates' rollout").start()

        def base_progress(i, value, rollouts, bar=bar, note=note):
            note.stop()
            bar.set_postfix(best=f"{value:.5g}")
            bar.update(rollouts - bar.n)

        kw = dict(heldout=heldout, progress=base_progress, seed=seed, **common)
        if name == "cma":
            r = run_cma(theta0, base, param, obj_cfg, batch_fn, base_budget, B,
                        sigma0=_num(t["cma_sigma0"], "tune.cma_sigma0"),
                        popsize=_int(t["cma_popsize"], "tune.cma_popsize", lo=2), **kw)
        else:
            r = run_random(theta0, base, param, obj_cfg, batch_fn, base_budget, B,
                           spread=_num(t["random_spread"], "tune.random_spread"),
                           round_size=_int(t["random_round"], "tune.random_round"), **kw)
        bar.close()
        note.stop()
        histories[name] = r.history
        results[name] = describe(name, r)
        if r.ran:
            curves[name] = [[0, paper_cost, 0.0]] + curve_dicts(r)

    for name, r in results.items():
        if name != "paper" and "gains" in r:
            _write_json(out / f"gains_{name}.json", {"tuner": name, "gains": r["gains"]})
    if "gains" in results["gradient"]:
        _write_json(out / "gains.json", {"tuner": "gradient", "gains": results["gradient"]["gains"]})
    settings = {"tune": {k: (list(v) if isinstance(v, tuple) else v) for k, v in t.items()},
                "budget": {"rollouts": budget.rollouts, "seconds": budget.seconds,
                           "gradient_steps": cap},
                "objective": dataclasses.asdict(obj_cfg), "scenarios": scen_cfg.to_dict(),
                "dtype": args.dtype, "devices": [str(d) for d in jax.devices()]}
    plot_curves(curves, out / "tuning.png", results)
    md = [markdown_table(results)]

    validation = None
    if n_val and "gains" in results["gradient"]:
        from ftdo_jax.tune.validate import criteria, result_table, validate

        tuned = gains_from_dict(results["gradient"]["gains"], base)
        print(f"validating on {n_val} scenarios x {val_t:g} s, seed {val_seed} ...",
              file=sys.stderr)
        with compiling("the validation study"):
            summ = validate({"paper": base, "tuned (gradient)": tuned}, scen_cfg, nominal,
                            n=n_val, seed=val_seed, t_final=val_t, dt=obj_cfg.dt,
                            eps=obj_cfg.eps, tol=obj_cfg.tol, dtype=dtype)
        paper_t5 = float(results["paper"]["heldout"]["T5"])
        crit = criteria(summ["paper"], summ["tuned (gradient)"], t5_max=paper_t5)
        validation = {"n": n_val, "seed": val_seed, "t_final": val_t, "summaries": summ,
                      "criteria": crit}
        md = [result_table(summ, crit, n=n_val, seed=val_seed, t_final=val_t), "",
              "Tuning (held-out set of the tuner, "
              f"{H} scenarios x {obj_cfg.t_final:g} s):", ""] + md
    _write_json(out / "history.json", histories)
    _write_json(out / "result.json", {"settings": settings, "results": results,
                                      "curves": curves,
                                      "curve_columns": ["rollouts", "heldout_cost", "seconds"],
                                      "validation": validation,
                                      "wall_total_s": time.perf_counter() - t_total})
    (out / "result.md").write_text("\n".join(md) + "\n")
    _print_table(results)
    if validation is not None:
        c = validation["criteria"]
        print(f"held-out study ({n_val} x {val_t:g} s, seed {val_seed}): ISE median "
              f"{100 * c['ise_median_change']:+.1f} %, peak |tau| q95 "
              f"{100 * c['peak_q95_change']:+.1f} % against the paper's gains: "
              + ("passed" if c["passed"] else "not passed: " + ", ".join(
                  k for k, v in c["checks"].items() if not v)))
    print(f"wrote {out}/gains.json, result.json, result.md, history.json, tuning.png, "
          f"scenarios.toml ({time.perf_counter() - t_total:.0f} s)")
    fresh_seed = val_seed + 1
    if "gains" in results["gradient"]:
        print("validate on a fresh seed:\n"
              f"  ftdo montecarlo --config {out}/scenarios.toml --n 512 --t-final 5 "
              f"--seed {fresh_seed} --gains {out}/gains.json --out {out}/mc_tuned\n"
              f"  ftdo montecarlo --config {out}/scenarios.toml --n 512 --t-final 5 "
              f"--seed {fresh_seed} --out {out}/mc_paper")
    return 0


def _write_json(path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, default=float) + "\n")


def _diverged(r: dict) -> int:
    """How many held-out scenarios of a tuner's result have a non-finite cost (a
    diverged rollout; 0 for none)."""
    return int(r["heldout"].get("n_bad", 0) or 0)


def _heldout_cells(r: dict) -> tuple[str, str]:
    """The held-out cost and peak of a result as printed: the numbers, or where
    rollouts diverged (both are then undefined) how many."""
    n = _diverged(r)
    if n:
        return f"diverged ({n})", "-"
    h = r["heldout"]
    return f"{h['cost']:.5g}", f"{h['peak']:.4g}"


def _print_table(results: dict) -> None:
    print(f"{'tuner':<10}{'train cost':>12}{'held-out':>14}{'peak tau':>10}{'T5':>8}"
          f"{'rollouts':>10}{'tuning s':>10}{'compile s':>10}")
    for name, r in results.items():
        if "heldout" not in r:
            print(f"{name:<10} {r.get('note', '')}")
            continue
        cost, peak = _heldout_cells(r)
        print(f"{name:<10}{r['train']['cost']:>12.5g}{cost:>14}{peak:>10}{r['heldout']['T5']:>8.4g}"
              f"{r['rollouts']:>10d}{r.get('seconds', 0.0):>10.1f}{r.get('compile_s', 0.0):>10.1f}")
    for name, r in results.items():
        if "heldout" in r and _diverged(r):
            print(f"{name}: its gains give a non-finite cost (a diverged rollout) on "
                  f"{_diverged(r)} held-out scenario(s): held-out cost and peak undefined "
                  "(result.json: feasible_heldout false)", file=sys.stderr)


def markdown_table(results: dict) -> str:
    """The comparison as a Markdown table (what docs/tuning.md shows); a result
    whose held-out rollouts diverged shows how many instead of a cost and peak."""
    lines = ["| gains | training cost | held-out cost | held-out peak \\|τ\\| [N m] | T5 bound [s] "
             "| RK4 ρ·dt/2.785 | rollouts | tuning [s] | compile [s] |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, r in results.items():
        if "heldout" not in r:
            lines.append(f"| {name} | {r.get('note', '')} | | | | | {r['rollouts']} | | |")
            continue
        h = r["heldout"]
        n = _diverged(r)
        cost, peak = ((f"diverged on {n} scenario{'s' * (n > 1)}", "–") if n
                      else (f"{h['cost']:.5f}", f"{h['peak']:.1f}"))
        lines.append(f"| {name} | {r['train']['cost']:.5f} | {cost} | {peak} | "
                     f"{h['T5']:.3f} | {h['rate_dt']:.3f} | {r['rollouts']} | "
                     f"{r.get('seconds', 0.0):.0f} | {r.get('compile_s', 0.0):.0f} |")
    return "\n".join(lines)


def plot_curves(curves: dict, path, results: dict | None = None) -> str:
    """Held-out cost of each tuner's incumbent against training rollouts and, where the
    points carry it, against tuning seconds (compilation excluded).

    ``curves[name]`` is a list of (rollouts, held-out cost[, seconds]). Tuners that
    did not run have no curve.
    """
    from ftdo_jax.plotting import _plt

    plt = _plt()
    timed = any(len(p) > 2 for pts in curves.values() for p in pts)
    fig, axes = plt.subplots(1, 2 if timed else 1, figsize=(11 if timed else 7, 4.2),
                             sharey=True, squeeze=False)
    axes = axes[0]
    panels = [(axes[0], 0, "training rollouts used")]
    if timed:
        panels.append((axes[1], 2, "tuning seconds (compilation excluded)"))
    for ax, col, xlabel in panels:
        for name, pts in curves.items():
            pts = [p for p in pts if len(p) > col]
            if not pts:
                continue
            ax.step([p[col] for p in pts], [p[1] for p in pts], where="post",
                    marker="o", ms=3, label=name)
        if results and "heldout" in results.get("paper", {}):
            ax.axhline(results["paper"]["heldout"]["cost"], color="k", ls="--", lw=1,
                       label="paper's gains")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out cost (per scenario)")
    axes[0].legend()
    fig.suptitle("gain tuning: held-out cost of each tuner's incumbent")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    skipped = [r["tuner"] for r in (results or {}).values() if r.get("ran") is False]
    for name in skipped:
        print(f"{name}: {results[name]['note']}; left out of {Path(path).name}")
    return str(path)


if __name__ == "__main__":  # pragma: no cover
    from ftdo_jax.cli import main

    sys.exit(main(["tune", *sys.argv[1:]]))
