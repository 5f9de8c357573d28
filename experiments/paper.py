"""Reproduce the paper's section 5 in one command: ``ftdo reproduce``.

Case 1: B-FTTC+FTDO from q(0) = [0.2 0.2], [0.4 0.4], [0.6 0.6] (Figures 3, 4).
Case 2: B-FTTC+FTDO against two readings of the NSTSMC of eq. (47) from
q(0) = [0.2 0.2] (Figures 5–9): the static reconstruction
(:mod:`ftdo_jax.controllers.nstsmc`) and the torque-rate law as eq. (47) writes
it (:mod:`ftdo_jax.controllers.nstsmc_rate`, its model part compensated, and
literally, with the network alone). B-FTTC without the observer runs from the
same initial states, to show what the observer buys.

Each controller is compiled once: the initial states (and, for the static
NSTSMC, the reaching exponents of its sensitivity check) are ``jax.vmap``-ed
inside one ``jax.jit``. Outputs in ``--out`` (default results/paper/): the seven figures,
``metrics.json`` and ``metrics.md``; and the sampled controller's period study
(:mod:`ftdo_jax.experiments.period`): ``sampled.json`` and ``fig_period.png``
(``--no-period`` skips it). Also ``python -m experiments.paper``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

# ----------------------------------------------------------------- settings
T_FINAL = 40.0                      # s, as stated in the paper
DT = 1e-3                           # s, RK4 step (not stated in the paper)
EPS = 0.0                           # exact signed powers, the paper's form
SAVE_EVERY = 1                      # keep every sample (metrics at 1 ms resolution)
CASE1_Q0 = ((0.2, 0.2), (0.4, 0.4), (0.6, 0.6))   # rad, Case 1
CASE2_Q0 = (0.2, 0.2)               # rad, eq. (46); must be one of CASE1_Q0
NSTSMC_RHO_CHECK = (0.1, 0.5)       # other reaching exponents ρ = 2l − 1 tried
TOLS = (1e-1, 1e-2, 1e-3, 1e-4, 1e-6)   # rad, convergence tolerances reported
ZOOM = 3.0                          # s, the right-hand panels
INPUT_ZOOM = 0.5                    # s, Fig. 7's zoom: the initial stage of the inputs
OBSERVER_ZOOMS = (3.0, 0.1)         # s, Figs. 8-9's zooms (0.1 s: the observer's transient)
CLIP_AFTER = 0.01                   # s, Fig. 7's y-range fits the inputs from this time on
OUT = "results/paper"
PAPER = {                           # what the text states (section 5)
    "bfttc_ftdo_convergence_s": 0.43,
    "nstsmc_convergence_s": 2.5,
    "speedup_percent": 82.8,
    "min_T5_s": 1.74,
}
FIGURES = {
    "fig3": "fig3_joint1_initial_states.png",
    "fig4": "fig4_joint2_initial_states.png",
    "fig5": "fig5_joint1_vs_nstsmc.png",
    "fig6": "fig6_joint2_vs_nstsmc.png",
    "fig7": "fig7_control_inputs.png",
    "fig8": "fig8_observer_joint1.png",
    "fig9": "fig9_observer_joint2.png",
}
LABELS = {"bfttc_ftdo": "B-FTTC+FTDO", "bfttc": "B-FTTC (no observer)",
          "nstsmc": "NSTSMC static", "nstsmc_rate": "NSTSMC rate (47)"}
METRIC_UNITS = {
    "convergence_time": "s", "rmse": "rad", "rmse_after_T5": "rad", "iae": "rad s",
    "peak_torque": "N m", "chattering": "N m/s", "observer_rms": "rad/s^2",
}
# --------------------------------------------------------------------------


def _log(msg: str) -> None:
    print(msg, flush=True)


def batched_rollouts(controller, gains_of, params, q0_of, *, arm, t_final, dt, eps, save_every):
    """One jit of ``simulate`` vmapped over ``params`` (initial states or gains).

    Args:
      controller: controller name.
      gains_of, q0_of: ``param -> gains`` and ``param -> q0`` (traced).
      params: (B, ...) array batched along axis 0.

    Returns:
      A :class:`~ftdo_jax.Trajectory` whose arrays lead with the batch axis.
    """
    import jax

    from ftdo_jax import simulate

    def one(p):
        return simulate(arm, gains_of(p), q0_of(p), t_final=t_final, dt=dt,
                        controller=controller, eps=eps, save_every=save_every)

    return jax.block_until_ready(jax.jit(jax.vmap(one))(params))


def member(traj, i):
    """The i-th rollout of a batched trajectory, as NumPy arrays."""
    import jax
    import numpy as np

    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), traj)


def run_metrics(traj, *, t5: float, t4: float, tol: float) -> dict:
    """Metrics of one rollout (ftdo_jax.trajectory_metrics plus a few extras).

    ``rmse_after_T5`` is the RMSE of e1 over samples with t ≥ T5, the
    steady-state accuracy (the transient dominates the whole-run RMSE);
    ``omega_rms`` is the RMS of ω over t ≥ T4, the scale of ``observer_rms``;
    ``max_abs_rbf_weight`` (NSTSMC only) is max |Ŵ| over the run.
    """
    import numpy as np

    from ftdo_jax import trajectory_metrics
    from ftdo_jax.metrics import convergence_time

    m = {k: float(v) for k, v in trajectory_metrics(traj, tol=tol, t_obs=t4)._asdict().items()}
    e1 = traj.q - traj.q_ref
    late = traj.t >= t5
    m["rmse_after_T5"] = float(np.sqrt(np.mean(e1[late] ** 2))) if late.any() else float("nan")
    m["max_abs_e_after_T5"] = float(np.max(np.abs(e1[late]))) if late.any() else float("nan")
    obs = traj.t >= t4
    m["omega_rms"] = float(np.sqrt(np.mean(traj.omega[obs] ** 2))) if obs.any() else float("nan")
    weights = getattr(traj.ctrl_state, "W", traj.ctrl_state)  # NSTSMC rate: RateState
    if np.ndim(weights) == 3:  # (T, n, nodes): NSTSMC's RBF weights Ŵ
        m["max_abs_rbf_weight"] = float(np.max(np.abs(weights)))
    m["convergence_time_by_tol"] = {
        f"{t:g}": float(convergence_time(traj.t, e1, t)) for t in TOLS
    }
    m["convergence_time_by_joint"] = {  # the same, joint by joint
        f"{t:g}": [float(convergence_time(traj.t, e1[:, j:j + 1], t)) for j in range(e1.shape[1])]
        for t in TOLS
    }
    m["diverged"] = bool(traj.diverged)
    if bool(traj.diverged):
        m["t_diverged"] = float(traj.t_diverged)
    return m


def simulate_all(t_final, dt, eps, save_every, gains=None):
    """The runs of both cases; returns (trajectories, metadata) keyed by run name.

    ``gains`` replaces the paper's B-FTTC/FTDO gains (e.g. from ``ftdo tune``)."""
    import jax.numpy as jnp

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax.controllers.nstsmc import NSTSMCGains, validate_nstsmc_gains
    from ftdo_jax.controllers.nstsmc_rate import NSTSMCRateGains

    arm = TwoLinkArm()
    gains = Gains() if gains is None else gains
    q0s = jnp.asarray(CASE1_Q0)
    runs, meta, timing = {}, {}, {}
    base = validate_nstsmc_gains(NSTSMCGains())
    rhos = jnp.asarray((base.rho, *NSTSMC_RHO_CHECK))
    case2 = lambda p: jnp.asarray(CASE2_Q0, dtype=p.dtype)  # noqa: E731
    one = jnp.zeros((1,))
    jobs = (
        ("bfttc_ftdo", "bfttc_ftdo", lambda p: gains, q0s, lambda p: p,
         "Case 1: B-FTTC+FTDO from 3 initial states (vmapped)"),
        ("bfttc", "bfttc", lambda p: gains, q0s, lambda p: p,
         "B-FTTC without observer from 3 initial states (vmapped)"),
        ("nstsmc", "nstsmc", lambda rho: base.replace(rho=rho), rhos, case2,
         f"Case 2: NSTSMC static from q0 = {list(CASE2_Q0)}, reaching exponents "
         f"{rhos.tolist()} (vmapped)"),
        ("nstsmc_rate", "nstsmc_rate", lambda p: NSTSMCRateGains(), one, case2,
         f"Case 2: NSTSMC rate law (47) from q0 = {list(CASE2_Q0)}"),
        ("nstsmc_rate_network", "nstsmc_rate",
         lambda p: NSTSMCRateGains(compensation="network"), one, case2,
         f"Case 2: NSTSMC rate law (47), network only, from q0 = {list(CASE2_Q0)}"),
    )
    for k, (key, ctrl, gains_of, params, q0_of, what) in enumerate(jobs, 1):
        _log(f"[{k}/{len(jobs) + 1}] {what}, {t_final:g} s at dt = {dt:g} s ...")
        t0 = time.perf_counter()
        traj = batched_rollouts(ctrl, gains_of, params, q0_of, arm=arm, t_final=t_final,
                                dt=dt, eps=eps, save_every=save_every)
        timing[key] = time.perf_counter() - t0
        _log(f"      done in {timing[key]:.1f} s (compile + run)")
        for i, p in enumerate(params.tolist()):
            if key == "nstsmc":
                name = f"nstsmc_q0={CASE2_Q0[0]:g}" if i == 0 else f"nstsmc_rho={p:g}_q0={CASE2_Q0[0]:g}"
                meta[name] = {"controller": ctrl, "q0": list(CASE2_Q0), "rho": p, "baseline": i == 0}
            elif key.startswith("nstsmc_rate"):
                name = f"{key}_q0={CASE2_Q0[0]:g}"
                meta[name] = {"controller": ctrl, "q0": list(CASE2_Q0),
                              "compensation": "network" if key.endswith("network") else "model",
                              "baseline": key == "nstsmc_rate"}
            else:
                name = f"{ctrl}_q0={p[0]:g}"
                meta[name] = {"controller": ctrl, "q0": p}
            runs[name] = member(traj, i)
    return runs, meta, timing


def summarise(runs, meta, bounds, tol) -> dict:
    """metrics.json: per-run metrics, bounds, and the paper's numbers beside ours."""
    t5, t4 = float(bounds["T5"]), float(bounds["T4"])
    per_run = {name: {**meta[name], **run_metrics(tr, t5=t5, t4=t4, tol=tol)}
               for name, tr in runs.items()}
    q = f"{CASE2_Q0[0]:g}"
    ours_fast = per_run[f"bfttc_ftdo_q0={q}"]["convergence_time"]

    def speedup(slow):
        return 100.0 * (1.0 - ours_fast / slow) if math.isfinite(slow) and slow > 0 \
            else float("nan")

    ours = {"bfttc_ftdo_convergence_s": ours_fast, "min_T5_s": t5}
    for reading, run in (("static", f"nstsmc_q0={q}"), ("rate", f"nstsmc_rate_q0={q}")):
        by_tol = per_run[run]["convergence_time_by_tol"]
        ours[reading] = {
            "nstsmc_convergence_s": per_run[run]["convergence_time"],
            "speedup_percent": speedup(per_run[run]["convergence_time"]),
            "nstsmc_convergence_by_tol_s": by_tol,
        }
    return {"paper": PAPER, "ours": ours, "bounds": bounds, "runs": per_run}


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None  # null: not converged within the horizon (inf) or undefined (nan)
    return x


def _fmt(v, unit=""):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "not reached" if unit == "s" else "n/a"
    return f"{v:.3f}" if unit == "s" else f"{v:.4g}"


TABLE_COLS = ("convergence_time", "rmse", "rmse_after_T5", "iae", "peak_torque", "chattering",
              "observer_rms")


def table_lines(report: dict) -> list[str]:
    """The short markdown table printed at the end (also in metrics.md)."""
    s = report["settings"]
    head = ["run", *(f"{c} [{METRIC_UNITS[c]}]" for c in TABLE_COLS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in report["runs"].items():
        lines.append("| " + " | ".join([name, *(_fmt(m[c], METRIC_UNITS[c]) for c in TABLE_COLS)]) + " |")
    p, o = report["paper"], report["ours"]
    lines += ["", "| stated in the paper | paper | ours, NSTSMC static | ours, NSTSMC rate (47) |",
              "|---|---|---|---|",
              f"| B-FTTC+FTDO convergence [s] (tol {s['tol']:g} rad) "
              f"| {p['bfttc_ftdo_convergence_s']:g} | {_fmt(o['bfttc_ftdo_convergence_s'], 's')} "
              f"| {_fmt(o['bfttc_ftdo_convergence_s'], 's')} |",
              f"| NSTSMC convergence [s] (tol {s['tol']:g} rad) | {p['nstsmc_convergence_s']:g} "
              f"| {_fmt(o['static']['nstsmc_convergence_s'], 's')} "
              f"| {_fmt(o['rate']['nstsmc_convergence_s'], 's')} |"]
    for tol in (1e-2, 1e-1):
        lines.append(f"| NSTSMC convergence [s] (tol {tol:g} rad) | {p['nstsmc_convergence_s']:g} "
                     f"| {_fmt(o['static']['nstsmc_convergence_by_tol_s'][f'{tol:g}'], 's')} "
                     f"| {_fmt(o['rate']['nstsmc_convergence_by_tol_s'][f'{tol:g}'], 's')} |")
    lines += [f"| faster than NSTSMC [%] (tol {s['tol']:g} rad) | {p['speedup_percent']:g} "
              f"| {_fmt(o['static']['speedup_percent'])} | {_fmt(o['rate']['speedup_percent'])} |",
              f"| min T5 [s] | {p['min_T5_s']:g} | {o['min_T5_s']:.3f} | {o['min_T5_s']:.3f} |"]
    return lines


def metrics_markdown(report: dict) -> str:
    s, b = report["settings"], report["bounds"]
    out = ["# Reproduction of Zhang et al. (2024), section 5", "",
           f"Horizon {s['t_final']:g} s, RK4 dt = {s['dt']:g} s, eps = {s['eps']:g}, {s['dtype']}; "
           f"convergence time = last sample with max_j |e1_j| > {s['tol']:g} rad "
           "(ftdo_jax.metrics); RMSE after T5 over t >= T5; observer RMS over t >= T4.", ""]
    out += table_lines(report)
    out += ["", "Bounds (eqs. 18, 25, 29, 37; θ = 1): " +
            ", ".join(f"{k} = {v:.4g} s" for k, v in b.items()), "",
            "Convergence time by tolerance [s]:", "",
            "| run | " + " | ".join(f"tol {t:g} rad" for t in TOLS) + " |",
            "|---|" + "---|" * len(TOLS)]
    for name, m in report["runs"].items():
        by = m["convergence_time_by_tol"]
        out.append(f"| {name} | " + " | ".join(_fmt(by[f'{t:g}'], 's') for t in TOLS) + " |")
    out += ["", "Convergence time per joint (joint 1 / joint 2) [s]:", "",
            "| run | " + " | ".join(f"tol {t:g} rad" for t in TOLS) + " |",
            "|---|" + "---|" * len(TOLS)]
    for name, m in report["runs"].items():
        by = m["convergence_time_by_joint"]
        out.append(f"| {name} | " + " | ".join(
            " / ".join(_fmt(v, "s") for v in by[f"{t:g}"]) for t in TOLS) + " |")
    out += ["", "Scale of the observer error, steady error, NSTSMC weights:", "",
            "| run | RMS of ω over t >= T4 [rad/s^2] | max abs e1 after T5 [rad] "
            "| max abs RBF weight |", "|---|---|---|---|"]
    for name, m in report["runs"].items():
        w = m.get("max_abs_rbf_weight")
        out.append(f"| {name} | {_fmt(m['omega_rms'])} | {_fmt(m['max_abs_e_after_T5'])} "
                   f"| {'' if w is None else _fmt(w)} |")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------- figures


def write_figures(runs, out: Path, bounds, t_final, tol) -> list[str]:
    """Figures 3–9 as PNGs in ``out``; returns their paths.

    Figs. 3–6 mark min T5 and each run's convergence time (last sample with
    max_j |e1_j| > ``tol``); Fig. 7 zooms on the first ``INPUT_ZOOM`` s with a
    y-range fitted to t ≥ ``CLIP_AFTER`` (the clipped peak is stated in the
    panel); Figs. 8–9 show |ω̂ − ω| on a log scale over the whole run, the
    first 3 s and the first 0.1 s.
    """
    import numpy as np
    from ftdo_jax.experiments.plots import Line, Mark, Row, full_and_zoom, save

    from ftdo_jax.metrics import convergence_time

    q = f"{CASE2_Q0[0]:g}"
    t5 = float(bounds["T5"])
    t5_mark = [Mark(t5, f"min $T_5$ = {t5:.3f} s", {"color": "k", "ls": "--", "lw": 1})] \
        if t5 <= t_final else []

    def conv_mark(tr, label, color):
        tc = float(convergence_time(tr.t, tr.q - tr.q_ref, tol))
        if not math.isfinite(tc):
            return []
        return [Mark(tc, f"{label} within {tol:g} rad from {tc:.3f} s",
                     {"color": color, "ls": ":", "lw": 1.4})]

    case1 = [runs[f"bfttc_ftdo_q0={q0[0]:g}"] for q0 in CASE1_Q0]
    ours, base, noobs = runs[f"bfttc_ftdo_q0={q}"], runs[f"nstsmc_q0={q}"], runs[f"bfttc_q0={q}"]
    rate = runs[f"nstsmc_rate_q0={q}"]
    t = ours.t
    paths = []

    for j, key in ((0, "fig3"), (1, "fig4")):
        jj = j + 1
        track = [Line(case1[0].q_ref[:, j], f"$q_{{d{jj}}}$", {"color": "k", "ls": "--", "lw": 1})]
        err, logerr, marks = [], [], list(t5_mark)
        for k, (q0, tr) in enumerate(zip(CASE1_Q0, case1, strict=True)):
            lab = f"q(0) = [{q0[0]:g} {q0[1]:g}]"
            track.append(Line(tr.q[:, j], f"$q_{jj}$, {lab}", {"color": f"C{k}", "lw": 1.2}))
            err.append(Line(tr.q[:, j] - tr.q_ref[:, j], f"$e_{jj}$, {lab}", {"color": f"C{k}"}))
            logerr.append(Line(err[-1].y, f"$|e_{jj}|$, {lab}", {"color": f"C{k}", "lw": 0.8}))
            marks += conv_mark(tr, lab, f"C{k}")
        rows = [Row("angle [rad]", track), Row("tracking error [rad]", err),
                Row("|tracking error| [rad]", logerr, log=True)]
        fig = full_and_zoom(t, rows, zoom=ZOOM, marks=marks, title=(
            f"Fig. {3 + j}: joint {jj}, B-FTTC+FTDO from three initial states "
            f"(convergence: max over joints of |e| <= {tol:g} rad)"))
        paths.append(save(fig, out / FIGURES[key]))

    styles = {"ours": {"color": "C0", "lw": 1.3}, "base": {"color": "C3", "lw": 1.1},
              "rate": {"color": "C4", "lw": 1.1}, "noobs": {"color": "0.5", "lw": 0.9, "ls": "-."}}
    compared = ((ours, "bfttc_ftdo", "ours"), (base, "nstsmc", "base"), (rate, "nstsmc_rate", "rate"))
    marks, never = list(t5_mark), []
    for tr, c, st in compared:
        mark = conv_mark(tr, LABELS[c], styles[st]["color"])
        marks += mark
        never += [] if mark else [LABELS[c]]
    never_note = f"; not within {tol:g} rad by {t_final:g} s: {', '.join(never)}" if never else ""
    for j, key in ((0, "fig5"), (1, "fig6")):
        jj = j + 1
        track = [Line(ours.q_ref[:, j], f"$q_{{d{jj}}}$", {"color": "k", "ls": "--", "lw": 1})]
        track += [Line(tr.q[:, j], f"$q_{jj}$ {LABELS[c]}", styles[st]) for tr, c, st in compared]
        err = [Line(tr.q[:, j] - tr.q_ref[:, j], f"$e_{jj}$ {LABELS[c]}", styles[st])
               for tr, c, st in compared]
        logerr = [Line(tr.q[:, j] - tr.q_ref[:, j], f"$|e_{jj}|$ {LABELS[c]}", styles[st])
                  for tr, c, st in (*compared, (noobs, "bfttc", "noobs"))]
        rows = [Row("angle [rad]", track), Row("tracking error [rad]", err),
                Row("|tracking error| [rad]", logerr, log=True)]
        fig = full_and_zoom(t, rows, zoom=ZOOM, marks=marks, title=(
            f"Fig. {5 + j}: joint {jj}, B-FTTC+FTDO vs NSTSMC (static and rate readings), "
            f"q(0) = [{q} {q}]{never_note}"))
        paths.append(save(fig, out / FIGURES[key]))

    rows = [Row(f"$\\tau_{j + 1}$ [N m]", [
        Line(tr.tau[:, j], f"$\\tau_{j + 1}$ {LABELS[c]}", styles[st]) for tr, c, st in compared],
        clip_after=CLIP_AFTER, unit="N m") for j in range(2)]
    fig = full_and_zoom(t, rows, zoom=INPUT_ZOOM, title=(
        f"Fig. 7: control inputs, B-FTTC+FTDO vs NSTSMC (y-range fitted to t >= {CLIP_AFTER:g} s)"))
    paths.append(save(fig, out / FIGURES["fig7"]))

    t4 = float(bounds["T4"])
    obs_marks = [Mark(t4, f"$T_4$ = {t4:.3f} s", {"color": "k", "ls": "--", "lw": 1})] \
        if t4 <= t_final else []
    for j, key in ((0, "fig8"), (1, "fig9")):
        jj = j + 1
        err = np.abs(ours.omega_hat[:, j] - ours.omega[:, j])
        late = t >= t4
        floor = float(np.max(err[late])) if late.any() else float("nan")
        vals = [Line(ours.omega[:, j], f"$\\omega_{jj}$", {"color": "k", "lw": 2.2, "alpha": 0.45}),
                Line(ours.omega_hat[:, j], f"$\\hat\\omega_{jj}$ (FTDO)",
                     {"color": "C0", "ls": "--", "lw": 1.1})]
        errs = [Line(err, f"$|\\hat\\omega_{jj} - \\omega_{jj}|$", {"color": "C0", "lw": 0.8})]
        rows = [Row("uncertainty [rad/s$^2$]", vals),
                Row("|estimation error| [rad/s$^2$]", errs, log=True)]
        fig = full_and_zoom(t, rows, zoom=OBSERVER_ZOOMS, marks=obs_marks, title=(
            f"Fig. {8 + j}: FTDO estimate of the lumped uncertainty, joint {jj}"
            + (f" (max error after $T_4$: {floor:.2g} rad/s$^2$)" if late.any() else "")))
        paths.append(save(fig, out / FIGURES[key]))
    return paths


# ----------------------------------------------------------------- command


def reproduce(out, *, t_final=T_FINAL, dt=DT, eps=EPS, save_every=SAVE_EVERY, tol=None,
              dtype="float64", plots=True, gains=None, period=True) -> dict:
    """Run both cases, write figures and metrics to ``out``; return the report.

    With ``period``, then the period study of :mod:`ftdo_jax.experiments.period`
    (its own dt and horizon, these gains and eps) to ``out``/sampled.json and,
    with ``plots``, ``out``/fig_period.png; metrics.json does not depend on it.
    Its report is returned as ``report["period"]`` (not in metrics.json)."""
    from ftdo_jax import Gains, fixed_time_bounds, gains_to_dict
    from ftdo_jax.metrics import DEFAULT_TOL

    tol = DEFAULT_TOL if tol is None else tol
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    gains = Gains() if gains is None else gains
    bounds = {k: float(v) for k, v in fixed_time_bounds(gains)._asdict().items()}
    runs, meta, timing = simulate_all(t_final, dt, eps, save_every, gains)
    report = summarise(runs, meta, bounds, tol)
    report["settings"] = {
        "t_final": t_final, "dt": dt, "eps": eps, "save_every": save_every, "tol": tol,
        "dtype": dtype, "case1_q0": [list(q) for q in CASE1_Q0], "case2_q0": list(CASE2_Q0),
        "reference": "q_d(t) = [sin t, cos t] rad (not stated in the paper; docs/paper-notes.md)",
        "disturbance": "f(t) = [0.2 sin t, 0.2 cos t] N at the end effector",
        "nstsmc": "static reconstruction of eq. (47), ftdo_jax/controllers/nstsmc.py",
        "nstsmc_rate": "eq. (47) as a torque-rate law, ftdo_jax/controllers/nstsmc_rate.py",
        "gains": gains_to_dict(gains),
    }
    _log(f"[{len(timing) + 1}/{len(timing) + 1}] metrics and figures -> {out}/")
    if plots:
        report["figures"] = write_figures(runs, out, bounds, t_final, tol)
    timing["total"] = time.perf_counter() - t_start
    report["timing_s"] = timing
    (out / "metrics.json").write_text(json.dumps(_json_safe(report), indent=2) + "\n")
    (out / "metrics.md").write_text(metrics_markdown(report))
    if period:
        from ftdo_jax.experiments.period import write_period_outputs

        _log(f"period study: the sampled controller at periods of 0.1-10 ms -> {out}/")
        t0 = time.perf_counter()
        study = write_period_outputs(out, gains, plots=plots, eps=eps, q0=CASE1_Q0[0])
        _log(f"      done in {time.perf_counter() - t0:.1f} s (compile + run)")
        report = {**report, "period": study}
    return report


def register(sub, common) -> None:
    p = sub.add_parser(
        "reproduce", parents=[common], help="reproduce the paper's Case 1, Case 2 and Figures 3-9",
        description="Simulate the paper's two cases (B-FTTC+FTDO from three initial states; "
                    "against the reconstructed NSTSMC of eq. (47); B-FTTC without observer) and "
                    "write Figures 3-9, metrics.json and metrics.md.",
    )
    p.add_argument("--out", default=OUT, metavar="DIR", help=f"output folder (default {OUT})")
    p.add_argument("--t-final", type=float, default=T_FINAL,
                   help=f"horizon in seconds (default {T_FINAL:g}, as in the paper)")
    p.add_argument("--dt", type=float, default=DT, help=f"RK4 step in seconds (default {DT:g})")
    p.add_argument("--eps", type=float, default=EPS,
                   help=f"signed-power regularisation (default {EPS:g}: the exact paper form)")
    p.add_argument("--save-every", type=int, default=SAVE_EVERY,
                   help="keep every k-th sample (default 1; metrics use the kept samples)")
    p.add_argument("--tol", type=float, default=None,
                   help="convergence tolerance on max_j |e1_j| in rad (default 1e-3, "
                        "ftdo_jax.metrics.DEFAULT_TOL)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-period", action="store_true",
                   help="skip the sampled controller's period study (sampled.json, "
                        "fig_period.png)")
    p.add_argument("--gains", metavar="FILE", help="B-FTTC/FTDO gains from a JSON (ftdo tune's "
                   "gains.json) or TOML file (default: the paper's)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ftdo_jax.errors import ConfigError

    if args.tol is not None and not (math.isfinite(args.tol) and args.tol > 0):
        raise ConfigError("tol", args.tol, "must be a finite number > 0")
    gains = None
    if args.gains:
        from ftdo_jax.config import load_gains_file
        from ftdo_jax.gains import validate_gains

        gains = validate_gains(load_gains_file(args.gains), 2)
    from ftdo_jax import outdir

    outdir.hold(args.out)  # one writer per folder, to the end of the run
    report = reproduce(args.out, t_final=args.t_final, dt=args.dt, eps=args.eps,
                       save_every=args.save_every, tol=args.tol, dtype=args.dtype,
                       plots=not args.no_plots, gains=gains, period=not args.no_period)
    print()
    print("\n".join(table_lines(report)))
    print(f"\nwrote {args.out}/metrics.json, metrics.md"
          + (f" and {len(report.get('figures', []))} figures" if "figures" in report else "")
          + f" in {report['timing_s']['total']:.0f} s")
    if "period" in report:
        from ftdo_jax.experiments.period import period_summary

        print(f"wrote {args.out}/sampled.json" + (", fig_period.png" if "figure" in report["period"]
                                                 else "") + ": " + period_summary(report["period"]))
    diverged = [n for n, m in report["runs"].items() if m["diverged"]]
    if diverged:
        print(f"ftdo: diverged: {', '.join(diverged)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from ftdo_jax.cli import main

    sys.exit(main(["reproduce", *sys.argv[1:]]))
