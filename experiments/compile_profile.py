"""Where a test run's time goes: XLA compiles per test and per program.

A pytest plugin and its report. Run the suite with it, then read the report::

    pytest -p ftdo_jax.experiments.compile_profile
    python -m ftdo_jax.experiments.compile_profile

Each test process (every xdist worker) writes ``compile_profile_<worker>.json``
into ``$FTDO_COMPILE_PROFILE_DIR`` (default: the current folder): per test, its
wall and CPU seconds and the seconds of each JAX compile phase (tracing,
lowering, XLA backend compile, cache loads), and the XLA compiles it started,
by program name. Compiles in subprocesses (the CLI and multi-device tests) are
not seen. With a cold compilation cache (a new ``JAX_COMPILATION_CACHE_DIR``)
this shows what a first run compiles; with a warm one, what is left.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import time

import pytest

_CURRENT = {"test": None}
_PHASES = collections.defaultdict(lambda: collections.defaultdict(float))
_PROGRAMS = collections.defaultdict(list)


def _on_duration(event: str, duration: float, **kwargs) -> None:
    _PHASES[_CURRENT["test"]][event] += duration
    if event.endswith("backend_compile_duration"):
        _PROGRAMS[_CURRENT["test"]].append((kwargs.get("fun_name"), duration))


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _CURRENT["test"] = item.nodeid
    wall, cpu = time.perf_counter(), time.process_time()
    yield
    _PHASES[item.nodeid]["wall"] += time.perf_counter() - wall
    _PHASES[item.nodeid]["cpu"] += time.process_time() - cpu
    _CURRENT["test"] = None


def pytest_sessionfinish(session):
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    folder = os.environ.get("FTDO_COMPILE_PROFILE_DIR", ".")
    with open(os.path.join(folder, f"compile_profile_{worker}.json"), "w") as fh:
        json.dump({"phases": {str(k): dict(v) for k, v in _PHASES.items()},
                   "programs": {str(k): v for k, v in _PROGRAMS.items()}}, fh)


def report(folder: str = ".", top: int = 25) -> str:
    """The totals of every ``compile_profile_*.json`` in ``folder``: seconds per
    compile phase, XLA compile seconds and counts per program, and the tests
    with the most wall time."""
    phases, programs = {}, {}
    for path in sorted(glob.glob(os.path.join(folder, "compile_profile_*.json"))):
        with open(path) as fh:
            data = json.load(fh)
        phases.update(data["phases"])
        programs.update(data["programs"])
    if not phases:
        return f"no compile_profile_*.json in {folder}"
    totals = collections.Counter()
    for p in phases.values():
        totals.update(p)
    by_program = collections.defaultdict(lambda: [0, 0.0])
    for runs in programs.values():
        for name, seconds in runs:
            by_program[name][0] += 1
            by_program[name][1] += seconds
    lines = ["seconds summed over the test processes:"]
    lines += [f"  {v:8.1f}  {k}" for k, v in totals.most_common()]
    lines.append(f"XLA compiles by program (top {top}): seconds, count")
    for name, (count, seconds) in sorted(by_program.items(), key=lambda x: -x[1][1])[:top]:
        lines.append(f"  {seconds:8.1f} {count:5d}  {name}")
    lines.append(f"tests by wall time (top {top}): wall, XLA compile seconds")
    backend = "/jax/core/compile/backend_compile_duration"
    for test, p in sorted(phases.items(), key=lambda x: -x[1].get("wall", 0.0))[:top]:
        lines.append(f"  {p.get('wall', 0.0):7.1f} {p.get(backend, 0.0):7.1f}  {test}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Summarise the compile_profile_*.json files that "
                                            "pytest -p ftdo_jax.experiments.compile_profile wrote.")
    p.add_argument("folder", nargs="?", default=os.environ.get("FTDO_COMPILE_PROFILE_DIR", "."))
    p.add_argument("--top", type=int, default=25, help="rows per table (default 25)")
    args = p.parse_args(argv)
    print(report(args.folder, args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
