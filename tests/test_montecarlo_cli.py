"""``ftdo montecarlo`` and ``ftdo sweep``: outputs, bad input (exit 2), kill and resume."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ftdo_jax.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("argv", [
    ["--family", "gusts"],
    ["--n", "-5"],
    ["--model-error", "100"],
    ["--model-error", "-3"],
    ["--chunk", "0"],
    ["--controller", "nope"],
])
def test_bad_input_is_one_line_and_exit_2(argv, tmp_path, capsys):
    rc = main(["montecarlo", "--out", str(tmp_path), "--t-final", "0.1", *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("ftdo: error:") and "\n" not in err


def test_bad_box_in_config_exits_2(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scenarios]\nq0_low = [0.5, 0.0]\nq0_high = [0.0, 1.0]\n")
    assert main(["montecarlo", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert "low must be <= high" in capsys.readouterr().err
    cfg.write_text("[montecarlo]\nsamples = 3\n")
    assert main(["montecarlo", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert main(["sweep", "--q1", "1", "-1", "3", "--out", str(tmp_path)]) == 2


def test_montecarlo_two_controllers_writes_summary_samples_plots(tmp_path, capsys):
    out = tmp_path / "mc"
    rc = main(["montecarlo", "--controller", "bfttc_ftdo", "--controller", "ctpd", "--n", "6",
               "--t-final", "0.15", "--chunk", "4", "--block", "2", "--seed", "1",
               "--family", "sinusoid", "initial_state", "--out", str(out)])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s["controllers"]) == {"bfttc_ftdo", "ctpd"}
    c = s["controllers"]["bfttc_ftdo"]
    assert c["n"] == 6 and c["n_diverged"] == 0 and 0 <= c["fraction_converged_within_T5"] <= 1
    for name in ("convergence_time", "rmse", "iae", "ise", "peak_torque", "chattering",
                 "observer_rms"):
        assert set(c["metrics"][name]) == {"mean", "n_inf", "q05", "q50", "q95", "q99"}
    z = np.load(out / "samples.npz")
    assert z["bfttc_ftdo__rmse"].shape == (6,) and z["scenario__q0"].shape == (6, 2)
    assert not np.array_equal(z["bfttc_ftdo__peak_torque"], z["ctpd__peak_torque"])
    for p in s["plots"]:
        assert (out / p).stat().st_size > 10_000
    assert "bfttc_ftdo" in capsys.readouterr().out


def test_sweep_writes_grid_and_heatmap(tmp_path):
    out = tmp_path / "sw"
    rc = main(["sweep", "--q1", "-0.5", "0.5", "3", "--q2", "0", "1", "2", "--t-final", "0.5",
               "--block", "2", "--out", str(out)])
    assert rc == 0
    z = np.load(out / "sweep.npz")
    grid = z["bfttc_ftdo__convergence_time"]
    assert grid.shape == (2, 3) and np.all(grid < 0.5)  # all converged (finite), as in the paper
    np.testing.assert_allclose(z["q1"], [-0.5, 0.0, 0.5])
    assert (out / "sweep_heatmap.png").stat().st_size > 10_000
    assert json.loads((out / "sweep.json").read_text())["bounds"]["T5"] == pytest.approx(1.745, 1e-3)


@pytest.mark.slow
def test_kill_mid_study_then_resume_gives_the_uninterrupted_result(tmp_path):
    out = tmp_path / "mc"
    argv = [sys.executable, "-m", "ftdo_jax", "montecarlo", "--n", "48", "--t-final", "1.0",
            "--chunk", "2", "--block", "1", "--seed", "3", "--no-plots", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": ROOT}
    p = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    chunks = out / "chunks" / "bfttc_ftdo"
    deadline = time.time() + 900
    while not list(chunks.glob("chunk_*.npz")) and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    n_done = len(list(chunks.glob("chunk_*.npz")))
    if n_done >= 24:
        pytest.skip("the study finished before it could be killed")
    assert n_done >= 1 and not (out / "summary.json").exists()
    rc = subprocess.run([sys.executable, "-m", "ftdo_jax", "montecarlo", "--resume", str(out)],
                        env=env, capture_output=True, text=True, timeout=900)
    assert rc.returncode == 0, rc.stderr[-2000:]
    resumed = json.loads((out / "summary.json").read_text())
    assert resumed["controllers"]["bfttc_ftdo"]["n_computed"] == 48 - 2 * n_done

    full = tmp_path / "full"
    rc = subprocess.run(argv[:-1] + [str(full)], env=env, capture_output=True, text=True,
                        timeout=900)
    assert rc.returncode == 0, rc.stderr[-2000:]
    want = json.loads((full / "summary.json").read_text())
    assert resumed["controllers"]["bfttc_ftdo"]["metrics"] == want["controllers"]["bfttc_ftdo"]["metrics"]
    a, b = np.load(out / "samples.npz"), np.load(full / "samples.npz")
    for k in b.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
