"""Two processes on this machine (coordinator on 127.0.0.1) run the same study as one,
bit for bit: ``ftdo montecarlo --coordinator HOST:PORT --num-processes 2 --process-id I``."""

import json
import socket
import subprocess
import sys

import numpy as np
import pytest
from conftest import subprocess_environ

from ftdo_jax.cli import main

ARGS = ["montecarlo", "--n", "24", "--t-final", "0.02", "--chunk", "8", "--block", "4",
        "--no-plots"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ftdo(args, devices: int):
    env = subprocess_environ(host_devices=devices, JAX_PLATFORMS="cpu")
    return subprocess.Popen([sys.executable, "-m", "ftdo_jax", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _without_timings(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in ("wall_s", "devices")}
    out["controllers"] = {name: {k: v for k, v in c.items()
                                 if k not in ("wall_s", "samples_per_s")}
                          for name, c in summary["controllers"].items()}
    return out


@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
    multi, single = tmp_path / "multi", tmp_path / "single"
    # the one-process study first, in this process: its block program reaches the two
    # processes through the persistent compilation cache
    assert main([*ARGS, "--out", str(single)]) == 0
    port = _free_port()
    procs = [_ftdo([*ARGS, "--out", str(multi), "--coordinator", f"127.0.0.1:{port}",
                    "--num-processes", "2", "--process-id", str(i)], devices=1) for i in (0, 1)]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    assert "process 1 of 2: done" in outs[1][0]
    a, b = np.load(multi / "samples.npz"), np.load(single / "samples.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    sa = json.loads((multi / "summary.json").read_text())
    sb = json.loads((single / "summary.json").read_text())
    assert sa["devices"]["processes"] == 2 and sb["devices"]["processes"] == 1
    assert _without_timings(sa) == _without_timings(sb)


def test_partial_process_flags_are_refused(capsys):
    assert main(["montecarlo", "--n", "4", "--coordinator", "127.0.0.1:1234"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--num-processes" in err[0]
