"""A Pareto front of tracking against torque in one run (``ftdo tune --pareto K``).

K members, member k minimising

    J_k(g) = (1/B) Σ_b [ ∫‖e1‖² dt + λ_k ∫‖τ‖² dt + λ_c · chattering ]_b + P(g),

λ_k log-spaced over ``[tune] pareto_lambda_range``, are tuned together: one
jitted program vmaps the gradient and the Adam update over the K members
(:func:`ftdo_jax.tune.optimise.batched_update_step`, λ_k a traced input), so
the front costs one compilation and one batched step per iteration. Each
member's result (its best feasible candidate) is scored on the held-out set
(mean ISE, peak |τ| over the set, T5); the points that no other point
dominates in (ISE, peak |τ|) form the front, written to ``pareto.json`` with
one gains file per point and drawn in ``pareto.png`` beside the paper's gains.
A member whose gains give a non-finite cost on a held-out scenario (a diverged
rollout) is reported on stderr and left out of the front
(``pareto_result.json`` lists it under ``diverged``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

#: Default λ_τ range of the front [1/(N² m²)].
LAMBDA_RANGE = (1e-7, 1e-4)


def non_dominated(points, keys=("ise", "peak_torque")) -> list[int]:
    """Indices of the points that no other point dominates (all ``keys`` minimised).

    A point p dominates q if p ≤ q in every key and p < q in one. Of equal
    points, the first is kept.
    """
    v = np.asarray([[float(p[k]) for k in keys] for p in points], float)
    keep = []
    for i in range(len(v)):
        dom = np.all(v <= v[i], axis=1) & np.any(v < v[i], axis=1)
        dup = np.all(v[:i] == v[i], axis=1) if i else np.zeros(0, bool)
        if not dom.any() and not dup.any() and np.all(np.isfinite(v[i])):
            keep.append(i)
    return keep


def plot_pareto(points: list, paper: dict, path, dominated: list = ()) -> str:
    """ISE against peak torque: the front (each point named by its gains file),
    dominated results in grey, the paper's gains marked."""
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.8))
    pts = sorted(points, key=lambda p: p["peak_torque"])
    ax.plot([p["peak_torque"] for p in pts], [p["ise"] for p in pts], "-o", color="C0",
            label="Pareto front (tuned)")
    for p in pts:
        ax.annotate(f"{p['gains_file']}\nλτ={p['lambda_tau']:.1e}",
                    (p["peak_torque"], p["ise"]), textcoords="offset points", xytext=(5, 5),
                    fontsize=7)
    if dominated:
        ax.plot([p["peak_torque"] for p in dominated], [p["ise"] for p in dominated], "x",
                color="0.6", label="dominated")
    ax.plot([paper["peak_torque"]], [paper["ise"]], "*", ms=14, color="C3",
            label="paper's gains")
    ax.set_xlabel("held-out peak |τ| (max over the set) [N m]")
    ax.set_ylabel("held-out ISE (mean) [rad² s]")
    ax.set_title("tracking against torque: λτ swept in one vmapped tuning run")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _point(b, lam, gains) -> dict:
    return {"lambda_tau": float(lam), "ise": float(b.ise), "peak_torque": float(b.peak),
            "T5": float(b.T5), "cost": float(b.cost), "gains": gains}


def run_pareto_command(K, theta0, base, param, obj_cfg, opt_cfg, batch_fn, budget, cap, heldout,
                       out: Path, *, t: dict, nominal, scen_cfg, show=True, t_total=None) -> int:
    """The ``--pareto K`` branch of ``ftdo tune`` (arguments as ``tune.cli.run`` resolves them)."""
    from ftdo_jax.tune.optimise import (
        HeldOut,
        NonFiniteGradient,
        breakdown_to_dict,
        run_gradient_batch,
    )
    from ftdo_jax.tune.params import decode
    from ftdo_jax.tune.reporting import progress_bar, write_json

    from ftdo_jax.errors import ConfigError
    from ftdo_jax.gains import gains_to_dict

    t_total = time.perf_counter() if t_total is None else t_total
    lo, hi = t.get("pareto_lambda_range", LAMBDA_RANGE)
    if not (0 < float(lo) < float(hi)):
        raise ConfigError("tune.pareto_lambda_range", [lo, hi], "must satisfy 0 < low < high")
    lams = np.geomspace(float(lo), float(hi), K) if K > 1 else np.asarray([float(lo)])
    cfg = dataclasses.replace(obj_cfg, lambda_peak=0.0)  # tracking against ∫‖τ‖² only
    scorer = HeldOut(heldout.scenarios, base, param, cfg, model=nominal)
    bar = progress_bar(show, total=cap, desc=f"pareto x{K}")

    def progress(records):
        bar.set_postfix(best=f"{min(r['objective'] for r in records):.5g}")
        bar.update(1)

    try:
        res = run_gradient_batch(theta0, base, param, cfg, opt_cfg, batch_fn, budget,
                                 lrs=np.full(K, opt_cfg.learning_rate), lambda_taus=lams,
                                 heldout=None, model=nominal, progress=progress,
                                 step_cap=cap, name="pareto")
    except NonFiniteGradient as exc:
        bar.close()
        print(f"ftdo: {exc}", file=sys.stderr)
        return 1
    bar.close()
    if not res[0].ran:
        print(f"pareto: {res[0].note}; nothing written", file=sys.stderr)
        return 1
    paper_b = scorer(theta0)
    paper = _point(paper_b, cfg.lambda_tau, gains_to_dict(decode(theta0, base, param)))
    cands, diverged = [], []
    for k, r in enumerate(res):
        if r.theta is None:
            print(f"pareto: lambda_tau = {lams[k]:.3g}: no feasible candidate found")
            continue
        b = scorer(r.theta, ("pareto", k))
        point = {**_point(b, lams[k], gains_to_dict(decode(r.theta, base, param))),
                 "member": k, "heldout": breakdown_to_dict(b)}
        if int(b.n_bad):  # a non-finite ISE or peak would be dominated by nothing
            print(f"pareto: lambda_tau = {lams[k]:.3g}: its gains give a non-finite cost (a "
                  f"diverged rollout) on {int(b.n_bad)} held-out scenario(s); left out of the "
                  "front", file=sys.stderr)
            diverged.append(point)
            continue
        cands.append(point)
    keep = non_dominated(cands)
    front, dominated = [], []
    for i, p in enumerate(cands):
        if i in keep:
            p["gains_file"] = f"gains_pareto_{p['member']}.json"
            write_json(out / p["gains_file"], {"tuner": "pareto", "lambda_tau": p["lambda_tau"],
                                                "gains": p["gains"]})
            front.append(p)
        else:
            dominated.append(p)
    front.sort(key=lambda p: p["lambda_tau"])
    (out / "pareto.json").write_text(json.dumps(front, indent=2, default=float) + "\n")
    plot_pareto(front, paper, out / "pareto.png", dominated)
    write_json(out / "pareto_result.json", {
        "lambda_tau": lams.tolist(), "paper": paper, "front": front,
        "dominated": dominated, "diverged": diverged, "rollouts": res[0].rollouts,
        "seconds": res[0].seconds, "compile_s": res[0].compile_s, "history": res[0].history,
        "wall_total_s": time.perf_counter() - t_total})
    print(f"{'lambda_tau':>11}{'ISE':>10}{'peak tau':>10}{'T5':>8}  gains")
    print(f"{'paper':>11}{paper['ise']:>10.5f}{paper['peak_torque']:>10.1f}{paper['T5']:>8.3f}")
    for p in front:
        print(f"{p['lambda_tau']:>11.3g}{p['ise']:>10.5f}{p['peak_torque']:>10.1f}"
              f"{p['T5']:>8.3f}  {p['gains_file']}")
    if dominated:
        print(f"{len(dominated)} dominated result(s) left out of pareto.json (in pareto_result.json)")
    print(f"wrote {out}/pareto.json, pareto.png, pareto_result.json, gains_pareto_*.json "
          f"({time.perf_counter() - t_total:.0f} s, {res[0].compile_s:.0f} s compiling)")
    return 0
