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
import tomllib
from pathlib import Path
from typing import Any, Callable

from ftdo_jax.tune.reporting import progress_bar, write_json

from ftdo_jax.errors import ConfigError
from ftdo_jax.progress import CompileNotice, compiling


def default_config_file():
    """The packaged ``default.toml`` (package data of ``ftdo_jax.tune``), found
    through ``importlib.resources``, so it works from an installed wheel."""
    from importlib.resources import files

    return files("ftdo_jax.tune") / "default.toml"


#: The default configuration: the packaged ``default.toml``
#: (:func:`default_config_file`), the one source of the defaults; the library's
#: ``ObjectiveConfig`` reads its ``[objective]`` table too, and ``[scenarios]``
#: is empty (ScenarioConfig's defaults, the same as ftdo montecarlo's).
DEFAULTS: dict = tomllib.loads(default_config_file().read_text())

BASELINES = ("cma", "random")


#: The config tables this command adds (``load_toml``'s ``tables``).
CONFIG_TABLES = {"tune": tuple(DEFAULTS["tune"]) + ("budget",),
                 "objective": tuple(DEFAULTS["objective"])}


def load_config(path=None, tables=None) -> dict:
    """DEFAULTS, updated table by table from ``path`` (validated by ``load_toml``
    with :data:`CONFIG_TABLES` and the other commands' ``tables``); with no
    ``path``, from :func:`default_config_file`."""
    from ftdo_jax.config import load_toml

    cfg = copy.deepcopy(DEFAULTS)
    if not path and default_config_file().is_file():
        path = str(default_config_file())
    if path:
        data = load_toml(path, {**CONFIG_TABLES, **(tables or {})})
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
    p = sub.add_parser(
        "tune", parents=[common],
        help="tune the gains through the simulator (Adam), against CMA-ES and random search",
        description="Tune k0, k1, alpha, beta, kappa1..4 (optionally alpha1, beta1) by gradient "
                    "descent through batched closed-loop rollouts, under T5 <= T_target and "
                    "peak |tau| <= tau_max; compare with CMA-ES and random search at an equal "
                    "budget of rollouts, scored on held-out scenarios.")
    from ftdo_jax.commands import add_control_options

    p.add_argument("--config", metavar="FILE.toml", help="settings ([tune], [objective], "
                   "[control] = the sampled controller, [scenarios], [gains] = starting gains, "
                   f"[arm] = nominal arm); default: {default_config_file()}")
    d = DEFAULTS["tune"]
    p.add_argument("--steps", type=int, help=f"gradient steps (default {d['steps']}; or "
                   "--budget / batch)")
    p.add_argument("--budget", type=int, metavar="ROLLOUTS",
                   help="training rollouts per tuner (default steps x train_size)")
    p.add_argument("--baseline", metavar="LIST", help="comma list of baselines: cma,random "
                   f"(default {','.join(d['baselines']) or 'none'}; 'none' for none)")
    p.add_argument("--budget-seconds", type=float, metavar="S",
                   help="tuning seconds per tuner, compilation excluded (default: [tune] "
                        f"budget_seconds = {d['budget_seconds']:g} unless --steps or --budget "
                        "is given)")
    p.add_argument("--pareto", type=int, metavar="K",
                   help="tune K weightings of tracking against torque (lambda_tau log-spaced) "
                        "in one vmapped program; writes pareto.json and pareto.png (default: "
                        f"[tune] pareto = {d['pareto']}, none)")
    p.add_argument("--validate-n", type=int, metavar="N",
                   help=f"scenarios of the held-out study in result.md (default "
                        f"{d['validate_n']}; 0: none)")
    p.add_argument("--arm", help="the nominal arm, replacing the config's [arm]: two_link "
                   "(default), planar:N, ur5, panda (pip install 'ftdo-jax[robots]'), "
                   "FILE.urdf, FILE.xml (MJCF) or FILE.toml (its [arm] table)")
    p.add_argument("--seed", type=int, help="seed of the scenarios and the baselines "
                   f"(default {d['seed']})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--out", metavar="DIR", help="output directory (required unless --resume)")
    p.add_argument("--resume", metavar="DIR", help="continue the interrupted run in DIR from "
                   "its checkpoint (its settings are read from DIR/checkpoint)")
    add_control_options(p)
    p.set_defaults(func=run, parser_defaults={a.dest: a.default for a in p._actions})


def _settings(args) -> dict:
    from ftdo_jax.commands import CONTROL_FLAGS, tables

    cfg = load_config(args.config, tables(args))
    for flag, key in CONTROL_FLAGS.items():  # the options override [control]
        v = getattr(args, flag, None)
        if v is not None:
            cfg.setdefault("control", {})[key] = v
    arm = getattr(args, "arm", None)
    if arm is not None:  # the option replaces [arm]
        from ftdo_jax.commands import load_toml_arm

        cfg["arm"] = (load_toml_arm(arm, tables(args)) if isinstance(arm, str)
                      and arm.endswith(".toml") else {"kind": arm})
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


def control_config(cfg: dict):
    """The :class:`~ftdo_jax.sampled.ControlConfig` of ``cfg["control"]`` (the
    ``[control]`` table, with the options merged in), checked against the
    objective's ``dt``; None for the continuous loop (no table, or no period)."""
    from ftdo_jax.commands import resolve_control

    return resolve_control(None, cfg.get("control"), float(cfg["objective"]["dt"]))


def check_settings(cfg: dict) -> None:
    """Types, ranges, RK4 stability and memory of a tuning run, before anything runs.

    Flags must be booleans (``tune_exponents = "yes"`` is refused), ranges
    pairs of finite numbers, the objective's horizon a whole number of steps,
    its step within RK4's stability limit for the starting gains (as
    ``ftdo simulate`` checks it; a sampled controller's stability at its period
    is the objective's constraint instead), the ``[control]`` table, the
    starting gains one value per joint of the nominal arm, and the gradient's
    estimated memory within the limit.
    """
    from ftdo_jax import validate
    from ftdo_jax.config import arm_from_spec
    from ftdo_jax.gains import Gains, gains_from_dict, validate_gains
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.stability import check_stable_dt

    t, o = cfg["tune"], cfg["objective"]
    for k in ("fresh_batches", "tune_exponents", "train_noise", "validate_noise"):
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
    for k in ("learning_rate", "cma_sigma0", "random_spread", "clip_norm", "final_lr_fraction"):
        if t.get(k) is not None:
            validate.number(f"tune.{k}", t[k], lo=0, lo_open=True)
    if t.get("budget_seconds") is not None:  # 0: off (default.toml)
        validate.number("tune.budget_seconds", t["budget_seconds"], lo=0)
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
    if control_config(cfg) is None:
        check_stable_dt(base, float(o["dt"]), eps, name="objective.dt")
    for pair in mn_pairs(t.get("mn_pairs", []), base):
        validate_gains(dataclasses.replace(base, m=pair[0], n=pair[1]), nj)
    b = int(t.get("train_size", 1))
    steps = int(t.get("steps") or 0)
    budget = t.get("budget") or steps * b
    work = (steps * b + budget * len(t.get("baselines") or ())) * n_steps
    if work > validate.MAX_SAMPLE_STEPS:
        raise ConfigError("steps", steps, f"{work:.3g} sample-steps of training; allowed: at "
                          f"most {validate.MAX_SAMPLE_STEPS:.0e}")
    ScenarioConfig.from_dict(cfg["scenarios"]).checked(nj)
    kept = n_steps if k == 0 else 2 * int(math.sqrt(n_steps)) + 1 if k == "auto" \
        else n_steps // k + k
    batch = max(b, int(t.get("heldout_size", 1)), int(t.get("cma_popsize", 1)) * b)
    validate.check_memory("tune.train_size", b, 4.0 * batch * kept * 40 * nj * 8,
                          f"the gradient through {batch} rollouts of {n_steps} steps")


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


def scenarios_toml(scen_cfg, control=None) -> str:
    """``[scenarios]`` of ``scen_cfg`` as TOML (every key, so the file is the whole
    distribution: ``ftdo montecarlo --config scenarios.toml`` draws from it), and
    the ``[control]`` table of a sampled ``control`` (the loop it was tuned in)."""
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
    if control is not None:
        lines += ["", "# The sampled controller the gains were tuned under (docs/sampled.md).",
                  "[control]"]
        lines += [f"{k} = {fmt(v)}" for k, v in control.to_dict().items() if v is not None]
    return "\n".join(lines) + "\n"


@dataclasses.dataclass(frozen=True)
class Settings:
    """Every setting of one ``ftdo tune`` run, checked, before anything is built.

    Attributes:
      cfg: the configuration (DEFAULTS updated by ``--config``); ``cfg["tune"]``
        with ``steps``, ``budget`` and ``baselines`` as resolved with the flags.
      obj_cfg, scen_cfg, opt_cfg: the objective's, the scenarios' and the
        gradient optimiser's settings.
      budget, cap, base_budget: as :func:`_budget` resolves them.
      validate_n, validate_seed, validate_t_final: the held-out study.
    """

    cfg: dict
    obj_cfg: Any
    scen_cfg: Any
    opt_cfg: Any
    budget: Any
    cap: int | None
    base_budget: Any
    train_size: int
    heldout_size: int
    seed: int
    fresh: bool
    eval_every: int
    gradient: str
    search_scales: int
    members: int
    pareto: int
    validate_n: int
    validate_seed: int
    validate_t_final: float
    out: Path
    dtype_name: str
    show: bool

    @property
    def t(self) -> dict:
        return self.cfg["tune"]

    @property
    def train_scenarios(self):
        """The distribution the tuners train (and score their held-out set) on:
        ``[scenarios]``, with the sensor noise family added when ``[tune]
        train_noise`` is on."""
        from ftdo_jax.tune.validate import noise_scenarios

        noisy = noise_scenarios(self.scen_cfg) if self.t["train_noise"] else None
        return self.scen_cfg if noisy is None else noisy

    @property
    def dtype(self):
        import numpy as np

        return np.float64 if self.dtype_name == "float64" else np.float32


def objective_config(cfg: dict):
    """The :class:`~ftdo_jax.tune.objective.ObjectiveConfig` of a configuration:
    its ``[objective]`` table, with ``[tune] objective`` and ``cvar_level`` as
    ``risk`` and ``cvar_level``, and ``[control]`` as ``control``
    (:func:`control_config`)."""
    from ftdo_jax.tune.objective import ObjectiveConfig

    t = cfg["tune"]
    risk = t["objective"]
    if risk not in ("mean", "cvar"):
        raise ConfigError("tune.objective", risk, "allowed: mean, cvar")
    return ObjectiveConfig.from_dict({**cfg["objective"], "risk": risk,
                                      "cvar_level": t["cvar_level"],
                                      "control": control_config(cfg)})


def parse_settings(args) -> Settings:
    """The checked :class:`Settings` of ``args`` (raises ConfigError on bad input)."""
    from ftdo_jax.tune.optimise import OptimiserConfig

    from ftdo_jax.scenarios import ScenarioConfig

    cfg = _settings(args)
    t = cfg["tune"]
    obj_cfg = objective_config(cfg)
    scen_cfg = ScenarioConfig.from_dict(cfg["scenarios"])
    opt_cfg = OptimiserConfig(
        steps=t["steps"], learning_rate=_num(t["learning_rate"], "tune.learning_rate"),
        schedule=t["schedule"], warmup_steps=t["warmup_steps"],
        final_lr_fraction=t["final_lr_fraction"], clip_norm=t["clip_norm"],
        gradient_mode=t["gradient_mode"])
    budget, cap, base_budget = _budget(args, t)
    kind = t["gradient"]
    if kind not in ("search", "adam"):
        raise ConfigError("tune.gradient", kind, "allowed: search, adam")
    pareto = args.pareto if args.pareto is not None else t["pareto"]
    n_val = args.validate_n if args.validate_n is not None else t["validate_n"]
    return Settings(
        cfg=cfg, obj_cfg=obj_cfg, scen_cfg=scen_cfg, opt_cfg=opt_cfg, budget=budget, cap=cap,
        base_budget=base_budget, train_size=_int(t["train_size"], "tune.train_size"),
        heldout_size=_int(t["heldout_size"], "tune.heldout_size"),
        seed=_int(t["seed"], "tune.seed", lo=0), fresh=bool(t["fresh_batches"]),
        eval_every=_int(t["eval_every_rollouts"], "tune.eval_every_rollouts"), gradient=kind,
        search_scales=_int(t["search_scales"], "tune.search_scales"),
        members=_int(t["gradient_members"], "tune.gradient_members"),
        pareto=_int(pareto, "pareto", lo=0), validate_n=_int(n_val, "validate_n", lo=0),
        validate_seed=_int(t["validate_seed"], "tune.validate_seed", lo=0),
        validate_t_final=_num(t["validate_t_final"], "tune.validate_t_final"),
        out=Path(args.out), dtype_name=args.dtype, show=not args.no_progress)


@dataclasses.dataclass(frozen=True)
class Problem:
    """What every tuner of a run shares: the parametrisation, the starting gains,
    the nominal arm, the training and held-out scenarios.

    Attributes:
      param: the :class:`~ftdo_jax.tune.params.Parametrisation`.
      nominal: the controller's nominal arm.
      base: the starting gains; ``theta0`` their parameters.
      train: the fixed training batch; ``batch_fn(i)`` the batch of step i.
      heldout: the held-out scorer (:class:`~ftdo_jax.tune.optimise.HeldOut`).
      common: the tuners' shared keyword arguments (model, reference, select).
    """

    param: Any
    nominal: Any
    base: Any
    theta0: Any
    train: Any
    heldout_set: Any
    batch_fn: Callable
    heldout: Any
    common: dict


def build_problem(s: Settings) -> Problem:
    """The :class:`Problem` of ``s``; creates ``s.out`` and writes ``scenarios.toml``."""
    import jax
    from ftdo_jax.tune.optimise import HeldOut
    from ftdo_jax.tune.params import encode, make_parametrisation

    from ftdo_jax.config import arm_from_spec
    from ftdo_jax.gains import Gains, gains_from_dict, validate_gains
    from ftdo_jax.scenarios import draw_scenarios

    t, cfg = s.t, s.cfg
    param = make_parametrisation(bool(t["tune_exponents"]), t["alpha1_range"], t["beta1_range"])
    nominal = arm_from_spec("two_link", cfg.get("arm"))
    base = gains_from_dict(cfg["gains"]) if "gains" in cfg else Gains()
    base = validate_gains(base.for_joints(nominal.n_joints), nominal.n_joints)
    theta0 = encode(base, param)
    from ftdo_jax import outdir

    outdir.hold(s.out)  # one writer per folder, to the end of the run
    B, dtype, scen_cfg = s.train_size, s.dtype, s.train_scenarios
    key = jax.random.PRNGKey(s.seed)
    train_key, held_key = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
    fixed_train = draw_scenarios(train_key, B, scen_cfg, nominal, dtype=dtype)
    heldout_set = draw_scenarios(held_key, s.heldout_size, scen_cfg, nominal, dtype=dtype)
    (s.out / "scenarios.toml").write_text(scenarios_toml(s.scen_cfg, s.obj_cfg.control))

    def batch_fn(i):
        if not s.fresh or i == 0:
            return fixed_train
        return draw_scenarios(train_key, B, scen_cfg, nominal, start=i * B, dtype=dtype)

    return Problem(param, nominal, base, theta0, fixed_train, heldout_set, batch_fn,
                   HeldOut(heldout_set, base, param, s.obj_cfg, model=nominal),
                   dict(model=nominal, reference=None, select="latest" if s.fresh else "best"))


def run(args) -> int:
    """``ftdo tune``: settings, then the problem, the tuners, the held-out study and
    the output files.

    The output folder is locked for the run (:mod:`ftdo_jax.outdir`). SIGINT
    and SIGTERM stop the tuner at its next step: what it has is written,
    marked interrupted, and the command exits 130 (143). The tuners' state
    is checkpointed as they go; ``--resume DIR`` continues
    (:mod:`ftdo_jax.tune.checkpoint`).
    """
    from ftdo_jax.tune import checkpoint

    from ftdo_jax import interrupt

    if args.out is None and not getattr(args, "resume", None):
        raise ConfigError("--out", None, "required: the output folder (or --resume DIR)")
    args = checkpoint.resumed_args(args)
    s = parse_settings(args)
    p = build_problem(s)
    if not args.resume:
        checkpoint.save_args(s.out, args)
    with checkpoint.session(s.out, resume=bool(args.resume)), interrupt.deferred():
        return _tune(s, p)


def _tune(s: Settings, p: Problem) -> int:
    """The tuners, the held-out study and the output files of :func:`run`."""
    from ftdo_jax import interrupt

    t_total = time.perf_counter()
    if s.pareto:
        from ftdo_jax.tune.pareto import run_pareto_command

        return run_pareto_command(
            s.pareto, p.theta0, p.base, p.param, s.obj_cfg, s.opt_cfg, p.batch_fn, s.budget,
            s.cap, p.heldout, s.out, t=s.t, nominal=p.nominal, scen_cfg=s.scen_cfg,
            show=s.show, t_total=t_total)
    s, p, results = start_point(s, p)
    tuned = run_tuners(s, p, results)
    if tuned is None:
        return 1
    curves, histories = tuned
    stopped = interrupt.requested()  # SIGINT/SIGTERM: what the tuners have, no held-out study
    write_gains(s.out, results)
    plot_curves(curves, s.out / "tuning.png", results)
    validation, md = validate_tuned(dataclasses.replace(s, validate_n=0) if stopped else s, p,
                                    results)
    md = [control_line(s.obj_cfg.control), ""] + md
    write_results(s, results, curves, histories, validation, md, t_total)
    if stopped:
        from ftdo_jax.tune.checkpoint import report_interrupted

        return report_interrupted(s.out, "tune")
    print_summary(s, results, validation, t_total)
    return 0


def describe(name: str, res, s: Settings, p: Problem, gains_base=None, scorer=None) -> dict:
    """A tuner's entry of ``result.json``: its training and held-out breakdown,
    budget used and gains (or why it has none)."""
    from ftdo_jax.tune.objective import is_feasible
    from ftdo_jax.tune.optimise import breakdown_to_dict
    from ftdo_jax.tune.params import decode

    from ftdo_jax.gains import gains_to_dict
    from ftdo_jax.stability import max_stable_dt

    scorer = p.heldout if scorer is None else scorer
    gains_base = p.base if gains_base is None else gains_base
    if res is not None and not res.ran:
        return {"tuner": name, "ran": False, "rollouts": 0, "wall_s": res.wall_s,
                "compile_s": res.compile_s, "note": res.note}
    if res is None or res.theta is None:
        return {"tuner": name, "ran": True, "feasible": False,
                "rollouts": 0 if res is None else res.rollouts,
                "wall_s": 0.0 if res is None else res.wall_s,
                "note": "no feasible candidate found"}
    gains = decode(res.theta, gains_base, p.param)
    held_b = scorer(res.theta, (name, "final"))
    return {
        "tuner": name, "ran": True, "rollouts": res.rollouts, "seconds": res.seconds,
        "compile_s": res.compile_s, "wall_s": res.wall_s,
        "train": breakdown_to_dict(res.train), "heldout": breakdown_to_dict(held_b),
        "feasible_train": is_feasible(res.train, s.obj_cfg),
        "feasible_heldout": is_feasible(held_b, s.obj_cfg),
        "max_stable_dt": max_stable_dt(gains, s.obj_cfg.eps),
        "gains": gains_to_dict(gains),
    }


def start_point(s: Settings, p: Problem) -> tuple:
    """``(s, p, results)``: the starting gains scored (``results["paper"]``), and
    with ``[tune] ise_max_ratio`` > 0 the constraint on the training ISE set from
    their value (``s.obj_cfg`` and ``p.heldout`` updated)."""
    from ftdo_jax.tune.optimise import HeldOut, TunerResult, aot_call, evaluate_theta

    from ftdo_jax._pytree import as_arrays

    with compiling("the objective, on the starting gains"):
        paper_train = aot_call(evaluate_theta, p.theta0, p.train, as_arrays(p.base), p.nominal,
                               None, param=p.param, cfg=s.obj_cfg)
    ratio = s.t["ise_max_ratio"]
    if ratio:
        # tracking no worse than the start's: mean training ISE <= ratio x the start's
        ratio = _num(ratio, "tune.ise_max_ratio")
        s = dataclasses.replace(s, obj_cfg=dataclasses.replace(
            s.obj_cfg, ise_max=ratio * float(paper_train.ise)))
        p = dataclasses.replace(p, heldout=HeldOut(p.heldout_set, p.base, p.param, s.obj_cfg,
                                                   model=p.nominal))
    paper_res = TunerResult("paper", p.theta0, paper_train, 0, 0.0, [], [])
    return s, p, {"paper": describe("paper", paper_res, s, p)}


def run_tuners(s: Settings, p: Problem, results: dict):
    """Run the gradient tuner, then the baselines; ``(curves, histories)`` by tuner,
    ``results`` filled in; None if the gradient went non-finite (``history.json``
    written, the message printed)."""
    from ftdo_jax.tune.optimise import Budget, CurvePoint

    from ftdo_jax import interrupt

    start = CurvePoint(0, results["paper"]["heldout"]["cost"], 0.0)
    grad = tune_gradient(s, p, start)
    if grad is None:
        return None
    results["gradient"], curve, history, rollouts = grad
    curves, histories = {}, {"gradient": history}
    if curve is not None:
        curves["gradient"] = curve
    base_budget = s.base_budget
    if base_budget is None:
        base_budget = Budget(max(rollouts, 1), None)  # the gradient tuner's rollouts
    for name in s.t["baselines"]:
        if interrupt.requested():  # SIGINT/SIGTERM: the tuners not yet started do not run
            break
        res = tune_baseline(name, s, p, base_budget)
        histories[name] = res.history
        results[name] = describe(name, res, s, p)
        if res.ran:
            curves[name] = [start, *res.curve]
    return curves, histories


def tune_gradient(s: Settings, p: Problem, start):
    """The gradient tuner, once per (m, n) pair (the budget split between the pairs).

    Returns ``(result entry, curve or None, history, rollouts used)``, the
    curve starting at ``start`` and continuing across the pairs; None after a
    non-finite gradient (``history.json`` written, the message printed).
    """
    from ftdo_jax.tune.optimise import (
        Budget,
        CurvePoint,
        HeldOut,
        NonFiniteGradient,
        lr_spread,
        run_gradient_batch,
        run_gradient_search,
    )

    from ftdo_jax.gains import validate_gains

    t, base, B, budget = s.t, p.base, s.train_size, s.budget
    K, R, nj = s.search_scales, s.members, p.nominal.n_joints
    pairs = mn_pairs(t["mn_pairs"], base)
    bases = [validate_gains(dataclasses.replace(base, m=m, n=n), nj) for m, n in pairs]
    split = Budget(None if budget.rollouts is None else budget.rollouts // len(pairs),
                   None if budget.seconds is None else budget.seconds / len(pairs))
    pair_steps = None if s.cap is None else max(1, s.cap // len(pairs))
    curve = [start]
    hist, runs, offset, secs, wall, comp = [], [], 0, 0.0, 0.0, 0.0
    for (m, n), base_mn in zip(pairs, bases, strict=True):
        held_mn = p.heldout if (m, n) == (base.m, base.n) else HeldOut(
            p.heldout_set, base_mn, p.param, s.obj_cfg, model=p.nominal)
        label = "gradient" if len(pairs) == 1 else f"gradient m/n={m}/{n}"
        bar = progress_bar(s.show, total=pair_steps, desc=label)
        note = CompileNotice("the tuner's update step").start()

        def grad_progress(records, bar=bar, note=note):
            note.stop()
            bar.set_postfix(cost=f"{min(r['objective'] for r in records):.5g}",
                            grad=f"{max(r['info']['grad_norm'] for r in records):.3g}")
            bar.update(1)

        def tag(history, m=m, n=n):
            return [{**h, "info": {**h["info"], "m": m, "n": n}} for h in history]

        kw = dict(heldout=held_mn, progress=grad_progress, batch_size=B, step_cap=pair_steps,
                  **p.common)
        args = (p.theta0, base_mn, p.param, s.obj_cfg, s.opt_cfg, p.batch_fn, split)
        try:
            if s.gradient == "search":
                res = run_gradient_search(
                    *args, n_scales=K, scale_range=_num(t["search_range"], "tune.search_range"),
                    eval_every=max(1, s.eval_every // ((K + 1) * B)), **kw)
            else:
                spread = _num(t["member_lr_spread"], "tune.member_lr_spread")
                res = run_gradient_batch(
                    *args, lrs=lr_spread(s.opt_cfg.learning_rate, R, spread),
                    eval_every=max(1, s.eval_every // (R * B)), **kw)
        except NonFiniteGradient as exc:
            bar.close()
            write_json(s.out / "history.json", {"gradient": hist + tag(exc.history)})
            print(f"ftdo: {exc} (m/n = {m}/{n})", file=sys.stderr)
            return None
        bar.close()
        note.stop()
        hist += tag(res.history)
        curve += [CurvePoint(offset + c.rollouts, c.heldout_cost, secs + c.seconds)
                  for c in res.curve]
        offset += res.rollouts
        secs += res.seconds
        wall += res.wall_s
        comp += res.compile_s
        runs.append((res, base_mn, held_mn))
        if res.interrupted:
            break
    ran = [r for r in runs if r[0].ran]
    feasible = [r for r in ran if r[0].theta is not None]
    if feasible:
        res, base_mn, held_mn = min(feasible, key=lambda r: float(r[0].train.objective))
        entry = describe("gradient", res._replace(rollouts=offset, seconds=secs, wall_s=wall,
                                                  compile_s=comp), s, p, base_mn, held_mn)
    elif ran:
        entry = describe("gradient", None, s, p)
    else:
        entry = describe("gradient", runs[0][0], s, p)
    return entry, curve if ran else None, hist, offset


def tune_baseline(name: str, s: Settings, p: Problem, budget):
    """CMA-ES ("cma") or random search ("random") within ``budget``."""
    from ftdo_jax.tune.baselines import run_cma, run_random

    t, B = s.t, s.train_size
    bar = progress_bar(s.show, total=budget.rollouts, desc=name)
    note = CompileNotice(f"the {name} candidates' rollout").start()

    def base_progress(records):
        note.stop()
        bar.set_postfix(best=f"{records[-1]['objective']:.5g}")
        bar.update(records[-1]["rollouts"] - bar.n)

    kw = dict(heldout=p.heldout, progress=base_progress, seed=s.seed, **p.common)
    args = (p.theta0, p.base, p.param, s.obj_cfg, p.batch_fn, budget, B)
    if name == "cma":
        res = run_cma(*args, sigma0=_num(t["cma_sigma0"], "tune.cma_sigma0"),
                      popsize=_int(t["cma_popsize"], "tune.cma_popsize", lo=2), **kw)
    else:
        res = run_random(*args, spread=_num(t["random_spread"], "tune.random_spread"),
                         round_size=_int(t["random_round"], "tune.random_round"), **kw)
    bar.close()
    note.stop()
    return res


def write_gains(out: Path, results: dict) -> None:
    """``gains_<tuner>.json`` for every tuner with gains, and ``gains.json`` (the
    gradient tuner's)."""
    for name, r in results.items():
        if name != "paper" and "gains" in r:
            write_json(out / f"gains_{name}.json", {"tuner": name, "gains": r["gains"]})
    if "gains" in results["gradient"]:
        write_json(out / "gains.json", {"tuner": "gradient", "gains": results["gradient"]["gains"]})


def validate_tuned(s: Settings, p: Problem, results: dict) -> tuple:
    """``(validation or None, result.md's lines)``: the held-out study of the
    gradient tuner's gains against the starting gains (``validate_n`` > 0)."""
    md = [markdown_table(results, sampled=s.obj_cfg.control is not None)]
    n_val, val_seed, val_t = s.validate_n, s.validate_seed, s.validate_t_final
    if not n_val or "gains" not in results["gradient"]:
        return None, md
    from ftdo_jax.tune.validate import STUDIES, criteria, noise_scenarios, result_table, validate

    from ftdo_jax.gains import gains_from_dict

    obj_cfg = s.obj_cfg
    tuned = gains_from_dict(results["gradient"]["gains"], p.base)
    paper_t5 = float(results["paper"]["heldout"]["T5"])
    sampled = obj_cfg.control is not None and obj_cfg.control.sampled
    dists = {"scenarios": s.scen_cfg}
    noisy = noise_scenarios(s.scen_cfg) if s.t["validate_noise"] else None
    if noisy is not None:
        dists["noise"] = noisy
    validation = {"n": n_val, "seed": val_seed, "t_final": val_t}
    tables, crits = [], []
    for key, scen in dists.items():
        print(f"validating on {n_val} scenarios x {val_t:g} s, seed {val_seed}, "
              f"{STUDIES[key]} ...", file=sys.stderr)
        with compiling("the validation study"):
            summ = validate({"paper": p.base, "tuned (gradient)": tuned}, scen, p.nominal,
                            n=n_val, seed=val_seed, t_final=val_t, dt=obj_cfg.dt,
                            eps=obj_cfg.eps, tol=obj_cfg.tol, dtype=s.dtype,
                            control=obj_cfg.control)
        crit = criteria(summ["paper"], summ["tuned (gradient)"], t5_max=paper_t5,
                        sampled=sampled)
        crits.append(crit)
        study = {"families": list(scen.families), "summaries": summ, "criteria": crit}
        if key == "scenarios":
            validation.update(study)
        else:
            validation[key] = study
        tables += [result_table(summ, crit, n=n_val, seed=val_seed, t_final=val_t,
                                control=obj_cfg.control, study=STUDIES[key]), ""]
    validation["passed"] = all(c["passed"] for c in crits)
    md = tables + ["Tuning (held-out set of the tuner, "
                   f"{s.heldout_size} scenarios x {obj_cfg.t_final:g} s):", ""] + md
    return validation, md


def control_line(control) -> str:
    """``result.md``'s first line: the loop the gains were tuned (and validated) in."""
    if control is None:
        return "Loop: the paper's continuous controller (no [control] period)."
    return "Loop: the sampled controller, " + ", ".join(
        f"{k} = {v}" for k, v in control.to_dict().items() if v is not None) + "."


def write_results(s: Settings, results, curves, histories, validation, md, t_total) -> None:
    """``history.json``, ``result.json`` (settings, results, curves, validation)
    and ``result.md``."""
    import jax
    from ftdo_jax.tune.optimise import CURVE_COLUMNS

    budget = s.budget
    settings = {"tune": {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.t.items()},
                "budget": {"rollouts": budget.rollouts, "seconds": budget.seconds,
                           "gradient_steps": s.cap},
                "objective": dataclasses.asdict(s.obj_cfg), "scenarios": s.scen_cfg.to_dict(),
                "control": None if s.obj_cfg.control is None else s.obj_cfg.control.to_dict(),
                "dtype": s.dtype_name, "devices": [str(d) for d in jax.devices()]}
    write_json(s.out / "history.json", histories)
    write_json(s.out / "result.json", {"settings": settings, "results": results,
                                       "curves": curves, "curve_columns": list(CURVE_COLUMNS),
                                       "validation": validation,
                                       "wall_total_s": time.perf_counter() - t_total})
    (s.out / "result.md").write_text("\n".join(md) + "\n")


def print_summary(s: Settings, results: dict, validation, t_total) -> None:
    """The tuners' table, the held-out study's verdict, the files written and the
    commands that validate the gains on a fresh seed."""
    out, n_val, val_t, val_seed = s.out, s.validate_n, s.validate_t_final, s.validate_seed
    _print_table(results)
    if s.obj_cfg.control is not None:
        print(control_line(s.obj_cfg.control))
    if validation is not None:
        from ftdo_jax.tune.validate import verdict_lines

        studies = {"scenarios": validation["criteria"]}
        if validation.get("noise"):
            studies["noise"] = validation["noise"]["criteria"]
        print(f"held-out study ({n_val} x {val_t:g} s, seed {val_seed}):")
        print("\n".join(verdict_lines(studies)))
    print(f"wrote {out}/gains.json, result.json, result.md, history.json, tuning.png, "
          f"scenarios.toml ({time.perf_counter() - t_total:.0f} s)")
    fresh_seed = val_seed + 1
    if "gains" in results["gradient"]:
        print("validate on a fresh seed:\n"
              f"  ftdo montecarlo --config {out}/scenarios.toml --n 512 --t-final 5 "
              f"--seed {fresh_seed} --gains {out}/gains.json --out {out}/mc_tuned\n"
              f"  ftdo montecarlo --config {out}/scenarios.toml --n 512 --t-final 5 "
              f"--seed {fresh_seed} --out {out}/mc_paper")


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


def markdown_table(results: dict, *, sampled: bool = False) -> str:
    """The comparison as a Markdown table (what docs/tuning.md shows); a result
    whose held-out rollouts diverged shows how many instead of a cost and peak.
    ``sampled``: the stability column is explicit Euler's ρ·T/2 at the period."""
    rate = "Euler ρ·T/2" if sampled else "RK4 ρ·dt/2.785"
    lines = ["| gains | training cost | held-out cost | held-out peak \\|τ\\| [N m] | T5 bound [s] "
             f"| {rate} | rollouts | tuning [s] | compile [s] |",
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

    ``curves[name]`` is a list of :class:`~ftdo_jax.tune.optimise.CurvePoint`
    ``(rollouts, held-out cost, seconds)`` (lists as ``result.json`` stores them;
    points of files written without seconds give the first panel only). Tuners
    that did not run have no curve.
    """
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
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
