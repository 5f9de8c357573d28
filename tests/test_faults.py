"""Faults: one writer per output folder, interrupted and resumed tuner and
worst-case search, SIGTERM mid-study, a full disk and a read-only folder.

The tests that run a command end to end (10-45 s each on 2 cores) are marked slow."""

import errno
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import subprocess_environ

from ftdo_jax import interrupt, outdir
from ftdo_jax.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _wait_for(pred, p, timeout=300):
    deadline = time.time() + timeout
    while not pred() and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)
    return pred()


def _held(folder):
    path = folder / outdir.LOCK_NAME
    return lambda: path.is_file() and path.read_text().strip().endswith("}")


def _one_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("ftdo: error:")]
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------- the lock


def test_lock_refuses_a_live_holder_and_takes_over_a_dead_one(tmp_path, capsys):
    folder = tmp_path / "out"
    code = ("import sys, time; from ftdo_jax import outdir; outdir.hold(sys.argv[1], 'holder');"
            "print('held', flush=True); time.sleep(120)")
    p = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE,
                         env=subprocess_environ(PYTHONPATH=ROOT), text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(outdir.FolderBusy, match=f"pid {p.pid} on .*holder"):
            outdir.probe(folder)
        with pytest.raises(outdir.FolderBusy, match="in use by another writer"):
            outdir.hold(folder)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    outdir.probe(folder)  # the holder is dead: free
    outdir.hold(folder, "taker")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "took over the lock" in err and f"pid {p.pid}" in err
    assert json.loads((folder / outdir.LOCK_NAME).read_text())["pid"] == os.getpid()
    outdir.release(folder)
    assert not (folder / outdir.LOCK_NAME).exists()


def test_dead_holder_without_flock_by_pid_and_start_time():
    import socket

    me = {"host": socket.gethostname(), "pid": os.getpid(),
          "proc_start": outdir.proc_start(os.getpid())}
    assert outdir.alive(me)
    if me["proc_start"] is not None:
        assert not outdir.alive({**me, "proc_start": me["proc_start"] + 1})  # pid reused
    assert not outdir.alive({**me, "pid": 2 ** 22 + 12345})  # no such process
    assert outdir.alive({**me, "host": "elsewhere", "pid": 2 ** 22 + 12345})  # cannot tell


@pytest.mark.slow
def test_two_studies_one_folder(tmp_path, capsys):
    """A running study holds its folder: a second study and --resume of the running one are
    refused in one line naming the holder (exit 2); once it is killed (-9), a new writer
    takes the folder over."""
    out = tmp_path / "mc"
    argv = [sys.executable, "-m", "ftdo_jax", "montecarlo", "--n", "64", "--t-final", "60",
            "--chunk", "64", "--block", "64", "--seed", "3", "--no-plots", "--out", str(out)]
    p = subprocess.Popen(argv, env=subprocess_environ(PYTHONPATH=ROOT),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait_for(_held(out), p), "the first study did not take its folder"
        small = ["--n", "2", "--t-final", "0.05", "--chunk", "2", "--block", "2", "--no-plots"]
        assert main(["montecarlo", "--seed", "4", *small, "--out", str(out)]) == 2
        line = _one_line(capsys.readouterr().err)
        assert str(out) in line and f"pid {p.pid}" in line and "montecarlo" in line
        assert main(["montecarlo", "--resume", str(out)]) == 2
        assert f"pid {p.pid}" in _one_line(capsys.readouterr().err)
        assert p.poll() is None
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert main(["montecarlo", "--seed", "4", *small, "--out", str(out)]) == 0
    assert "took over the lock" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["settings"]["seed"] == 4
    assert not (out / outdir.LOCK_NAME).exists()


# --------------------------------------------------------------------------- the tuner

TINY = """
[tune]
train_size = 2
heldout_size = 3
validate_n = 0
eval_every_rollouts = 4
pareto_lambda_range = [1e-6, 1e-2]
[objective]
t_final = 0.05
"""


def _stop_after(monkeypatch, k, signum=signal.SIGINT):
    """Let the k-th stop check (from its first) request a stop, as a signal would."""
    calls = {"n": 0}

    def requested():
        calls["n"] += 1
        if calls["n"] > k:
            interrupt.request(signum)
        return interrupt.received() is not None

    monkeypatch.setattr(interrupt, "requested", requested)


def _untimed(history):
    return [{k: v for k, v in h.items() if k != "seconds"} for h in history]


@pytest.mark.slow
def test_interrupted_tuner_writes_what_it_has_and_resumes_bit_for_bit(tmp_path, monkeypatch,
                                                                     capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    run = ["tune", "--config", str(cfg), "--steps", "6", "--baseline", "none", "--no-progress"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert main([*run, "--out", str(full)]) == 0

    with monkeypatch.context() as m:
        _stop_after(m, 3)
        assert main([*run, "--out", str(part)]) == 130
    err = capsys.readouterr().err
    assert f"ftdo tune --resume {part}" in err
    res = json.loads((part / "result.json").read_text())
    assert res["interrupted"] is True and res["interrupted_by"] == "SIGINT"
    assert (part / "result.md").read_text().startswith("**Interrupted**")
    assert len(json.loads((part / "history.json").read_text())["gradient"]) == 3
    assert "gains" in json.loads((part / "gains.json").read_text())
    assert not (part / outdir.LOCK_NAME).exists()

    assert main(["tune", "--resume", str(part), "--steps", "7"]) == 2  # another run
    assert "conflicts with --resume" in _one_line(capsys.readouterr().err)
    assert main(["tune", "--resume", str(part), "--no-progress"]) == 0
    for name in ("gains.json", "gains_gradient.json"):
        assert (part / name).read_bytes() == (full / name).read_bytes(), name
    a = json.loads((part / "history.json").read_text())["gradient"]
    b = json.loads((full / "history.json").read_text())["gradient"]
    assert len(a) == 6 and _untimed(a) == _untimed(b)
    ra, rb = (json.loads((d / "result.json").read_text()) for d in (part, full))
    assert "interrupted" not in ra
    assert ra["results"]["gradient"]["train"] == rb["results"]["gradient"]["train"]
    assert ra["results"]["gradient"]["heldout"] == rb["results"]["gradient"]["heldout"]
    assert [c[:2] for c in ra["curves"]["gradient"]] == [c[:2] for c in rb["curves"]["gradient"]]


@pytest.mark.slow
def test_interrupted_pareto_marks_its_front_and_resumes(tmp_path, monkeypatch, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "p"
    run = ["tune", "--config", str(cfg), "--pareto", "2", "--steps", "4", "--no-progress"]
    with monkeypatch.context() as m:
        _stop_after(m, 2, signal.SIGTERM)
        assert main([*run, "--out", str(out)]) == 143
    part = json.loads((out / "pareto_result.json").read_text())
    members = len(part["lambda_tau"])  # 2 lambda_tau x each of [tune] pareto_chattering
    assert part["interrupted"] is True and len(part["history"]) == 2 * members
    capsys.readouterr()
    assert main(["tune", "--resume", str(out), "--no-progress"]) == 0
    done = json.loads((out / "pareto_result.json").read_text())
    assert done["interrupted"] is False and len(done["history"]) == 4 * members
    assert _untimed(done["history"])[:2 * members] == _untimed(part["history"])


@pytest.mark.slow
def test_sigint_stops_a_running_tuner_within_seconds(tmp_path):
    """A real SIGINT to `ftdo tune` (a long step budget): it stops at its next step, writes
    gains.json, history.json and result.json (interrupted) and exits 130."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "t"
    argv = [sys.executable, "-m", "ftdo_jax", "tune", "--config", str(cfg), "--steps", "100000",
            "--baseline", "none", "--no-progress", "--out", str(out)]
    p = subprocess.Popen(argv, env=subprocess_environ(PYTHONPATH=ROOT),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ckpt = out / "checkpoint" / "00-gradient.pkl"
    try:
        assert _wait_for(ckpt.is_file, p), "no checkpoint was written"
        t0 = time.time()
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    stopped_s = time.time() - t0
    assert rc == 130, p.stderr.read()
    assert stopped_s < 30  # stopping, then the held-out score and the files
    res = json.loads((out / "result.json").read_text())
    assert res["interrupted"] is True and "gains" in res["results"]["gradient"]
    assert json.loads((out / "history.json").read_text())["gradient"]


# --------------------------------------------------------------------------- worst case


@pytest.mark.slow
def test_interrupted_worst_case_writes_partial_results_and_resumes(tmp_path, monkeypatch,
                                                                  capsys):
    run = ["worst-case", "--starts", "2", "--steps", "4", "--t-final", "0.05"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert main([*run, "--out", str(full)]) == 0
    with monkeypatch.context() as m:
        _stop_after(m, 2, signal.SIGTERM)
        assert main([*run, "--out", str(part)]) == 143
    assert f"ftdo worst-case --resume {part}" in capsys.readouterr().err
    res = json.loads((part / "worst_case.json").read_text())
    assert res["interrupted"] is True and res["steps_done"] == 2 and len(res["history"]) == 2
    assert res["monte_carlo"] is None and res["worst_found"] is not None
    assert main(["worst-case", "--resume", str(part)]) == 0
    a, b = (json.loads((d / "worst_case.json").read_text()) for d in (part, full))
    for k in ("found", "history", "monte_carlo", "start_values", "worst_found"):
        assert a[k] == b[k], k
    assert "interrupted" not in a


# --------------------------------------------------------------------------- studies


@pytest.mark.slow
def test_sigterm_mid_study_exits_143_and_resumes_bit_identically(tmp_path):
    out = tmp_path / "mc"
    argv = [sys.executable, "-m", "ftdo_jax", "montecarlo", "--n", "40", "--t-final", "1.0",
            "--chunk", "2", "--block", "1", "--seed", "3", "--no-plots", "--out", str(out)]
    p = subprocess.Popen(argv, env=subprocess_environ(PYTHONPATH=ROOT),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    chunks = out / "chunks" / "bfttc_ftdo"
    try:
        _wait_for(lambda: bool(list(chunks.glob("chunk_*.npz"))), p)
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    if (out / "summary.json").exists():
        pytest.skip("the study finished before it could be stopped")
    assert rc == 143 and "interrupted" in p.stderr.read()
    assert not (out / outdir.LOCK_NAME).exists()  # released on SIGTERM
    n_done = len(list(chunks.glob("chunk_*.npz")))
    assert n_done >= 1 and not list(chunks.glob(".*.tmp"))
    assert main(["montecarlo", "--resume", str(out)]) == 0
    resumed = json.loads((out / "summary.json").read_text())
    assert resumed["controllers"]["bfttc_ftdo"]["n_computed"] == 40 - 2 * n_done
    full = tmp_path / "full"
    assert main([*argv[3:-1], str(full)]) == 0
    a, b = np.load(out / "samples.npz"), np.load(full / "samples.npz")
    for k in b.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_full_disk_is_one_line_and_keeps_the_finished_chunks(tmp_path, monkeypatch, capsys):
    import ftdo_jax.study as study

    out = tmp_path / "mc"
    run = ["montecarlo", "--n", "6", "--t-final", "0.05", "--chunk", "2", "--block", "2",
           "--seed", "1", "--no-plots", "--out", str(out)]
    real, count = study.atomic_write, {"n": 0}

    def full_disk(path, data):
        if path.name.startswith("chunk_"):
            count["n"] += 1
            if count["n"] == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, data)

    with monkeypatch.context() as m:
        m.setattr(study, "atomic_write", full_disk)
        assert main(run) == 2
    line = _one_line(capsys.readouterr().err)
    assert "No space left on device" in line and "chunk_00001.npz" in line
    chunks = out / "chunks" / "bfttc_ftdo"
    assert [c.name for c in sorted(chunks.glob("chunk_*.npz"))] == ["chunk_00000.npz"]
    assert not list(chunks.glob(".*.tmp")) and not (out / outdir.LOCK_NAME).exists()
    done = int(np.load(chunks / "chunk_00000.npz")["__count__"])
    assert main(["montecarlo", "--resume", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["controllers"]["bfttc_ftdo"]["n_computed"] == 6 - done  # the chunk was kept


def test_full_disk_on_a_real_small_filesystem(tmp_path, capsys):
    """Where this process may mount a tmpfs (root): a 1 MiB file system, filled."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        fd = os.open(mnt / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"\0" * 4096)
        except OSError:
            pass
        finally:
            os.close(fd)
        rc = main(["montecarlo", "--n", "2", "--t-final", "0.05", "--chunk", "2", "--block",
                   "2", "--no-plots", "--out", str(mnt / "mc")])
        assert rc == 2
        assert "No space left on device" in _one_line(capsys.readouterr().err)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_read_only_output_folder_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ro"
    out.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if os.path.realpath(p) ==
                        str(out.resolve()) and mode & os.W_OK else real(p, mode, **kw))
    for argv in (["montecarlo", "--n", "2", "--t-final", "0.05"],
                 ["worst-case", "--starts", "1", "--steps", "1", "--t-final", "0.05"],
                 ["tune", "--steps", "1"]):
        assert main([*argv, "--out", str(out)]) == 2, argv
        assert "is not writable" in _one_line(capsys.readouterr().err), argv
    assert list(out.iterdir()) == []
    monkeypatch.undo()
    mnt = tmp_path / "romnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(mnt)],
                      capture_output=True).returncode:
        return  # no real read-only file system here
    try:
        assert main(["montecarlo", "--n", "2", "--t-final", "0.05", "--out", str(mnt)]) == 2
        assert "is not writable" in _one_line(capsys.readouterr().err)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
