"""ftdo plot redraws saved runs of every kind; the sweep heatmap is auto-scaled
with T5 as a contour; the compiling note appears only for slow first calls."""

import io
import json
import time

import numpy as np
import pytest
from ftdo_jax.experiments import replot
from ftdo_jax.experiments.study_plots import heatmap_figure

from ftdo_jax.cli import main
from ftdo_jax.progress import CompileNotice, compiling, progress_callback


def _trajectory(path):
    t = np.linspace(0, 1, 101)
    q = np.stack([np.sin(t), np.cos(t)], 1)
    np.savez(path, t=t, q=q + 0.1 * np.exp(-10 * t)[:, None], dq=q, q_ref=q, tau=q,
             omega=q, omega_hat=q)


def _study(d):
    d.mkdir()
    n = 20
    conv = np.linspace(0.2, 0.4, n)
    conv[3] = np.inf
    np.savez(d / "samples.npz", bfttc_ftdo__convergence_time=conv,
             bfttc_ftdo__diverged=np.zeros(n, bool))
    (d / "summary.json").write_text(json.dumps({"settings": {"n": n, "t_final": 1.0},
                                                "bounds": {"T5": 1.745},
                                                "controllers": {"bfttc_ftdo": {}}}))


def _sweep(d, grid):
    d.mkdir()
    q1, q2 = np.linspace(-1, 1, grid.shape[1]), np.linspace(-1, 1, grid.shape[0])
    np.savez(d / "sweep.npz", q1=q1, q2=q2, bfttc_ftdo__convergence_time=grid)
    (d / "sweep.json").write_text(json.dumps({"t_final": 3.0, "dq0": [0.0, 0.0],
                                              "bounds": {"T5": 1.745},
                                              "controllers": {"bfttc_ftdo": {}}}))


def _tuning(d):
    d.mkdir()
    (d / "result.json").write_text(json.dumps({
        "results": {"paper": {"heldout": {"cost": 0.05}}},
        "curves": {"gradient": [[0, 0.05], [8, 0.045], [16, 0.041]],
                   "random": [[0, 0.05], [10, 0.048]]}}))


@pytest.mark.parametrize("fmt", [".png", ".svg", ".pdf"])
def test_plot_redraws_every_kind_of_saved_run(tmp_path, fmt, capsys):
    _trajectory(tmp_path / "traj.npz")
    _study(tmp_path / "mc")
    _sweep(tmp_path / "sw", np.linspace(0.2, 0.3, 12).reshape(3, 4))
    _tuning(tmp_path / "tune")
    heads = {".png": b"\x89PNG", ".svg": b"<?xml", ".pdf": b"%PDF"}
    for name, kind in (("traj.npz", "trajectory"), ("mc", "study"), ("sw", "sweep"),
                       ("tune", "tuning")):
        src = tmp_path / name
        assert replot.kind_of(src) == kind
        out = tmp_path / f"{kind}{fmt}"
        assert main(["plot", str(src), "--out", str(out)]) == 0
        assert out.read_bytes()[:5].startswith(heads[fmt]), kind
        assert f"wrote {out}" in capsys.readouterr().out
    assert main(["plot", str(tmp_path / "traj.npz")]) == 0  # default: beside the input
    assert (tmp_path / "traj.png").is_file()


def test_plot_refuses_what_it_cannot_draw(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    for argv, field in ((["plot", str(tmp_path / "missing.npz")], "path"),
                        (["plot", str(tmp_path / "empty")], "path"),
                        (["plot", str(tmp_path / "other.npz")], "path"),
                        (["plot", str(tmp_path / "other.npz"), "--out", "x.jpg"], "out")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"ftdo: error: {field} = "), err


def _heatmap_axes(monkeypatch, grid, t5):
    import matplotlib.axes

    seen = {}
    orig_mesh, orig_contour = matplotlib.axes.Axes.pcolormesh, matplotlib.axes.Axes.contour

    def mesh(self, *a, **kw):
        if "vmin" in kw:
            seen["clim"] = (kw["vmin"], kw["vmax"])
        return orig_mesh(self, *a, **kw)

    def contour(self, *a, **kw):
        seen["levels"] = list(kw["levels"])
        return orig_contour(self, *a, **kw)

    monkeypatch.setattr(matplotlib.axes.Axes, "pcolormesh", mesh)
    monkeypatch.setattr(matplotlib.axes.Axes, "contour", contour)
    q1, q2 = np.linspace(-1, 1, grid.shape[1]), np.linspace(-1, 1, grid.shape[0])
    return seen, q1, q2


def test_heatmap_scales_to_the_data_and_draws_t5_as_a_contour(tmp_path, monkeypatch):
    grid = np.linspace(0.29, 0.33, 20).reshape(4, 5)
    seen, q1, q2 = _heatmap_axes(monkeypatch, grid, 1.745)
    heatmap_figure(q1, q2, {"c": grid}, tmp_path / "a.png", t5=1.745, t_final=3.0)
    assert seen["clim"] == pytest.approx((0.29, 0.33))  # not 0 … T5: the cells differ in colour
    assert "levels" not in seen  # every cell is below T5: no contour to draw
    grid2 = np.linspace(1.0, 2.5, 20).reshape(4, 5)
    grid2[0, 0] = np.inf
    seen, q1, q2 = _heatmap_axes(monkeypatch, grid2, 1.745)
    heatmap_figure(q1, q2, {"c": grid2}, tmp_path / "b.png", t5=1.745, t_final=3.0)
    assert seen["levels"] == [1.745]


def test_compiling_note_only_for_slow_first_calls():
    buf = io.StringIO()
    with compiling("x", delay=0.05, stream=buf):
        pass
    time.sleep(0.1)
    assert buf.getvalue() == ""
    with compiling("the thing", delay=0.05, stream=buf):
        time.sleep(0.3)
    assert buf.getvalue().strip() == "ftdo: compiling the thing (once per shape)…"
    buf2 = io.StringIO()
    note = CompileNotice("y", delay=0.05, stream=buf2).start()
    note.stop()
    time.sleep(0.1)
    assert buf2.getvalue() == ""


def test_progress_argument_of_a_study():
    assert progress_callback(None, 10) is None
    got = []
    cb = got.append
    assert progress_callback(cb, 10) is cb
    bar = progress_callback(True, 3)
    bar(2)
    bar(1)
    assert bar.bar.n == 3
    from ftdo_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="progress"):
        progress_callback("yes", 3)
