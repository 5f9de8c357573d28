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
  than with the paper's gains, and the other no higher.
"""

from __future__ import annotations

import numpy as np

from ftdo_jax.bounds import fixed_time_bounds


def validate(gains: dict, scenarios, nominal, *, n: int, seed: int, t_final: float,
             dt: float = 1e-3, eps: float = 1e-4, tol: float = 1e-3, dtype=np.float64,
             controller: str = "bfttc_ftdo", progress=None) -> dict:
    """The study's summary (``ftdo montecarlo``'s ``summary.json`` entry) per gains.

    Args:
      gains: ``{label: Gains}``.
      scenarios: the :class:`~ftdo_jax.scenarios.ScenarioConfig`.
      nominal: the controller's nominal arm.
      n, seed, t_final, dt, eps, tol: the study (as ``ftdo montecarlo``'s options).

    Returns:
      ``{label: summary}`` with ``T5`` and ``fraction_converged_within_T5``.
    """
    from ftdo_jax.study import LoopSpec, StudySpec, run_study, summarize

    out = {}
    for label, g in gains.items():
        b = fixed_time_bounds(g)
        spec = StudySpec(
            loop=LoopSpec(controller=controller, t_final=float(t_final), dt=float(dt),
                          eps=float(eps), tol=float(tol), t_obs=float(b.T4)),
            scenarios=scenarios, n=int(n), seed=int(seed), gains=g, model=nominal)
        r = run_study(spec, progress=progress, dtype=dtype)
        s = summarize(r.samples, t5=float(b.T5))
        s["wall_s"] = round(r.wall_s, 2)
        conv = np.asarray(r.samples["convergence_time"], float)
        s["convergence_time_max"] = float(np.max(conv)) if conv.size else None
        out[label] = s
    return out


def _q(summary: dict, metric: str, q: str):
    v = summary["metrics"][metric][q]
    return float("inf") if v is None else float(v)


def criteria(paper: dict, tuned: dict, *, t5_max: float, improvement: float = 0.2) -> dict:
    """Whether ``tuned`` passes against ``paper`` (two :func:`validate` summaries)."""
    ise_p, ise_t = _q(paper, "ise", "q50"), _q(tuned, "ise", "q50")
    pk_p, pk_t = _q(paper, "peak_torque", "q95"), _q(tuned, "peak_torque", "q95")
    d_ise, d_pk = ise_t / ise_p - 1.0, pk_t / pk_p - 1.0
    checks = {
        "T5_within_bound": tuned["T5"] <= t5_max + 1e-12,
        "all_converged_within_T5": tuned["fraction_converged_within_T5"] == 1.0,
        "none_diverged": tuned["n_diverged"] == 0,
        "improves_by_fraction": (d_ise <= -improvement and d_pk <= 0.0)
        or (d_pk <= -improvement and d_ise <= 0.0),
    }
    return {"ise_median_change": d_ise, "peak_q95_change": d_pk, "improvement": improvement,
            "t5_max": t5_max, "checks": checks, "passed": all(checks.values())}


def result_table(summaries: dict, crit: dict | None, *, n: int, seed: int, t_final: float) -> str:
    """``result.md``'s validation table (Markdown)."""
    lines = [f"Held-out study: {n} scenarios x {t_final:g} s, seed {seed} "
             "(never used in training), the tuning distribution.", "",
             "| gains | T5 bound [s] | converged within T5 | diverged | ISE median [rad² s] "
             "| peak \\|τ\\| q95 [N m] | conv. time max [s] | RMSE median [rad] |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for label, s in summaries.items():
        cmax = s.get("convergence_time_max")
        lines.append(
            f"| {label} | {s['T5']:.3f} | {100 * s['fraction_converged_within_T5']:.1f} % | "
            f"{s['n_diverged']} | {_q(s, 'ise', 'q50'):.5f} | {_q(s, 'peak_torque', 'q95'):.1f} | "
            f"{'—' if cmax is None else f'{cmax:.3f}'} | {_q(s, 'rmse', 'q50'):.5f} |")
    if crit is not None:
        c = crit["checks"]
        lines += ["", f"Against the paper's gains: ISE median {100 * crit['ise_median_change']:+.1f} %, "
                  f"peak |τ| q95 {100 * crit['peak_q95_change']:+.1f} %.", "",
                  "| check | result |", "| --- | --- |",
                  f"| T5 ≤ {crit['t5_max']:.3f} s | {'yes' if c['T5_within_bound'] else 'NO'} |",
                  f"| every run converges within T5 | "
                  f"{'yes' if c['all_converged_within_T5'] else 'NO'} |",
                  f"| no run diverges | {'yes' if c['none_diverged'] else 'NO'} |",
                  f"| ≥ {100 * crit['improvement']:.0f} % lower ISE median or peak q95, the "
                  f"other no higher | {'yes' if c['improves_by_fraction'] else 'NO'} |",
                  "", f"**{'Passed' if crit['passed'] else 'Not passed'}.**"]
    return "\n".join(lines)
