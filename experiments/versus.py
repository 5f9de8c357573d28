"""This install of ftdo-jax against another one, side by side: the main rows of
``ftdo bench`` under two Python interpreters, alternating fresh processes.

    python -m ftdo_jax.experiments.versus --other /path/to/other/venv/bin/python [--rounds 3]

To compare a change with the code before it, install the earlier commit into
a second virtual environment (``pip install /path/to/checkout``) and pass its
interpreter. Each round runs, for each interpreter in turn (the order
alternates from round to round), one child process with the one-device
settings of ``ftdo tune`` (the batched rollout, ``simulate``'s forward and
gradient programs, the tuner's objective and step) and one with a host
device per core, as ``ftdo montecarlo`` runs (the study rows). Each row is
``ftdo bench``'s own measurement (:mod:`ftdo_jax.experiments.bench`), so both
sides time the same thing. The report gives, per row, the median CPU ns per
sample-step of each side and the median over rounds of the per-round ratio
this/other, which a change of the machine's speed between rounds does not move.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

_ONE_DEVICE = r"""
import json, sys
from ftdo_jax.experiments import bench
rows = [bench.bench_jax("float64", 4096, 0.25, 3)]
rows += bench.bench_simulate_gradient(0.5, 3)
rows += bench.bench_tune_step(3, reverse=False, options=True)
print("ROWS " + json.dumps(rows))
"""

_STUDY = r"""
import json, sys
from ftdo_jax.experiments import bench
from ftdo_jax.planar import default_planar_arm
rows = [bench.bench_study("study", 4096, 0.5),
        bench.bench_study("study_nominal", 4096, 0.5, families=("sinusoid", "initial_state")),
        bench.bench_study("planar3", 4096, 0.5, arm=default_planar_arm(3))]
print("ROWS " + json.dumps(rows))
"""

_HLO = r"""
import collections, json, re
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from ftdo_jax import Gains, TwoLinkArm
from ftdo_jax._pytree import as_arrays
from ftdo_jax.batch import make_batch_rollout
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.reference import as_reference
from ftdo_jax.scenarios import ScenarioConfig
from ftdo_jax.study import DrawSource, LoopSpec, loop_values, make_block_fn

def count(compiled):
    ops = collections.Counter(m.group(1) for m in
                              re.finditer(r"=\s*\S+\s+([a-z\-]+)\(", compiled.as_text()))
    return {"instructions": sum(ops.values()), "fusions": ops["fusion"]}

f64 = jnp.float64
arm, gains = as_arrays(TwoLinkArm(), f64), as_arrays(Gains(), f64)
ref, dist = as_arrays(as_reference(None), f64), as_arrays(as_disturbance(None), f64)
spec = LoopSpec(t_final=0.5, dt=1e-3, eps=1e-4)
block = make_block_fn(DrawSource(ScenarioConfig()), spec)
idx = jnp.arange(1024, dtype=jnp.uint32)
out = {"study": count(block.lower(idx, (jax.random.PRNGKey(0), arm), gains, arm, ref,
                                  loop_values(spec, f64)).compile())}
run = jax.jit(make_batch_rollout(dt=1e-3, n_steps=250, model_is_plant=True, checkpoint=False))
q0 = jnp.zeros((4096, 2)) + 0.2
out["jax"] = count(run.lower(arm, arm, gains, ref, dist, q0, jnp.zeros_like(q0)).compile())
print("ROWS " + json.dumps(out))
"""

#: The rows compared (``impl`` of ``ftdo bench``'s records).
ROWS = ("jax", "simulate_forward", "simulate_grad", "tune_forward", "tune_step", "study",
        "study_nominal", "planar3")


def _environs() -> tuple[dict, dict]:
    from ftdo_jax.experiments.bench import one_device_environ

    from ftdo_jax.runtime import without_flags

    one = one_device_environ()
    study = dict(os.environ)
    study.pop("NPROC", None)
    flags = without_flags(study.get("XLA_FLAGS", ""), "xla_force_host_platform_device_count")
    study["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={os.cpu_count()}"
                          ).strip()
    return one, study


def _child(python: str, code: str, env: dict) -> list[dict]:
    p = subprocess.run([python, "-c", code], env=env, stdout=subprocess.PIPE, text=True,
                       cwd="/", check=False)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("ROWS ")]
    if p.returncode != 0 or not lines:
        raise SystemExit(f"versus: {python} failed (exit status {p.returncode})")
    return json.loads(lines[-1][5:])


def measure(pythons: dict, rounds: int, log=print) -> dict:
    """{side: {row: [cpu ns per sample-step, per round]}} of every interpreter."""
    one, study = _environs()
    out = {side: {r: [] for r in ROWS} for side in pythons}
    sides = list(pythons)
    for k in range(rounds):
        for side in (sides if k % 2 == 0 else sides[::-1]):
            for code, env in ((_ONE_DEVICE, one), (_STUDY, study)):
                for row in _child(pythons[side], code, env):
                    if row["impl"] in out[side]:
                        out[side][row["impl"]].append(row["cpu_ns_per_step"])
            log(f"round {k + 1}/{rounds}: {side} done")
    return out


def report(times: dict) -> dict:
    this, other = times["this"], times["other"]
    rows = {}
    for r in ROWS:
        a, b = this[r], other[r]
        if not a or not b:
            continue
        rows[r] = {"this_cpu_ns": statistics.median(a), "other_cpu_ns": statistics.median(b),
                   "ratio": statistics.median(x / y for x, y in zip(a, b, strict=True)),
                   "ratios": [x / y for x, y in zip(a, b, strict=True)]}
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ftdo_jax.experiments.versus",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--other", required=True, metavar="PYTHON",
                   help="the interpreter of the other install")
    p.add_argument("--rounds", type=int, default=3, help="rounds (default 3)")
    p.add_argument("--out", metavar="FILE.json", help="also write the report as JSON")
    p.add_argument("--hlo", action="store_true",
                   help="instead, count the instructions and fusions of the compiled study "
                        "block and batched rollout under each interpreter (no timing)")
    args = p.parse_args(argv)
    if args.rounds < 1:
        print(f"versus: error: rounds: {args.rounds}; allowed: an integer >= 1", file=sys.stderr)
        return 2
    if not os.access(args.other, os.X_OK):
        print(f"versus: error: other: {args.other!r} is not an executable interpreter",
              file=sys.stderr)
        return 2
    if args.hlo:
        one, _ = _environs()
        counts = {side: _child(py, _HLO, one) for side, py in
                  (("this", sys.executable), ("other", args.other))}
        print(f"{'program':<10} {'this':>22} {'other':>22}")
        for prog in counts["this"]:
            a, b = counts["this"][prog], counts["other"][prog]
            print(f"{prog:<10} {a['instructions']:>9} ops {a['fusions']:>4} fus."
                  f" {b['instructions']:>9} ops {b['fusions']:>4} fus.")
        return 0
    from ftdo_jax.experiments.bench import machine_info

    times = measure({"this": sys.executable, "other": args.other}, args.rounds,
                    log=lambda s: print(s, file=sys.stderr, flush=True))
    rows = report(times)
    print(f"{'row':<18} {'this CPU ns':>12} {'other CPU ns':>13} {'this/other':>11}")
    for r, v in rows.items():
        print(f"{r:<18} {v['this_cpu_ns']:12.0f} {v['other_cpu_ns']:13.0f} {v['ratio']:11.3f}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"machine": machine_info(), "rounds": args.rounds, "rows": rows}, fh,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
