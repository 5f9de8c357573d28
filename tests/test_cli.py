"""The ftdo command: output, files, and one clear line with exit 2 for bad input."""

import json

import numpy as np
import pytest

from ftdo_jax.cli import main


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


BAD_CONFIGS = [
    ("[gains]\nm = 8\n", "gains.m = 8: must be a positive odd integer"),
    ("[gains]\nn = -13\n", "gains.n = -13: must be a positive odd integer"),
    ("[gains]\nm = 13\nn = 9\n", "gains.m = 13: must be smaller than gains.n = 9"),
    ("[gains]\nalpha1 = 1.2\n", "gains.alpha1 = 1.2: must lie in (0, 1)"),
    ("[gains]\nbeta1 = 1.0\n", "gains.beta1 = 1.0: must be > 1"),
    ("[gains]\nk1 = -15\n", "gains.k1 = -15.0: must be > 0"),
    ("[gains]\nkappa4 = [100, 0]\n", "gains.kappa4 = (100.0, 0.0): must be > 0"),
    ("[gains]\nzeta = 1\n", "gains.zeta = 1: unknown key"),
    ("[simulation]\nspeed = 3\n", "simulation.speed = 3: unknown key"),
    ("[plant]\nm1 = 3\n", "plant = {'m1': 3}: unknown table"),
    ("[arm]\nm1 = -2\n", "arm.m1 = -2: must be a finite number > 0"),
    ("[simulation\nt_final = 1\n", "is not valid TOML"),
    ("[disturbance]\nkind = 'gust'\n", "disturbance.kind = 'gust': unknown"),
]


@pytest.mark.parametrize("text,message", BAD_CONFIGS)
def test_bad_config_one_line_exit_2(tmp_path, capsys, text, message):
    rc, out, err = run(capsys, "simulate", "--config", write(tmp_path, text), "--t-final", "0.01")
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("argv,message", [
    (("--dt", "0"), "dt = 0.0: must be a finite number > 0"),
    (("--dt=-1e-3",), "dt = -0.001: must be a finite number > 0"),
    (("--t-final", "0"), "t_final = 0.0: must be a finite number > 0"),
    (("--q0", "0.2"), "q0 = [0.2]: must have one value per joint (2)"),
    (("--q0", "0.1", "0.2", "0.3"), "q0 = [0.1, 0.2, 0.3]: must have one value per joint (2)"),
    (("--controller", "pid"), "controller = 'pid': unknown; allowed: bfttc_ftdo"),
    (("--dt", "0.01"), "use dt <= 0.00221"),
    (("--eps=-1",), "eps = -1.0: must be a finite number >= 0"),
    (("--config", "/nonexistent.toml"), "config = '/nonexistent.toml': file not found"),
])
def test_bad_options_one_line_exit_2(capsys, argv, message):
    rc, out, err = run(capsys, "simulate", "--t-final", "0.5", *argv)
    assert rc == 2
    assert message in err, err
    assert err.count("\n") == 1


def test_simulate_prints_metrics_and_writes_npz_and_plot(tmp_path, capsys):
    out_file = tmp_path / "traj.npz"
    rc, out, err = run(capsys, "simulate", "--controller", "bfttc_ftdo", "--q0", "0.2", "0.2",
                       "--t-final", "2", "--dt", "1e-3", "--eps", "0", "--out", str(out_file),
                       "--plot")
    assert rc == 0, err
    assert "convergence_time" in out and "within T5" in out
    data = np.load(out_file)
    assert set(data.files) == {"t", "q", "dq", "q_ref", "tau", "omega", "omega_hat"}
    assert data["q"].shape == (2001, 2)
    assert (tmp_path / "traj.png").stat().st_size > 10_000


def test_simulate_json_and_config(tmp_path, capsys):
    cfg = write(tmp_path, "[simulation]\nt_final = 1.0\nq0 = [0.4, 0.4]\n[gains]\nk1 = 20\n")
    rc, out, err = run(capsys, "simulate", "--config", cfg, "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["t_final"] == 1.0 and r["metrics"]["convergence_time"] < r["bounds"]["T5"]


def test_float32(capsys):
    rc, out, err = run(capsys, "simulate", "--t-final", "0.5", "--dtype", "float32", "--json")
    import jax

    jax.config.update("jax_enable_x64", True)  # restore the suite's setting
    assert rc == 0, err
    assert json.loads(out)["dtype"] == "float32"


def test_diverged_run_reported_exit_1(tmp_path, capsys):
    # a PD gain far beyond RK4's stability limit at dt = 1 ms
    cfg = write(tmp_path, "[simulation]\ncontroller = 'ctpd'\n[gains]\nkp = 1e8\nkd = 2e4\n")
    rc, out, err = run(capsys, "simulate", "--config", cfg, "--t-final", "0.5")
    assert rc == 1
    assert "diverged at t =" in err and "DIVERGED" in out


def test_bounds_json(capsys):
    rc, out, err = run(capsys, "bounds", "--json")
    assert rc == 0
    b = json.loads(out)
    assert b["T3"] == pytest.approx(0.886, abs=1e-3) and b["T5"] == pytest.approx(1.745, abs=1e-3)


def test_gains_file_roundtrip(tmp_path, capsys):
    from ftdo_jax import Gains, gains_to_dict

    p = tmp_path / "gains.json"
    p.write_text(json.dumps({"gains": gains_to_dict(Gains(alpha=10.0))}))
    rc, out, err = run(capsys, "bounds", "--gains", str(p), "--json")
    assert rc == 0
    assert json.loads(out)["T3"] == pytest.approx(13 / 4 * (0.1 + 2 ** (4 / 26) / 5))


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "simulate" in capsys.readouterr().out


def test_controller_specific_gains_validated(tmp_path, capsys):
    cfg = write(tmp_path, "[simulation]\ncontroller = 'nstsmc'\n[gains]\nk4 = -1\n")
    rc, out, err = run(capsys, "simulate", "--config", cfg, "--t-final", "0.1")
    assert rc == 2 and "gains.k4 = -1.0: must be > 0" in err
