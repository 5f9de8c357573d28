"""Fingerprints of the two reference runs, to show that a change of the code
changes no bit of what ``ftdo reproduce`` and a study write.

    python -m ftdo_jax.experiments.fingerprint --out DIR       # run both, write DIR/fingerprint.json
    python -m ftdo_jax.experiments.fingerprint --compare A B   # two fingerprint.json files or DIRs

The runs are those a refactoring must keep bit for bit:

- ``ftdo reproduce --no-plots`` (the paper's cases over 40 s): the SHA-256 of
  every value of ``metrics.json`` (by its JSON path) but the wall-clock
  ``timing_s``;
- ``ftdo montecarlo --n 4096 --t-final 2 --seed 7 --no-plots``: the SHA-256 of
  every array of ``samples.npz`` (per-sample metrics and scenario parameters).

Each run is a child process of the ``ftdo`` of this interpreter, so the
fingerprint belongs to the installed code. ``--compare`` names every entry
that differs and exits 1; entries on one side only (a metric added or
removed) are listed apart, and only a removed one fails the comparison.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

#: The two reference runs: name -> ftdo arguments (the output folder is added).
RUNS = {
    "reproduce": ["reproduce", "--no-plots"],
    "montecarlo": ["montecarlo", "--n", "4096", "--t-final", "2", "--seed", "7", "--no-plots"],
}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_fingerprint(run: str, folder: Path) -> dict:
    """{entry: sha256} of one run's output folder."""
    if run == "reproduce":
        metrics = json.loads((folder / "metrics.json").read_text())
        metrics.pop("timing_s", None)  # wall-clock seconds, not results
        return {f"reproduce/{path}": _sha(json.dumps(v).encode())
                for path, v in _leaves(metrics, "metrics.json")}
    with np.load(folder / "samples.npz", allow_pickle=False) as z:
        return {f"montecarlo/{k}": _sha(np.ascontiguousarray(z[k]).tobytes() + str(z[k].dtype)
                                        .encode() + str(z[k].shape).encode())
                for k in sorted(z.files)}


def _leaves(obj, path):
    """(JSON path, value) of every leaf of a JSON document (lists are leaves)."""
    if isinstance(obj, dict):
        for k in sorted(obj):
            yield from _leaves(obj[k], f"{path}/{k}")
    else:
        yield path, obj


def fingerprint(out: Path) -> dict:
    """Run both reference runs into ``out`` and return their fingerprint."""
    result = {}
    for run, argv in RUNS.items():
        folder = out / run
        cmd = [sys.executable, "-m", "ftdo_jax", *argv, "--out", str(folder)]
        print("$", " ".join(cmd[2:]), file=sys.stderr)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        result.update(file_fingerprint(run, folder))
    return result


def _load(path: Path) -> dict:
    path = path / "fingerprint.json" if path.is_dir() else path
    return json.loads(path.read_text())


def compare(a: dict, b: dict) -> list[str]:
    """The entries of both that differ, and those of ``a`` missing from ``b``."""
    return sorted(k for k in a if a[k] != b.get(k))


def added(a: dict, b: dict) -> list[str]:
    """The entries of ``b`` that ``a`` does not have."""
    return sorted(set(b) - set(a))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ftdo_jax.experiments.fingerprint",
                                description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", type=Path, metavar="DIR", help="run both and write DIR/fingerprint.json")
    g.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"),
                   help="compare two fingerprint.json files (or the folders holding them)")
    args = p.parse_args(argv)
    if args.compare:
        a, b = _load(args.compare[0]), _load(args.compare[1])
        diff, new = compare(a, b), added(a, b)
        for k in diff:
            print(f"differs: {k}")
        for k in new:
            print(f"only in {args.compare[1]}: {k}")
        print(f"bit-identical ({len(a)} entries)" if not diff
              else f"{len(diff)} of {len(a)} entries differ")
        return 1 if diff else 0
    args.out.mkdir(parents=True, exist_ok=True)
    fp = fingerprint(args.out)
    (args.out / "fingerprint.json").write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")
    print(f"wrote {args.out / 'fingerprint.json'} ({len(fp)} entries)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
