"""Validation of tuned gains on a held-out Monte Carlo study (what ``result.md`` shows).

The tuner trains on a few short rollouts; the user judges the gains where
``ftdo montecarlo`` evaluates them: many scenarios of the same distribution,
a longer horizon, a seed never trained on. :func:`validate` runs exactly that
study (:func:`ftdo_jax.study.run_study`, the library's closed loop) for the
paper's gains and each tuned set, and :func:`criteria` checks the tuned gains
against the paper's:

- T5(g) ≤ T5 of the paper's gains (1.745 s, eq. 29 + eq. 37);
- every run converges (|e1| ≤ tol) within the gains' own T5, none diverges;
- ISE (median) or peak |τ| (95 % quantile) at least ``improvement`` lower
  than with the paper's gains, and the other no higher;
- no metric of :data:`METRICS` (convergence time, ISE, IAE, RMSE, the
  steady-state RMSE, peak |τ|, chattering, the steady-state chattering, the
  observer's error) higher than with the paper's gains (by more than
  :data:`WORSE_TOLERANCE`): the table shows each, and marks each one that
  got worse.

``ftdo tune`` runs the study on its ``[scenarios]`` and, unless they already
draw it or ``[tune] validate_noise`` is off, a second time with the sensor
noise family on (:func:`noise_scenarios`): chattering is what sensor noise
does to the torque, and it decides whether gains can run on hardware.

Under a sampled controller (``control``, the ``[control]`` table) every study
runs it, as the tuner's objective did, and the table adds the steady-state
RMS error and chattering (after the paper's T5,
:data:`ftdo_jax.metrics.DEFAULT_T_SS`, for every gains). A torque-limited loop's peak is the limit, and its ISE is the
saturated transient's, so there the last check is instead: the steady-state
RMS error and the steady-state chattering (medians) both at least
:data:`SAMPLED_IMPROVEMENT` lower.
"""

from __future__ import annotations

import numpy as np

from ftdo_jax.bounds import fixed_time_bounds


def validate(gains: dict, scenarios, nominal, *, n: int, seed: int, t_final: float,
             dt: float = 1e-3, eps: float = 1e-4, tol: float = 1e-3, dtype=np.float64,
             controller: str = "bfttc_ftdo", progress=None, control=None) -> dict:
    """The study's summary (``ftdo montecarlo``'s ``summary.json`` entry) per gains.

    Args:
      gains: ``{label: Gains}``.
      scenarios: the :class:`~ftdo_jax.scenarios.ScenarioConfig`.
      nominal: the controller's nominal arm.
      n, seed, t_final, dt, eps, tol: the study (as ``ftdo montecarlo``'s options).
      control: a :class:`~ftdo_jax.sampled.ControlConfig` every sample runs
        (``LoopSpec.control``; None: the continuous loop).

    Returns:
      ``{label: summary}`` with ``T5`` and ``fraction_converged_within_T5``.
    """
    from ftdo_jax.study import LoopSpec, StudySpec, run_study, summarize

    out = {}
    for label, g in gains.items():
        b = fixed_time_bounds(g)
        spec = StudySpec(
            loop=LoopSpec(controller=controller, t_final=float(t_final), dt=float(dt),
                          eps=float(eps), tol=float(tol), t_obs=float(b.T4), control=control),
            scenarios=scenarios, n=int(n), seed=int(seed), gains=g, model=nominal)
        r = run_study(spec, progress=progress, dtype=dtype)
        s = summarize(r.samples, t5=float(b.T5))
        s["wall_s"] = round(r.wall_s, 2)
        conv = np.asarray(r.samples["convergence_time"], float)
        s["convergence_time_max"] = float(np.max(conv)) if conv.size else None
        out[label] = s
    return out


#: The sampled controller's check: steady-state RMS error and chattering this much lower.
SAMPLED_IMPROVEMENT = 0.3

#: Every metric of the held-out table, each judged against the paper's gains
#: (lower is better for all): ``(metric, quantile, label)``; a metric of
#: :class:`ftdo_jax.metrics.Metrics`, the quantile of its study statistic.
METRICS = (
    ("convergence_time", "q95", "convergence time q95 [s]"),
    ("ise", "q50", "ISE median [rad² s]"),
    ("iae", "q50", "IAE median [rad s]"),
    ("rmse", "q50", "RMSE median [rad]"),
    ("rmse_ss", "q50", "RMSE after T5 median [rad]"),
    ("peak_torque", "q95", "peak |τ| q95 [N m]"),
    ("chattering", "q50", "chattering median [N m/s]"),
    ("chattering_ss", "q50", "chattering after T5 median [N m/s]"),
    ("observer_rms", "q50", "observer error after T4 median [rad/s²]"),
)


def _below(change, bound) -> bool:
    """``change`` ≤ ``bound``; False where there is no change to judge (None)."""
    return change is not None and change <= bound


def _value(summary: dict, metric: str, q: str):
    """The statistic, or None where the study has no value (a window that holds no
    sample: NaN in every run) or does not list the metric."""
    m = summary.get("metrics", {}).get(metric)
    if m is None or m.get(q) is None:
        return None
    return float(m[q])


#: A metric is worse when the tuned value exceeds the paper's gains' by more than
#: this fraction: a change in the third digit (a steady state that follows the
#: reference and the force, not the gains) is no change.
WORSE_TOLERANCE = 0.01


def metric_changes(paper: dict, tuned: dict) -> dict:
    """Every metric of :data:`METRICS` that both summaries hold:
    ``{metric: {quantile, paper, tuned, change, worse}}``, ``change`` the
    relative change tuned/paper − 1 and ``worse`` whether the tuned value is
    higher by more than :data:`WORSE_TOLERANCE` (a metric without a value in
    either study is left out)."""
    out = {}
    for metric, q, label in METRICS:
        p, t = _value(paper, metric, q), _value(tuned, metric, q)
        if p is None or t is None:
            continue
        change = (0.0 if t == p else float("inf")) if p == 0.0 else t / p - 1.0
        out[metric] = {"quantile": q, "label": label, "paper": p, "tuned": t,
                       "change": change, "worse": change > WORSE_TOLERANCE}
    return out


def criteria(paper: dict, tuned: dict, *, t5_max: float, improvement: float | None = None,
             sampled: bool = False) -> dict:
    """Whether ``tuned`` passes against ``paper`` (two :func:`validate` summaries);
    ``sampled``: the sampled controller's check (module docstring).

    Besides the checks of the module docstring, every metric of :data:`METRICS`
    is compared (``metrics``, :func:`metric_changes`): the gains pass only if
    none of them is worse than with the paper's gains (``worse`` names those
    that are)."""
    improvement = (SAMPLED_IMPROVEMENT if sampled else 0.2) if improvement is None else improvement

    metrics = metric_changes(paper, tuned)

    def change(metric):  # METRICS' quantile; None: no value to compare (an empty window)
        return metrics[metric]["change"] if metric in metrics else None

    d_ise, d_pk = change("ise"), change("peak_torque")
    out = {"ise_median_change": d_ise, "peak_q95_change": d_pk}
    if sampled:
        d_rss, d_css = change("rmse_ss"), change("chattering_ss")
        out.update(rmse_ss_median_change=d_rss, chattering_ss_median_change=d_css)
        improves = _below(d_rss, -improvement) and _below(d_css, -improvement)
    else:
        improves = (_below(d_ise, -improvement) and _below(d_pk, 0.0)) or (
            _below(d_pk, -improvement) and _below(d_ise, 0.0))
    worse = [m for m, v in metrics.items() if v["worse"]]
    checks = {
        "T5_within_bound": tuned["T5"] <= t5_max + 1e-12,
        "all_converged_within_T5": tuned["fraction_converged_within_T5"] == 1.0,
        "none_diverged": tuned["n_diverged"] == 0,
        "improves_by_fraction": improves,
        "no_metric_worse": not worse,
    }
    return {**out, "improvement": improvement, "sampled": sampled, "t5_max": t5_max,
            "metrics": metrics, "worse": worse, "checks": checks,
            "passed": all(checks.values())}


def noise_scenarios(scenarios):
    """The held-out study's second distribution: ``scenarios`` with the sensor
    noise family on (None when it already is), so that the effect of noise on
    the tuned gains is always reported."""
    import dataclasses

    if scenarios.has("noise"):
        return None
    return dataclasses.replace(scenarios, families=scenarios.families + ("noise",))


def _fmt(v) -> str:
    if v is None:
        return "—"
    a = abs(v)
    return f"{v:.4g}" if a == 0 or 1e-3 <= a < 1e5 else f"{v:.3e}"


def result_table(summaries: dict, crit: dict | None, *, n: int, seed: int, t_final: float,
                 control=None, study: str = "[scenarios]") -> str:
    """One held-out study's section of ``result.md`` (Markdown): every gain set's
    convergence, divergence and every metric of :data:`METRICS`, then the
    checks, each metric that got worse than with the paper's gains marked
    **worse**."""
    ss = control is not None
    labels = [label for _, _, label in METRICS]
    keys = [(m, q) for m, q, _ in METRICS]
    lines = [f"Held-out study: {n} scenarios x {t_final:g} s, seed {seed} "
             f"(never used in training), drawn from {study}"
             + (", the sampled controller." if ss else "."), "",
             "| gains | T5 bound [s] | converged within T5 | diverged | "
             + " | ".join(x.replace("|", "\\|") for x in labels) + " |",
             "| --- | ---: | ---: | ---: |" + " ---: |" * len(labels)]
    worse = set(crit["worse"]) if crit is not None else set()
    for label, s in summaries.items():
        tuned = label != "paper"
        cells = []
        for m, q in keys:
            v = _value(s, m, q)
            cell = _fmt(v)
            if tuned and m in worse:
                cell += " **worse**"
            cells.append(cell)
        lines.append(f"| {label} | {s['T5']:.3f} | {100 * s['fraction_converged_within_T5']:.1f} % "
                     f"| {s['n_diverged']} | " + " | ".join(cells) + " |")
    if crit is not None:
        c = crit["checks"]
        if crit.get("sampled"):
            better = (f"≥ {100 * crit['improvement']:.0f} % lower RMSE after T5 and chattering "
                      "after T5 (medians)")
        else:
            better = (f"≥ {100 * crit['improvement']:.0f} % lower ISE median or peak q95, the "
                      "other no higher")
        yes = lambda ok: "yes" if ok else "NO"  # noqa: E731
        lines += ["", "| check | result |", "| --- | --- |",
                  f"| T5 ≤ {crit['t5_max']:.3f} s | {yes(c['T5_within_bound'])} |",
                  f"| every run converges within T5 | {yes(c['all_converged_within_T5'])} |",
                  f"| no run diverges | {yes(c['none_diverged'])} |",
                  f"| {better} | {yes(c['improves_by_fraction'])} |"]
        for v in crit["metrics"].values():
            lines.append(f"| {v['label'].replace('|', chr(92) + '|')}: {_fmt(v['tuned'])} "
                         f"against {_fmt(v['paper'])} ({100 * v['change']:+.1f} %) | "
                         + ("**worse**" if v["worse"] else "no worse") + " |")
        lines += ["", f"**{'Passed' if crit['passed'] else 'Not passed'}**"
                  + ("." if crit["passed"] or not crit["worse"] else
                     ": worse than the paper's gains in " + ", ".join(crit["worse"]) + ".")]
    return "\n".join(lines)


#: The held-out studies of ``ftdo tune``, by key of ``result.json``'s validation.
STUDIES = {"scenarios": "[scenarios]", "noise": "[scenarios] + sensor noise"}


def verdict_lines(studies: dict) -> list[str]:
    """The terminal's view of the held-out studies (``{key: criteria}``, keys of
    :data:`STUDIES`): each metric of the tuned and the paper's gains and its
    change, per study, WORSE marked, and the verdict naming what failed."""
    names = list(studies)
    head = f"{'tuned / paper (change)':<42}" + "".join(f"{STUDIES[k]:>44}" for k in names)
    lines = [head]
    for metric, _, label in METRICS:
        cells = []
        for k in names:
            v = studies[k]["metrics"].get(metric)
            cells.append("—" if v is None else
                         f"{_fmt(v['tuned'])} / {_fmt(v['paper'])} ({100 * v['change']:+.1f} %)"
                         + (" WORSE" if v["worse"] else ""))
        if any(c != "—" for c in cells):
            lines.append(f"{label:<42}" + "".join(f"{c:>44}" for c in cells))
    failed = [f"{c} ({STUDIES[k]})" for k in names for c, ok in studies[k]["checks"].items()
              if not ok and c != "no_metric_worse"]
    failed += [f"{m} worse ({STUDIES[k]})" for k in names for m in studies[k]["worse"]]
    lines.append("verdict: " + ("passed" if not failed else "not passed: " + ", ".join(failed)))
    return lines
