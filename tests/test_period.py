"""The period study of ``ftdo reproduce`` (ftdo_jax.experiments.period) on a
short horizon: the band and the chattering against the period, the tick of
one plant step against the continuous loop, and what sampled.json holds."""

import json

import numpy as np
import pytest
from ftdo_jax.experiments import period

T_SHORT = 2.5       # s: past min T5 = 1.745 s, the steady-state window
GRID = (1e-4, 4e-3)  # s: both sides of the observer's Euler limit 2/ρ = 1.93 ms


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("period")
    report = period.write_period_outputs(out, t_final=T_SHORT, periods=GRID, n_periods=8,
                                         velocities=("true",))
    return out, report, json.loads((out / period.JSON_NAME).read_text())


def test_grid_is_log_spaced_whole_steps():
    steps = period.period_steps(1e-4, 1e-2, 25, dt=1e-4)
    assert steps[0] == 1 and steps[-1] == 100
    assert all(isinstance(s, int) for s in steps) and list(steps) == sorted(set(steps))
    assert period.period_steps(1e-3, 1e-3, 5, dt=1e-3) == (1,)


@pytest.mark.slow
def test_writes_the_json_and_the_figure(study):
    out, _, saved = study
    assert set(saved) == {"settings", "period_s", "steps", "continuous", "euler_limit_period_s",
                          "velocity", "figure"}
    assert saved["steps"] == list(period.period_steps(*GRID, 8, dt=period.DT))
    assert saved["period_s"] == pytest.approx([s * period.DT for s in saved["steps"]])
    assert set(saved["continuous"]) == {"band_rad", "rmse_rad", "chattering_ss_Nm_s", "diverged"}
    s = saved["settings"]
    assert s["t_ss"] == pytest.approx(1.745, abs=1e-3) and s["t_final"] == T_SHORT
    assert s["band_bound_rad"] == period.BAND_BOUND and s["paper_gains"]
    r = saved["velocity"]["true"]
    n = len(saved["steps"])
    for key in ("band_rad", "rmse_rad", "chattering_ss_Nm_s", "diverged", "stable", "smooth"):
        assert len(r[key]) == n, key
    for key in ("largest_stable_period_s", "largest_smooth_period_s", "stable_over_whole_grid"):
        assert key in r, key
    data = (out / period.FIGURE_NAME).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


@pytest.mark.slow
def test_band_and_chattering_grow_with_the_period(study):
    _, report, _ = study
    r, cont = report["velocity"]["true"], report["continuous"]
    band, chat = np.asarray(r["band_rad"]), np.asarray(r["chattering_ss_Nm_s"])
    # monotone up to the continuous loop's own residual (about 2e-8 rad), which
    # the shortest ticks sit on
    floor = 2 * cont["band_rad"]
    assert np.all(np.diff(band) >= -floor), band
    assert band[-1] > 1e3 * band[0]
    assert np.all(np.asarray(r["rmse_rad"]) <= band)
    # the shortest tick chatters as the continuous loop does; beyond the
    # Euler limit of the observer the loop sits in a limit cycle at the tick
    assert chat[0] == pytest.approx(cont["chattering_ss_Nm_s"], rel=0.05)
    assert chat[-1] > 100 * cont["chattering_ss_Nm_s"]
    euler = report["euler_limit_period_s"]
    assert euler == pytest.approx(2 / 1035.0)
    assert r["largest_smooth_period_s"] is not None and r["largest_smooth_period_s"] <= euler
    # bounded over the whole grid: no divergence, the band far below 0.5 rad
    assert r["stable_over_whole_grid"] and r["largest_stable_period_s"] == report["period_s"][-1]
    assert not any(r["diverged"])


@pytest.mark.slow
def test_tick_of_one_step_converges_to_the_continuous_loop_at_first_order():
    """With a tick of one plant step the only difference from the continuous
    loop is the observer's explicit Euler step: the band over t >= 0.2 s (the
    error is still large there, far from rounding) differs by O(dt)."""
    gaps = []
    for dt in (4e-4, 2e-4):
        kw = dict(dt=dt, t_final=0.4, t_ss=0.2)
        cont = period.period_batch(None, **kw)
        tick = period.period_batch((1,), **kw)
        assert not cont["diverged"][0] and not tick["diverged"][0]
        gaps.append(abs(float(tick["band"][0] - cont["band"][0])))
    assert 0 < gaps[1] < 1e-5
    assert 2 ** 0.8 < gaps[0] / gaps[1] < 2 ** 1.2, gaps  # order 1


def test_no_plots_writes_no_figure(tmp_path, monkeypatch):
    def fake_study(gains=None, **kw):
        return {"settings": {}, "period_s": [], "velocity": {}}

    monkeypatch.setattr(period, "period_study", fake_study)
    report = period.write_period_outputs(tmp_path, plots=False)
    assert "figure" not in report and not (tmp_path / period.FIGURE_NAME).exists()
    assert json.loads((tmp_path / period.JSON_NAME).read_text())["period_s"] == []
