"""Nothing the commands do to an input goes unsaid: a rounded chunk size, gains
taken from the defaults, gains per controller, metrics whose window holds no
sample, and the steady-state window of ``ftdo simulate``."""

import json

import numpy as np
import pytest

from ftdo_jax.cli import build_parser, main
from ftdo_jax.gains import Gains, gains_to_dict

#: Gains whose T5 (1.14 s) is well below the paper's (1.745 s).
FAST = {**gains_to_dict(Gains()), "alpha": 30.0, "beta": 8.0, "kappa2": [6.0, 6.0],
        "kappa3": [7.0, 7.0]}


def _err_lines(capsys):
    return [x for x in capsys.readouterr().err.replace("\r", "\n").splitlines()
            if x.startswith("ftdo:")]


def test_chunk_note_says_what_the_chunk_became_and_why():
    from ftdo_jax.study import chunk_note, chunk_plan

    note = chunk_note(512, 4096, 2, 1024, name="--chunk")
    assert note.startswith("--chunk = 512 became 2048 samples per chunk (2 chunk(s))")
    assert "blocks of 1024 samples" in note and "2 device(s)" in note and "\n" not in note
    assert chunk_plan(4096, 512, 2, 1024) == (2048, 2)
    assert chunk_note(2048, 4096, 2, 1024) is None  # run as asked
    assert chunk_note(8192, 4096, 2, 1024) is None  # one chunk of every sample


def test_montecarlo_chunk_is_stated_when_rounded(tmp_path, capsys):
    import jax

    out = tmp_path / "mc"
    rc = main(["montecarlo", "--n", "8", "--t-final", "0.05", "--chunk", "1", "--block", "2",
               "--no-plots", "--out", str(out)])
    assert rc == 0
    n_dev = jax.device_count()
    want = 2 * n_dev
    lines = [x for x in _err_lines(capsys) if "--chunk" in x]
    if want == 1:
        assert not lines
        return
    assert len(lines) == 1 and f"--chunk = 1 became {want} samples per chunk" in lines[0]
    counts = [int(np.load(p)["__count__"]) for p in sorted((out / "chunks" / "bfttc_ftdo")
                                                           .glob("chunk_*.npz"))]
    assert counts[0] == min(want, 8) and sum(counts) == 8


def test_a_gains_file_with_keys_missing_names_them_in_one_warning(tmp_path, capsys):
    part = tmp_path / "part.json"
    part.write_text(json.dumps({"gains": {"k1": 20.0, "alpha": 25.0}}))
    assert main(["bounds", "--gains", str(part)]) == 0
    lines = [x for x in _err_lines(capsys) if "warning" in x]
    assert len(lines) == 1, lines
    assert "does not set k0, beta, kappa1" in lines[0] and "k1," not in lines[0]
    assert "default value from Gains" in lines[0]
    # a complete file (the tuner's gains.json) warns nothing
    full = tmp_path / "gains.json"
    full.write_text(json.dumps({"tuner": "gradient", "gains": gains_to_dict(Gains(k1=20.0))}))
    assert main(["bounds", "--gains", str(full)]) == 0
    assert not [x for x in _err_lines(capsys) if "warning" in x]


def test_the_tuner_writes_complete_gains_files():
    import dataclasses

    from ftdo_jax.config import load_gains_file  # noqa: F401  (the reader of these files)

    assert set(gains_to_dict(Gains())) == {f.name for f in dataclasses.fields(Gains)}


def _loops(argv, tmp_path):
    from ftdo_jax.experiments.montecarlo import resolve_controllers

    args = build_parser().parse_args(["montecarlo", "--out", str(tmp_path / "o"), *argv])
    return resolve_controllers(args, {}, 0.1)


def test_gains_per_controller_from_the_command_line_and_toml(tmp_path):
    from ftdo_jax.controllers import PDGains

    pd = tmp_path / "pd.toml"
    pd.write_text("[gains]\nkp = 50.0\nkd = 14.0\n")
    fast = tmp_path / "fast.json"
    fast.write_text(json.dumps({"gains": FAST}))
    loops = _loops(["--controller", "bfttc_ftdo", "--controller", "ctpd",
                    "--gains", f"ctpd={pd}", "--gains", str(fast)], tmp_path)
    assert loops["ctpd"].gains == PDGains(kp=50.0, kd=14.0)
    assert float(loops["bfttc_ftdo"].gains.alpha) == 30.0
    # NAME=FILE wins over the plain FILE; the plain FILE goes to every other controller
    paper = tmp_path / "paper.json"
    paper.write_text(json.dumps(gains_to_dict(Gains())))
    loops = _loops(["--controller", "bfttc_ftdo", "--controller", "bfttc",
                    "--gains", str(fast), "--gains", f"bfttc={paper}"], tmp_path)
    assert float(loops["bfttc_ftdo"].gains.alpha) == 30.0
    assert float(loops["bfttc"].gains.alpha) == 20.0
    # a table per controller in a TOML file (--gains FILE or --config)
    both = tmp_path / "both.toml"
    both.write_text("[gains]\nalpha = 30.0\n[gains.ctpd]\nkp = 60.0\n")
    for argv in (["--gains", str(both)], ["--config", str(both)]):
        loops = _loops(["--controller", "bfttc_ftdo", "--controller", "ctpd", *argv], tmp_path)
        assert loops["ctpd"].gains == PDGains(kp=60.0), argv
        assert float(loops["bfttc_ftdo"].gains.alpha) == 30.0, argv


@pytest.mark.parametrize("gains, needle", [
    (["nope=FILE"], "names no controller ('nope')"),
    (["nstsmc=FILE"], "names a controller this run does not run"),
    (["ctpd=FILE", "ctpd=FILE"], "gives ctpd a second gains file"),
    (["FILE", "FILE"], "is a second plain gains file"),
])
def test_an_unknown_or_repeated_gains_name_is_refused_in_one_line(gains, needle, tmp_path,
                                                                   capsys):
    pd = tmp_path / "pd.toml"
    pd.write_text("[gains]\nkp = 50.0\nkd = 14.0\n")
    argv = [x for g in gains for x in ("--gains", g.replace("FILE", str(pd)))]
    rc = main(["montecarlo", "--controller", "bfttc_ftdo", "--controller", "ctpd", "--n", "2",
               "--t-final", "0.05", "--out", str(tmp_path / "o"), *argv])
    lines = _err_lines(capsys)
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("ftdo: error: gains"), lines
    assert needle in lines[0], lines
    assert not (tmp_path / "o").exists()


def test_a_toml_table_for_an_unknown_controller_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[gains.nope]\nkp = 1.0\n")
    assert main(["montecarlo", "--config", str(cfg), "--n", "2", "--t-final", "0.05",
                 "--out", str(tmp_path / "o")]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "gains.nope" in lines[0] and "names no controller" in lines[0]


def test_simulate_measures_the_steady_state_from_the_gains_own_t5(tmp_path, capsys):
    from ftdo_jax.bounds import fixed_time_bounds, metric_windows
    from ftdo_jax.gains import gains_from_dict

    gains = gains_from_dict(FAST)
    t4, t5 = float(fixed_time_bounds(gains).T4), float(fixed_time_bounds(gains).T5)
    assert metric_windows(gains) == (t4, t5) and t5 < 1.2
    path = tmp_path / "fast.json"
    path.write_text(json.dumps({"gains": FAST}))
    assert main(["simulate", "--gains", str(path), "--t-final", "1.5", "--json"]) == 0
    cap = capsys.readouterr()
    m = json.loads(cap.out)["metrics"]
    assert m["chattering_ss"] is not None and m["chattering_ss"] > 0
    assert m["rmse_ss"] is not None and "warning" not in cap.err


def test_simulate_reads_nan_windows_as_null_with_one_warning(capsys):
    assert main(["simulate", "--t-final", "0.05", "--json"]) == 0
    cap = capsys.readouterr()
    m = json.loads(cap.out)["metrics"]  # valid JSON: null, never NaN
    assert m["observer_rms"] is None and m["chattering_ss"] is None and m["rmse_ss"] is None
    assert m["rmse"] is not None
    lines = [x for x in cap.err.splitlines() if "warning" in x]
    assert len(lines) == 1 and "observer_rms" in lines[0] and "NaN" in lines[0]
    assert main(["simulate", "--t-final", "0.05"]) == 0
    text = capsys.readouterr().out
    assert "observer_rms" in text and "its window holds no sample" in text
