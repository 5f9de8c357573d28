"""``ftdo montecarlo`` and ``ftdo sweep``: outputs, bad input (exit 2), kill and resume."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import subprocess_environ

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
    env = subprocess_environ(PYTHONPATH=ROOT)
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
    # the resumed and the uninterrupted study run in this process (one device, where the
    # killed one had one per core: the samples do not depend on the device count)
    assert main(["montecarlo", "--resume", str(out)]) == 0
    resumed = json.loads((out / "summary.json").read_text())
    assert resumed["controllers"]["bfttc_ftdo"]["n_computed"] == 48 - 2 * n_done

    full = tmp_path / "full"
    assert main([*argv[3:-1], str(full)]) == 0
    want = json.loads((full / "summary.json").read_text())
    assert resumed["controllers"]["bfttc_ftdo"]["metrics"] == want["controllers"]["bfttc_ftdo"]["metrics"]
    a, b = np.load(out / "samples.npz"), np.load(full / "samples.npz")
    for k in b.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# --------------------------------------------------------------------------- the chunk store


def _digest(samples):
    import hashlib

    h = hashlib.sha256()
    for k in sorted(samples):
        h.update(k.encode())
        h.update(np.ascontiguousarray(samples[k]).tobytes())
    return h.hexdigest()


def _tree(path):
    return {str(p): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_chunk_store_uses_only_verified_chunks_of_its_own_study(tmp_path, capsys):
    import dataclasses
    import shutil

    from ftdo_jax.errors import ConfigError
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec, StudySpec, run_study

    spec = StudySpec(loop=LoopSpec(t_final=0.05), n=12, seed=1, chunk=4, block=2,
                     scenarios=ScenarioConfig(families=("sinusoid", "initial_state")))
    a, b = tmp_path / "a", tmp_path / "b"
    base = run_study(spec, out_dir=a)
    run_study(dataclasses.replace(spec, seed=2), out_dir=b)  # another study, same program
    assert sorted(p.name for p in a.iterdir()) == [
        "chunk_00000.npz", "chunk_00001.npz", "chunk_00002.npz", "study.json"]
    capsys.readouterr()

    shutil.copy(b / "chunk_00001.npz", a / "chunk_00001.npz")    # a foreign chunk
    data = (a / "chunk_00002.npz").read_bytes()
    (a / "chunk_00002.npz").write_bytes(data[: len(data) // 2])  # a truncated one
    np.savez(a / "chunk_00000.npz", x=np.zeros(4))                # a valid npz, other keys
    again = run_study(spec, out_dir=a)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ftdo: note: ") and "recomputing" in err[0], err
    assert again.n_computed == 12  # nothing foreign was merged
    assert _digest(again.samples) == _digest(base.samples)
    assert run_study(spec, out_dir=a).n_computed == 0  # the recomputed chunks verify

    # a different study is refused and nothing in the folder changes
    before = _tree(a)
    with pytest.raises(ConfigError, match="different study"):
        run_study(dataclasses.replace(spec, seed=7), out_dir=a)
    assert _tree(a) == before

    # a run stopped before its first chunk leaves no fingerprint that blocks another study
    c = tmp_path / "c"

    def stop(count):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(dataclasses.replace(spec, seed=2), out_dir=c, progress=stop)
    assert (c / "study.json").is_file() and len(list(c.glob("chunk_*.npz"))) == 1
    for p in c.glob("chunk_*.npz"):
        p.unlink()  # as if it had crashed before the chunk was written
    assert run_study(spec, out_dir=c).n_computed == 12

    # a chunk path that is a directory is refused, with its path
    (c / "chunk_00000.npz").unlink()
    (c / "chunk_00000.npz").mkdir()
    with pytest.raises(ConfigError, match="chunk_00000.npz.*directory"):
        run_study(spec, out_dir=c)


def test_refused_different_study_rewrites_nothing_then_resumes(tmp_path, capsys):
    out = tmp_path / "mc"
    def argv(seed):
        return ["montecarlo", "--n", "4", "--t-final", "0.05", "--chunk", "4", "--block", "2",
                "--seed", str(seed), "--family", "sinusoid", "--no-plots", "--out", str(out)]

    assert main(argv(1)) == 0
    capsys.readouterr()
    before = _tree(out)
    assert main(argv(5)) == 2
    err = capsys.readouterr().err
    assert "different study" in err and len(err.strip().splitlines()) == 1
    assert _tree(out) == before
    assert main(["montecarlo", "--resume", str(out), "--seed", "5"]) == 2
    assert "conflicts" in capsys.readouterr().err
    assert _tree(out) == before
    assert main(["montecarlo", "--resume", str(out), "--seed", "1"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["controllers"]["bfttc_ftdo"]["n_computed"] == 0


# --------------------------------------------------------------------------- sampled control

SAMPLED = ["--control-period", "0.002", "--delay-ticks", "1", "--velocity", "difference",
           "--torque-limit", "50"]


def test_montecarlo_sampled_control_records_and_resumes_bit_identically(tmp_path, capsys):
    from ftdo_jax.experiments.montecarlo import CONTROL_RESUMED

    from ftdo_jax.commands import CONTROL_FLAGS

    assert CONTROL_RESUMED == tuple(CONTROL_FLAGS)
    out, full = tmp_path / "mc", tmp_path / "full"
    argv = ["montecarlo", "--n", "8", "--t-final", "0.1", "--chunk", "4", "--block", "2",
            "--seed", "2", "--family", "sinusoid", "initial_state", "--no-plots", *SAMPLED]
    assert main([*argv, "--out", str(full)]) == 0
    run = json.loads((full / "run.json").read_text())
    assert run["control_period"] == 0.002 and run["delay_ticks"] == 1
    assert run["velocity"] == "difference" and run["torque_limit"] == 50
    s = json.loads((full / "summary.json").read_text())
    assert s["settings"]["control"]["period"] == 0.002
    assert s["settings"]["control"]["torque_limit"] == 50
    z = np.load(full / "samples.npz")
    assert np.all(z["bfttc_ftdo__peak_torque"] <= 50.0)
    # an interrupted study: its first chunk only, then --resume restores the control flags
    assert main([*argv, "--out", str(out)]) == 0
    (out / "chunks" / "bfttc_ftdo" / "chunk_00001.npz").unlink()
    (out / "summary.json").unlink()
    capsys.readouterr()
    assert main(["montecarlo", "--resume", str(out), "--torque-limit", "60"]) == 2
    assert "torque-limit" in capsys.readouterr().err
    assert main(["montecarlo", "--resume", str(out)]) == 0
    resumed = json.loads((out / "summary.json").read_text())
    assert resumed["controllers"]["bfttc_ftdo"]["n_computed"] == 4
    assert resumed["settings"]["control"] == s["settings"]["control"]
    a = np.load(out / "samples.npz")
    for k in z.files:
        np.testing.assert_array_equal(a[k], z[k], err_msg=k)
    # the continuous loop is another study
    cont = tmp_path / "cont"
    assert main([*argv[:-len(SAMPLED)], "--out", str(cont)]) == 0
    c = np.load(cont / "samples.npz")
    assert not np.array_equal(c["bfttc_ftdo__rmse"], z["bfttc_ftdo__rmse"])
    assert json.loads((cont / "summary.json").read_text())["settings"]["control"] is None


def test_montecarlo_sampling_family_from_flags_and_toml(tmp_path):
    out = tmp_path / "mc"
    assert main(["montecarlo", "--n", "4", "--t-final", "0.1", "--chunk", "4", "--block", "2",
                 "--family", "sinusoid", "sampling", "--no-plots", "--out", str(out)]) == 0
    z = np.load(out / "samples.npz")
    assert z["scenario__sampling_period"].shape == (4,)
    assert np.all((z["scenario__sampling_delay"] >= 0) & (z["scenario__sampling_delay"] <= 2))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scenarios]\nfamilies = ['sinusoid', 'sampling']\n"
                   "sampling_period = [0.002, 0.002]\nsampling_delay = [1, 1]\n"
                   "sampling_bits = [16, 16]\nsampling_torque_limit = [40.0, 40.0]\n")
    out2 = tmp_path / "mc2"
    assert main(["montecarlo", "--config", str(cfg), "--n", "4", "--t-final", "0.1",
                 "--block", "2", "--no-plots", "--out", str(out2)]) == 0
    z = np.load(out2 / "samples.npz")
    np.testing.assert_allclose(z["scenario__sampling_period"], 0.002)
    assert np.all(z["scenario__sampling_delay"] == 1)
    assert np.all(z["bfttc_ftdo__peak_torque"] <= 40.0)
    s = json.loads((out2 / "summary.json").read_text())
    assert s["settings"]["scenarios"]["sampling_bits"] == [16, 16]


def _refused_in_one_line(argv, needles, out, capsys):
    """``ftdo argv`` exits 2 with one ``ftdo: error:`` line holding every needle,
    and writes nothing to ``out``."""
    try:
        rc = main([*argv, "--out", str(out)])
    except SystemExit as exc:  # argparse
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("ftdo: error:") and "\n" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    assert not out.exists()


@pytest.mark.parametrize("command", ["montecarlo", "sweep"])
@pytest.mark.parametrize("flags, needles", [
    (["--control-period", "0.0015"], ["control.period", "0.0015", "multiple"]),
    (["--control-period", "0.002", "--delay-ticks", "-1"], ["control.delay_ticks", "-1"]),
    (["--control-period", "0.002", "--velocity", "kalman"], ["--velocity", "kalman"]),
])
def test_bad_control_flags_are_one_line_and_exit_2(command, flags, needles, tmp_path, capsys):
    _refused_in_one_line([command, "--t-final", "0.1", *flags], needles, tmp_path / "out",
                         capsys)


def test_sweep_period_grid_matches_simulate(tmp_path):
    import jax

    from ftdo_jax import Gains, TwoLinkArm, simulate, trajectory_metrics
    from ftdo_jax.bounds import fixed_time_bounds
    from ftdo_jax.disturbance import SinusoidForce
    from ftdo_jax.sampled import ControlConfig

    out = tmp_path / "sw"
    rc = main(["sweep", "--sweep", "period", "--periods", "0.001", "0.003", "--delays", "0", "2",
               "1", "--metric", "rmse", "--t-final", "0.3", "--block", "2", "--out", str(out)])
    assert rc == 0
    z = np.load(out / "sweep.npz")
    grid = z["bfttc_ftdo__rmse"]
    assert grid.shape == (3, 2) and np.all(np.isfinite(grid))
    np.testing.assert_allclose(z["periods"], [0.001, 0.003])
    np.testing.assert_array_equal(z["delays"], [0, 2, 1])
    report = json.loads((out / "sweep.json").read_text())
    c = report["controllers"]["bfttc_ftdo"]
    assert report["sweep"] == "period" and c["n_diverged"] == 0
    assert c["largest_stable_period"] == {"0": 0.003, "2": 0.003, "1": 0.003}
    assert "period" not in report["control"]
    assert (out / "sweep_heatmap.png").stat().st_size > 10_000
    # the cell period = dt, no delay, against one simulate with that ControlConfig
    jax.config.update("jax_enable_x64", True)
    b = fixed_time_bounds(Gains())
    tr = simulate(TwoLinkArm(), Gains(), np.array([0.2, 0.2]), np.zeros(2), t_final=0.3,
                  dt=1e-3, control=ControlConfig(period=1e-3), disturbance=SinusoidForce())
    m = trajectory_metrics(tr, tol=1e-3, t_obs=float(b.T4), t_ss=float(b.T5))
    assert abs(grid[0, 0] - float(m.rmse)) <= 1e-10
    assert not np.allclose(grid[1], grid[0])  # two ticks of delay change the run


@pytest.mark.parametrize("argv, needles", [
    (["--periods", "0.0015"], ["periods", "0.0015", "multiple"]),
    (["--delays", "-1"], ["delays", "-1"]),
    (["--delays", "1", "1"], ["delays", "repeats"]),
    (["--q1", "-1", "1", "3"], ["q1", "--sweep q0"]),
    (["--control-period", "0.002"], ["control-period", "--periods"]),
    (["--metric", "speed"], ["--metric", "speed"]),
])
def test_sweep_period_refuses_bad_values(argv, needles, tmp_path, capsys):
    out = tmp_path / "out"
    _refused_in_one_line(["sweep", "--sweep", "period", "--t-final", "0.1", *argv], needles, out,
                         capsys)
    assert main(["sweep", "--periods", "0.001", "--out", str(out)]) == 2
    assert "--sweep period" in capsys.readouterr().err
