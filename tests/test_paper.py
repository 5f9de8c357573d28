"""``ftdo reproduce`` on a short horizon: outputs, and the paper's claims that
the short horizon already decides."""

import json

import jax
import jax.numpy as jnp
import pytest
from ftdo_jax.experiments import paper

from ftdo_jax import Gains, TwoLinkArm, simulate
from ftdo_jax.cli import main

T_SHORT = 8.0  # s: past min T5 = 1.745 s and more than one period of q_d
RUN_KEYS = ("convergence_time", "rmse", "iae", "peak_torque", "chattering", "observer_rms")


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    rc = main(["reproduce", "--out", str(out), "--t-final", str(T_SHORT)])
    return rc, out, json.loads((out / "metrics.json").read_text())


def test_writes_every_figure_and_the_metrics(reproduced):
    rc, out, report = reproduced
    assert rc == 0
    for name in paper.FIGURES.values():
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    assert (out / "metrics.md").read_text().startswith("# Reproduction")
    assert set(report["bounds"]) == {"T1", "T2", "T3", "T4", "T5"}
    assert report["paper"] == {"bfttc_ftdo_convergence_s": 0.43, "nstsmc_convergence_s": 2.5,
                               "speedup_percent": 82.8, "min_T5_s": 1.74}
    assert set(report["ours"]) == {"bfttc_ftdo_convergence_s", "min_T5_s", "static", "rate"}
    for reading in ("static", "rate"):
        assert set(report["ours"][reading]) == {"nstsmc_convergence_s", "speedup_percent",
                                                "nstsmc_convergence_by_tol_s"}
    names = [f"{c}_q0={q[0]:g}" for c in ("bfttc_ftdo", "bfttc") for q in paper.CASE1_Q0]
    for name in [*names, "nstsmc_q0=0.2", "nstsmc_rate_q0=0.2", "nstsmc_rate_network_q0=0.2"]:
        run = report["runs"][name]
        for k in RUN_KEYS:
            assert k in run, (name, k)
        assert not run["diverged"]
    assert report["settings"]["t_final"] == T_SHORT and report["settings"]["tol"] == 1e-3
    ours = report["ours"]
    assert ours["min_T5_s"] == pytest.approx(1.745, abs=1e-3)
    static = ours["static"]
    assert static["speedup_percent"] == pytest.approx(
        100 * (1 - ours["bfttc_ftdo_convergence_s"] / static["nstsmc_convergence_s"]))
    # both readings in the comparison table, T5 to three decimals
    table = (out / "metrics.md").read_text()
    assert "ours, NSTSMC static | ours, NSTSMC rate (47)" in table and "| 1.745 |" in table


def test_writes_the_period_study_beside_the_metrics(reproduced):
    """sampled.json and fig_period.png (ftdo_jax.experiments.period: 5 s at
    dt = 0.1 ms, whatever --t-final says); metrics.json does not mention them."""
    _, out, report = reproduced
    assert "period" not in report and not any("fig_period" in f for f in report["figures"])
    saved = json.loads((out / "sampled.json").read_text())
    assert saved["steps"][0] == 1 and saved["steps"][-1] == 100
    assert saved["settings"]["dt"] == 1e-4 and saved["settings"]["t_final"] == 5.0
    assert saved["settings"]["q0"] == list(paper.CASE1_Q0[0])
    true, diff = saved["velocity"]["true"], saved["velocity"]["difference"]
    assert true["stable_over_whole_grid"] and true["largest_stable_period_s"] == pytest.approx(1e-2)
    assert 2e-3 < diff["largest_stable_period_s"] < 1e-2
    data = (out / "fig_period.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_no_period_option():
    from ftdo_jax.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["reproduce", "--no-period"]).no_period
    assert not parser.parse_args(["reproduce"]).no_period


def test_bfttc_ftdo_faster_than_nstsmc_and_within_min_T5(reproduced):
    _, _, report = reproduced
    t5 = report["bounds"]["T5"]
    t_nstsmc = report["runs"]["nstsmc_q0=0.2"]["convergence_time"]
    assert t_nstsmc is not None and 0 < t_nstsmc < T_SHORT  # it converges (null = never)
    for q0 in paper.CASE1_Q0:
        t_ours = report["runs"][f"bfttc_ftdo_q0={q0[0]:g}"]["convergence_time"]
        assert t_ours is not None and 0 < t_ours < t5, q0
        assert t_ours < t_nstsmc, q0


def test_rate_reading_enters_a_band_but_not_the_static_tolerance(reproduced):
    """eq. (47) as a torque-rate law: within 0.1 rad after about 1.1 s, never
    within 1e-3 rad on the short horizon (null = never); the literal reading,
    the network alone, stays outside 0.1 rad."""
    _, _, report = reproduced
    rate = report["runs"]["nstsmc_rate_q0=0.2"]
    assert rate["convergence_time"] is None
    assert 0.5 < rate["convergence_time_by_tol"]["0.1"] < 2.0
    assert report["runs"]["nstsmc_rate_network_q0=0.2"]["convergence_time_by_tol"]["0.1"] is None


def test_observer_improves_steady_tracking(reproduced):
    """The paper's point: without the FTDO, B-FTTC tracks worse under f(t).

    Metric: RMSE of e1 over t >= min T5 (after every transient); the whole-run
    RMSE is dominated by the initial error, which the observer cannot change.
    The IAE, which weighs the steady state over the whole run, must agree.
    """
    _, _, report = reproduced
    for q0 in paper.CASE1_Q0:
        with_obs = report["runs"][f"bfttc_ftdo_q0={q0[0]:g}"]
        without = report["runs"][f"bfttc_q0={q0[0]:g}"]
        assert without["rmse_after_T5"] > 100 * with_obs["rmse_after_T5"], q0
        assert without["iae"] > with_obs["iae"], q0
        # the observer's estimate is what makes the difference
        assert with_obs["observer_rms"] < 0.01 * without["observer_rms"], q0


def test_vmapped_batch_equals_a_separate_run(reproduced):
    """The vmapped Case 1 batch gives the metrics of a separate ``simulate`` call
    from the middle initial state (same horizon, step and eps)."""
    _, _, report = reproduced
    q0 = paper.CASE1_Q0[1]
    one = simulate(TwoLinkArm(), Gains(), jnp.asarray(q0), t_final=T_SHORT, dt=paper.DT,
                   controller="bfttc_ftdo", eps=paper.EPS)
    b = report["bounds"]
    ref = paper.run_metrics(paper.member(jax.tree_util.tree_map(lambda x: x[None], one), 0),
                            t5=b["T5"], t4=b["T4"], tol=1e-3)
    got = report["runs"][f"bfttc_ftdo_q0={q0[0]:g}"]
    for k in (*RUN_KEYS, "rmse_after_T5"):
        assert got[k] == pytest.approx(ref[k], rel=1e-6, abs=1e-10), k  # batched ops round differently


@pytest.mark.parametrize("argv", [["--t-final", "-1"], ["--tol", "0"], ["--dt", "0"]])
def test_bad_input_exits_2(argv, tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--no-plots", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ftdo: error:") and err.count("\n") == 1


def test_gains_file_is_read_and_checked(tmp_path, capsys):
    bad = tmp_path / "gains.json"
    bad.write_text('{"gains": {"alpha1": 1.5}}')
    assert main(["reproduce", "--out", str(tmp_path), "--no-plots", "--gains", str(bad)]) == 2
    assert "gains.alpha1 = 1.5: must lie in (0, 1)" in capsys.readouterr().err
