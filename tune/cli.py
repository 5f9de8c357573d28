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
        "baselines": ["cma", "random"],
        "tune_exponents": False,
        "alpha1_range": [0.1, 0.95],
        "beta1_range": [1.05, 3.0],
        "learning_rate": 0.15,
        "schedule": "cosine",
        "warmup_steps": 5,
        "final_lr_fraction": 0.1,
        "clip_norm": 1.0,
        "eval_every_rollouts": 80,
        "cma_sigma0": 0.3,
        "cma_popsize": 8,
        "random_spread": 1.0,
        "random_round": 10,
        "mn_pairs": [],
    },
    "objective": {
        "t_final": 3.0,
        "dt": 1e-3,
        "eps": 1e-4,
        "lambda_tau": 1e-4,
        "lambda_chattering": 1e-4,
        "T_target": 2.0,
        "tau_max": 200.0,
        "stability_margin": 0.9,
        "penalty_weight": 1.0,
        "penalty_sharpness": 100.0,
        "peak_temperature": 0.25,
        "checkpoint_chunk": "auto",
        "controller": "bfttc_ftdo",
    },
    "scenarios": {
        "families": ["sinusoid", "model_error", "initial_state"],
        "model_error_percent": 20.0,
        "q0_low": [0.0, 0.0],
        "q0_high": [0.4, 0.4],
        "dq0_low": [-0.1, -0.1],
        "dq0_high": [0.1, 0.1],
    },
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
    if args.steps is not None:
        steps = _int(args.steps, "steps")
    elif budget is not None:
        steps = budget // b  # the gradient tuner spends the budget too
    else:
        steps = _int(t["steps"], "tune.steps")
    if budget is None:
        budget = steps * b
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
        validate.boolean(f"tune.{k}", t[k])
    for k in ("alpha1_range", "beta1_range"):
        validate.numbers(f"tune.{k}", t[k], shapes=[(2,)], what="a pair [low, high] of finite numbers")
    validate.integer("tune.seed", t["seed"], lo=0, hi=validate.MAX_SEED)
    for k in ("train_size", "heldout_size", "eval_every_rollouts", "random_round"):
        validate.integer(f"tune.{k}", t[k], lo=1)
    validate.integer("tune.cma_popsize", t["cma_popsize"], lo=2)
    validate.integer("tune.warmup_steps", t["warmup_steps"], lo=0)
    for k in ("learning_rate", "cma_sigma0", "random_spread", "clip_norm", "final_lr_fraction"):
        validate.number(f"tune.{k}", t[k], lo=0, lo_open=True)
    validate.string("tune.schedule", t["schedule"], ("cosine", "constant"))
    n_steps = validate.steps(o["t_final"], o["dt"], t_name="objective.t_final",
                             dt_name="objective.dt")
    eps = validate.number("objective.eps", o["eps"], lo=0, lo_open=True)
    nominal = arm_from_spec("two_link", cfg.get("arm"))
    nj = nominal.n_joints
    base = Gains().for_joints(nj) if nj != 2 else Gains()
    base = validate_gains(gains_from_dict(cfg["gains"], base) if "gains" in cfg else base, nj)
    validate.stable_dt(base, float(o["dt"]), eps, name="objective.dt")
    for pair in mn_pairs(t["mn_pairs"], base):
        validate_gains(dataclasses.replace(base, m=pair[0], n=pair[1]), nj)
    budget = t.get("budget") or t["steps"] * t["train_size"]
    work = (t["steps"] * t["train_size"] + budget * len(t.get("baselines") or ())) * n_steps
    if work > validate.MAX_SAMPLE_STEPS:
        raise ConfigError("steps", t["steps"], f"{work:.3g} sample-steps of training; allowed: at "
                          f"most {validate.MAX_SAMPLE_STEPS:.0e}")
    validate.scenario_config(ScenarioConfig.from_dict(cfg["scenarios"]), nj)
    k = o.get("checkpoint_chunk", "auto")
    kept = (n_steps if k == 0 else 2 * int(math.sqrt(n_steps)) + 1 if k == "auto"
            else n_steps // max(int(k), 1) + int(k)) if not isinstance(k, bool) else n_steps
    batch = max(t["train_size"], t["heldout_size"], t["cma_popsize"] * t["train_size"])
    validate.check_memory("tune.train_size", t["train_size"], 4.0 * batch * kept * 40 * nj * 8,
                          f"the gradient through {batch} rollouts of {n_steps} steps")


def _tqdm(enabled, **kw):
    from tqdm import tqdm

    return tqdm(disable=not enabled, file=sys.stderr, dynamic_ncols=True, **kw)


def run(args) -> int:
    import jax
    import numpy as np
    from ftdo_jax.tune.baselines import run_cma, run_random
    from ftdo_jax.tune.objective import ObjectiveConfig, is_feasible
    from ftdo_jax.tune.optimise import (
        HeldOut,
        NonFiniteGradient,
        OptimiserConfig,
        breakdown_to_dict,
        run_gradient,
    )
    from ftdo_jax.tune.params import decode, encode, make_parametrisation

    from ftdo_jax.config import arm_from_spec
    from ftdo_jax.gains import Gains, gains_from_dict, gains_to_dict, validate_gains
    from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios
    from ftdo_jax.simulate import max_stable_dt

    cfg = _settings(args)
    t = cfg["tune"]
    obj_cfg = ObjectiveConfig.from_dict(cfg["objective"])
    scen_cfg = ScenarioConfig.from_dict(cfg["scenarios"])
    opt_cfg = OptimiserConfig(
        steps=t["steps"], learning_rate=_num(t["learning_rate"], "tune.learning_rate"),
        schedule=t["schedule"], warmup_steps=t["warmup_steps"],
        final_lr_fraction=t["final_lr_fraction"], clip_norm=t["clip_norm"])
    param = make_parametrisation(bool(t["tune_exponents"]), t["alpha1_range"], t["beta1_range"])
    nominal = arm_from_spec("two_link", cfg.get("arm"))
    base = gains_from_dict(cfg["gains"]) if "gains" in cfg else Gains()
    base = validate_gains(base.for_joints(nominal.n_joints), nominal.n_joints)
    theta0 = encode(base, param)
    B, H = _int(t["train_size"], "tune.train_size"), _int(t["heldout_size"], "tune.heldout_size")
    budget, seed = t["budget"], _int(t["seed"], "tune.seed", lo=0)
    fresh = bool(t["fresh_batches"])
    eval_every = _int(t["eval_every_rollouts"], "tune.eval_every_rollouts")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dtype = np.float64 if args.dtype == "float64" else np.float32

    key = jax.random.PRNGKey(seed)
    train_key, held_key = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
    fixed_train = draw_scenarios(train_key, B, scen_cfg, nominal, dtype=dtype)
    heldout_set = draw_scenarios(held_key, H, scen_cfg, nominal, dtype=dtype)

    def batch_fn(i):
        if not fresh or i == 0:
            return fixed_train
        return draw_scenarios(train_key, B, scen_cfg, nominal, start=i * B, dtype=dtype)

    common = dict(model=nominal, reference=None, select="latest" if fresh else "best")
    heldout = HeldOut(heldout_set, base, param, obj_cfg, model=nominal)
    show = not args.no_progress
    t_total = time.perf_counter()

    def describe(name, theta, rollouts, wall, train_b, gains_base=base, scorer=heldout):
        if theta is None:
            return {"tuner": name, "feasible": False, "rollouts": rollouts, "wall_s": wall,
                    "note": "no feasible candidate found"}
        gains = decode(theta, gains_base, param)
        held_b = scorer(theta, (name, "final"))
        return {
            "tuner": name, "rollouts": rollouts, "wall_s": wall,
            "train": breakdown_to_dict(train_b), "heldout": breakdown_to_dict(held_b),
            "feasible_train": is_feasible(train_b, obj_cfg),
            "feasible_heldout": is_feasible(held_b, obj_cfg),
            "max_stable_dt": max_stable_dt(gains, obj_cfg.eps),
            "gains": gains_to_dict(gains),
        }

    # the paper's (starting) gains
    from ftdo_jax.tune.optimise import evaluate_theta

    with compiling("the objective, on the starting gains"):
        paper_train = evaluate_theta(theta0, fixed_train, heldout._args[0], nominal, None,
                                     param=param, cfg=obj_cfg)
        results = {"paper": describe("paper", theta0, 0, 0.0, paper_train)}
    curves = {}
    histories = {}

    # gradient tuner, once per (m, n) pair (the steps split between the pairs)
    pairs = mn_pairs(t["mn_pairs"], base)
    bases = [validate_gains(dataclasses.replace(base, m=m, n=n), nominal.n_joints)
             for m, n in pairs]
    pair_cfg = dataclasses.replace(opt_cfg, steps=max(1, opt_cfg.steps // len(pairs)))
    curve, hist, runs, offset, wall = [(0, results["paper"]["heldout"]["cost"])], [], [], 0, 0.0
    for (m, n), base_mn in zip(pairs, bases, strict=True):
        held_mn = heldout if (m, n) == (base.m, base.n) else HeldOut(
            heldout_set, base_mn, param, obj_cfg, model=nominal)
        label = "gradient" if len(pairs) == 1 else f"gradient m/n={m}/{n}"
        bar = _tqdm(show, total=pair_cfg.steps, desc=label)
        note = CompileNotice("the tuner's update step").start()

        def grad_progress(step, value, gnorm, bar=bar, note=note):
            note.stop()
            bar.set_postfix(cost=f"{value:.5g}", grad=f"{gnorm:.3g}")
            bar.update(1)

        try:
            res = run_gradient(theta0, base_mn, param, obj_cfg, pair_cfg, batch_fn,
                               heldout=held_mn, eval_every=max(1, eval_every // B),
                               progress=grad_progress, batch_size=B, **common)
        except NonFiniteGradient as exc:
            bar.close()
            _write_json(out / "history.json", {"gradient": hist + exc.history})
            print(f"ftdo: {exc} (m/n = {m}/{n})", file=sys.stderr)
            return 1
        bar.close()
        note.stop()
        hist += [{**h, "m": m, "n": n} for h in res.history]
        curve += [(offset + r, c) for r, c in res.curve]
        offset += res.rollouts
        wall += res.wall_s
        runs.append((res, base_mn, held_mn))
    feasible = [r for r in runs if r[0].theta is not None]
    histories["gradient"] = hist
    curves["gradient"] = curve
    if feasible:
        res, base_mn, held_mn = min(feasible, key=lambda r: float(r[0].train.objective))
        results["gradient"] = describe("gradient", res.theta, offset, wall, res.train,
                                       base_mn, held_mn)
    else:
        results["gradient"] = describe("gradient", None, offset, wall, None)

    for name in t["baselines"]:
        bar = _tqdm(show, total=budget, desc=name)
        note = CompileNotice(f"the {name} candidates' rollout").start()

        def base_progress(i, value, rollouts, bar=bar, note=note):
            note.stop()
            bar.set_postfix(best=f"{value:.5g}")
            bar.update(rollouts - bar.n)

        kw = dict(heldout=heldout, progress=base_progress, seed=seed, **common)
        if name == "cma":
            r = run_cma(theta0, base, param, obj_cfg, batch_fn, budget, B,
                        sigma0=_num(t["cma_sigma0"], "tune.cma_sigma0"),
                        popsize=_int(t["cma_popsize"], "tune.cma_popsize", lo=2), **kw)
        else:
            r = run_random(theta0, base, param, obj_cfg, batch_fn, budget, B,
                           spread=_num(t["random_spread"], "tune.random_spread"),
                           round_size=_int(t["random_round"], "tune.random_round"), **kw)
        bar.close()
        note.stop()
        histories[name] = r.history
        curves[name] = [(0, results["paper"]["heldout"]["cost"])] + r.curve
        results[name] = describe(name, r.theta, r.rollouts, r.wall_s, r.train)

    for name, r in results.items():
        if name != "paper" and "gains" in r:
            _write_json(out / f"gains_{name}.json", {"tuner": name, "gains": r["gains"]})
    if "gains" in results["gradient"]:
        _write_json(out / "gains.json", {"tuner": "gradient", "gains": results["gradient"]["gains"]})
    settings = {"tune": {k: (list(v) if isinstance(v, tuple) else v) for k, v in t.items()},
                "objective": dict(cfg["objective"]), "scenarios": scen_cfg.to_dict(),
                "dtype": args.dtype, "devices": [str(d) for d in jax.devices()]}
    _write_json(out / "history.json", histories)
    _write_json(out / "result.json", {"settings": settings, "results": results,
                                      "curves": curves,
                                      "wall_total_s": time.perf_counter() - t_total})
    plot_curves(curves, out / "tuning.png", results)
    (out / "result.md").write_text(markdown_table(results) + "\n")
    _print_table(results)
    print(f"wrote {out}/gains.json, result.json, result.md, history.json, tuning.png "
          f"({time.perf_counter() - t_total:.0f} s)")
    return 0


def _write_json(path, obj) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, default=float) + "\n")


def _print_table(results: dict) -> None:
    print(f"{'tuner':<10}{'train cost':>12}{'held-out':>12}{'peak tau':>10}{'T5':>8}"
          f"{'rollouts':>10}{'wall s':>9}")
    for name, r in results.items():
        if "heldout" not in r:
            print(f"{name:<10} {r.get('note', '')}")
            continue
        print(f"{name:<10}{r['train']['cost']:>12.5g}{r['heldout']['cost']:>12.5g}"
              f"{r['heldout']['peak']:>10.4g}{r['heldout']['T5']:>8.4g}"
              f"{r['rollouts']:>10d}{r['wall_s']:>9.1f}")


def markdown_table(results: dict) -> str:
    """The comparison as a Markdown table (what docs/tuning.md shows)."""
    lines = ["| gains | training cost | held-out cost | held-out peak |τ| [N m] | T5 bound [s] "
             "| RK4 ρ·dt/2.785 | rollouts | wall [s] |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, r in results.items():
        if "heldout" not in r:
            lines.append(f"| {name} | {r.get('note', '')} | | | | | {r['rollouts']} | "
                         f"{r['wall_s']:.0f} |")
            continue
        h = r["heldout"]
        lines.append(f"| {name} | {r['train']['cost']:.5f} | {h['cost']:.5f} | {h['peak']:.1f} | "
                     f"{h['T5']:.3f} | {h['rate_dt']:.3f} | {r['rollouts']} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def plot_curves(curves: dict, path, results: dict | None = None) -> str:
    """Held-out cost of each tuner's incumbent against training rollouts used."""
    from ftdo_jax.plotting import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, pts in curves.items():
        if not pts:
            continue
        x, y = zip(*pts, strict=True)
        ax.step(x, y, where="post", marker="o", ms=3, label=name)
    if results and "heldout" in results.get("paper", {}):
        ax.axhline(results["paper"]["heldout"]["cost"], color="k", ls="--", lw=1,
                   label="paper's gains")
    ax.set_xlabel("training rollouts used")
    ax.set_ylabel("held-out cost (mean per scenario)")
    ax.set_title("gain tuning at equal rollout budget")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


if __name__ == "__main__":  # pragma: no cover
    from ftdo_jax.cli import main

    sys.exit(main(["tune", *sys.argv[1:]]))
