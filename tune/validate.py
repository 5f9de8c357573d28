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


def _q(summary: dict, metric: str, q: str):
    v = summary["metrics"][metric][q]
    return float("inf") if v is None else float(v)


def criteria(paper: dict, tuned: dict, *, t5_max: float, improvement: float | None = None,
             sampled: bool = False) -> dict:
    """Whether ``tuned`` passes against ``paper`` (two :func:`validate` summaries);
    ``sampled``: the sampled controller's check (module docstring)."""
    improvement = (SAMPLED_IMPROVEMENT if sampled else 0.2) if improvement is None else improvement
    def change(metric, q):
        t, p = _q(tuned, metric, q), _q(paper, metric, q)
        if p == 0.0:  # e.g. a window that holds no sample: no change if both are 0
            return 0.0 if t == 0.0 else float("inf")
        return t / p - 1.0

    d_ise, d_pk = change("ise", "q50"), change("peak_torque", "q95")
    out = {"ise_median_change": d_ise, "peak_q95_change": d_pk}
    if sampled:
        d_rss, d_css = change("rmse_ss", "q50"), change("chattering_ss", "q50")
        out.update(rmse_ss_median_change=d_rss, chattering_ss_median_change=d_css)
        improves = d_rss <= -improvement and d_css <= -improvement
    else:
        improves = (d_ise <= -improvement and d_pk <= 0.0) or (d_pk <= -improvement
                                                                 and d_ise <= 0.0)
    checks = {
        "T5_within_bound": tuned["T5"] <= t5_max + 1e-12,
        "all_converged_within_T5": tuned["fraction_converged_within_T5"] == 1.0,
        "none_diverged": tuned["n_diverged"] == 0,
        "improves_by_fraction": improves,
    }
    return {**out, "improvement": improvement, "sampled": sampled, "t5_max": t5_max,
            "checks": checks, "passed": all(checks.values())}


def result_table(summaries: dict, crit: dict | None, *, n: int, seed: int, t_final: float,
                 control=None) -> str:
    """``result.md``'s validation table (Markdown); under a sampled ``control`` with
    the steady-state chattering's median and 95 % quantile."""
    ss = control is not None
    lines = [f"Held-out study: {n} scenarios x {t_final:g} s, seed {seed} "
             "(never used in training), the tuning distribution"
             + (", the sampled controller." if ss else "."), "",
             "| gains | T5 bound [s] | converged within T5 | diverged | ISE median [rad² s] "
             "| peak \\|τ\\| q95 [N m] | conv. time max [s] | RMSE median [rad] |"
             + (" RMSE after T5 median / q95 [rad] | chattering after T5 median / q95 "
                "[N m/s] |" if ss else ""),
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
             + (" ---: | ---: |" if ss else "")]
    for label, s in summaries.items():
        cmax = s.get("convergence_time_max")
        lines.append(
            f"| {label} | {s['T5']:.3f} | {100 * s['fraction_converged_within_T5']:.1f} % | "
            f"{s['n_diverged']} | {_q(s, 'ise', 'q50'):.5f} | {_q(s, 'peak_torque', 'q95'):.1f} | "
            f"{'—' if cmax is None else f'{cmax:.3f}'} | {_q(s, 'rmse', 'q50'):.5f} |"
            + (f" {_q(s, 'rmse_ss', 'q50'):.3g} / {_q(s, 'rmse_ss', 'q95'):.3g} |"
               f" {_q(s, 'chattering_ss', 'q50'):.4g} / {_q(s, 'chattering_ss', 'q95'):.4g} |"
               if ss else ""))
    if crit is not None:
        c = crit["checks"]
        if crit.get("sampled"):
            better = (f"≥ {100 * crit['improvement']:.0f} % lower RMSE after T5 and chattering "
                      "after T5 (medians)")
            vs = (f"RMSE after T5 median {100 * crit['rmse_ss_median_change']:+.1f} %, "
                  f"chattering after T5 median {100 * crit['chattering_ss_median_change']:+.1f} %"
                  f", ISE median {100 * crit['ise_median_change']:+.1f} %")
        else:
            better = (f"≥ {100 * crit['improvement']:.0f} % lower ISE median or peak q95, the "
                      "other no higher")
            vs = (f"ISE median {100 * crit['ise_median_change']:+.1f} %, peak |τ| q95 "
                  f"{100 * crit['peak_q95_change']:+.1f} %")
        lines += ["", f"Against the paper's gains: {vs}.", "",
                  "| check | result |", "| --- | --- |",
                  f"| T5 ≤ {crit['t5_max']:.3f} s | {'yes' if c['T5_within_bound'] else 'NO'} |",
                  f"| every run converges within T5 | "
                  f"{'yes' if c['all_converged_within_T5'] else 'NO'} |",
                  f"| no run diverges | {'yes' if c['none_diverged'] else 'NO'} |",
                  f"| {better} | {'yes' if c['improves_by_fraction'] else 'NO'} |",
                  "", f"**{'Passed' if crit['passed'] else 'Not passed'}.**"]
    return "\n".join(lines)
