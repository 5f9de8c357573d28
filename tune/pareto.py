"""A Pareto front of tracking against torque and chattering in one run (``ftdo tune --pareto K``).

K·C members, member (k, c) minimising

    J_kc(g) = (1/B) Σ_b [ ∫‖e1‖² dt + λ_k ∫‖τ‖² dt + μ_c · chattering ]_b + P(g),

λ_k log-spaced over ``[tune] pareto_lambda_range`` and μ_c the C values of
``[tune] pareto_chattering`` (the weight of the chattering, which the
training batch's sensor noise makes: ``[tune] train_noise``), are
tuned together: one jitted program vmaps the gradient and the Adam update over
the members (:func:`ftdo_jax.tune.optimise.batched_update_step`, λ_k and μ_c
traced inputs), so the front costs one compilation and one batched step per
iteration. Each member's result (its best feasible candidate) is scored on
the held-out set (mean ISE, peak |τ| over the set, mean chattering, T5); the
points that no other point dominates in (ISE, peak |τ|, chattering) form the
front, written to ``pareto.json`` with one
gains file per point and drawn in ``pareto.png`` beside the paper's gains.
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

from ftdo_jax import validate
from ftdo_jax.errors import ConfigError

#: Default λ_τ range of the front [1/(N² m²)].
LAMBDA_RANGE = (1e-7, 1e-4)


#: What the front minimises (keys of a point).
FRONT_KEYS = ("ise", "peak_torque", "chattering")


def non_dominated(points, keys=FRONT_KEYS) -> list[int]:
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
    """ISE against peak torque and against the steady-state chattering: the front
    (each point named by its gains file), dominated results in grey, the paper's
    gains marked."""
    from ftdo_jax.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    for ax, key, xlabel in ((axes[0], "peak_torque", "held-out peak |τ| (max over the set) [N m]"),
                            (axes[1], "chattering", "held-out chattering (mean) [N m/s]")):
        ax.scatter([p[key] for p in points], [p["ise"] for p in points],
                   c=[np.log10(p["lambda_tau"]) for p in points], cmap="viridis", marker="o",
                   label="Pareto front (tuned; colour: log10 λτ)", zorder=3)
        for p in points:
            ax.annotate(f"{p['gains_file']}\nλτ={p['lambda_tau']:.1e} "
                        f"λc={p['lambda_chattering']:.1e}", (p[key], p["ise"]),
                        textcoords="offset points", xytext=(5, 5), fontsize=6)
        if dominated:
            ax.plot([p[key] for p in dominated], [p["ise"] for p in dominated], "x",
                    color="0.6", label="dominated")
        ax.plot([paper[key]], [paper["ise"]], "*", ms=14, color="C3", label="paper's gains")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out ISE (mean) [rad² s]")
    axes[0].legend(fontsize=7)
    fig.suptitle("tracking against torque and chattering: λτ and λc swept in one vmapped "
                 "tuning run")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)


def _point(b, lam, lam_c, gains) -> dict:
    return {"lambda_tau": float(lam), "lambda_chattering": float(lam_c),
            "ise": float(b.ise), "peak_torque": float(b.peak),
            "chattering": float(b.chattering), "T5": float(b.T5), "cost": float(b.cost),
            "gains": gains}


def _weights(lam, mu) -> str:
    return f"lambda_tau = {lam:.3g}, lambda_chattering = {mu:.3g}"


def pareto_weights(K: int, lambda_range, chattering) -> tuple[np.ndarray, np.ndarray]:
    """The members' (λ_τ, λ_c): K λ_τ log-spaced over ``lambda_range`` (its low
    end for K = 1) for each λ_c of ``chattering``, as two (K·C,) arrays."""
    lo, hi = lambda_range
    if not (0 < float(lo) < float(hi)):
        raise ConfigError("tune.pareto_lambda_range", [lo, hi], "must satisfy 0 < low < high")
    mus = validate.numbers("tune.pareto_chattering", chattering, lo=0,
                           what="a list of weights >= 0").reshape(-1)
    if mus.size == 0:
        raise ConfigError("tune.pareto_chattering", list(chattering),
                          "must hold at least one weight >= 0")
    lams = np.geomspace(float(lo), float(hi), K) if K > 1 else np.asarray([float(lo)])
    return np.tile(lams, mus.size), np.repeat(mus, K)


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

    from ftdo_jax.gains import gains_to_dict

    t_total = time.perf_counter() if t_total is None else t_total
    lams, mus = pareto_weights(K, t.get("pareto_lambda_range", LAMBDA_RANGE),
                               t.get("pareto_chattering", [obj_cfg.lambda_chattering]))
    # tracking against ∫‖τ‖² and the chattering, each member's weights traced
    cfg = dataclasses.replace(obj_cfg, lambda_peak=0.0)
    scorer = HeldOut(heldout.scenarios, base, param, cfg, model=nominal)
    bar = progress_bar(show, total=cap, desc=f"pareto x{lams.size}")

    def progress(records):
        bar.set_postfix(best=f"{min(r['objective'] for r in records):.5g}")
        bar.update(1)

    try:
        res = run_gradient_batch(theta0, base, param, cfg, opt_cfg, batch_fn, budget,
                                 lrs=np.full(lams.size, opt_cfg.learning_rate),
                                 lambda_taus=lams, lambda_chatterings=mus,
                                 heldout=None, model=nominal, progress=progress,
                                 step_cap=cap, name="pareto")
    except NonFiniteGradient as exc:
        bar.close()
        print(f"ftdo: {exc}", file=sys.stderr)
        return 1
    bar.close()
    stopped = res[0].interrupted  # SIGINT/SIGTERM: the front of the incumbents so far
    if not res[0].ran:
        print(f"pareto: {res[0].note}; nothing written", file=sys.stderr)
        if stopped:
            from ftdo_jax.tune.checkpoint import report_interrupted

            return report_interrupted(out, "tune")
        return 1
    paper_b = scorer(theta0)
    paper = _point(paper_b, obj_cfg.lambda_tau, obj_cfg.lambda_chattering,
                   gains_to_dict(decode(theta0, base, param)))
    cands, diverged = [], []
    for k, r in enumerate(res):
        if r.theta is None:
            print(f"pareto: {_weights(lams[k], mus[k])}: no feasible candidate found")
            continue
        b = scorer(r.theta, ("pareto", k))
        point = {**_point(b, lams[k], mus[k], gains_to_dict(decode(r.theta, base, param))),
                 "member": k, "heldout": breakdown_to_dict(b)}
        if int(b.n_bad):  # a non-finite ISE or peak would be dominated by nothing
            print(f"pareto: {_weights(lams[k], mus[k])}: its gains give a non-finite cost (a "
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
            write_json(out / p["gains_file"], {
                "tuner": "pareto", "lambda_tau": p["lambda_tau"],
                "lambda_chattering": p["lambda_chattering"], "gains": p["gains"]})
            front.append(p)
        else:
            dominated.append(p)
    front.sort(key=lambda p: (p["lambda_chattering"], p["lambda_tau"]))
    (out / "pareto.json").write_text(json.dumps(front, indent=2, default=float) + "\n")
    plot_pareto(front, paper, out / "pareto.png", dominated)
    write_json(out / "pareto_result.json", {
        "lambda_tau": lams.tolist(), "lambda_chattering": mus.tolist(), "paper": paper,
        "front": front,
        "dominated": dominated, "diverged": diverged, "rollouts": res[0].rollouts,
        "seconds": res[0].seconds, "compile_s": res[0].compile_s, "history": res[0].history,
        "wall_total_s": time.perf_counter() - t_total, "interrupted": stopped})
    print(f"{'lambda_tau':>11}{'lambda_c':>11}{'ISE':>10}{'peak tau':>10}{'chatter':>10}"
          f"{'T5':>8}  gains")
    print(f"{'paper':>22}{paper['ise']:>10.5f}{paper['peak_torque']:>10.1f}"
          f"{paper['chattering']:>10.1f}{paper['T5']:>8.3f}")
    for p in front:
        print(f"{p['lambda_tau']:>11.3g}{p['lambda_chattering']:>11.3g}{p['ise']:>10.5f}"
              f"{p['peak_torque']:>10.1f}{p['chattering']:>10.1f}{p['T5']:>8.3f}  "
              f"{p['gains_file']}")
    if dominated:
        print(f"{len(dominated)} dominated result(s) left out of pareto.json (in pareto_result.json)")
    print(f"wrote {out}/pareto.json, pareto.png, pareto_result.json, gains_pareto_*.json "
          f"({time.perf_counter() - t_total:.0f} s, {res[0].compile_s:.0f} s compiling)")
    if stopped:
        from ftdo_jax.tune.checkpoint import report_interrupted

        return report_interrupted(out, "tune")
    return 0
