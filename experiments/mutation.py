"""Mutation testing of the equation modules with mutmut (docs/mutation.md).

    python experiments/mutation.py [--scratch DIR] [--venv DIR] [--max-children N]

Never touches the working tree: it copies the repository's files (tracked and
untracked, not ignored) to ``--scratch``, makes a virtual environment with the
library's dependencies and mutmut at ``--venv`` (the library itself is not
installed there: mutmut puts its mutated copy first on ``sys.path``), writes
the mutmut settings below into the copy's pyproject.toml, and runs
``mutmut run`` there. Then it prints, per module, the number of mutants and how
many were killed, survived, timed out or reached by no test, and writes them
with the name of every surviving mutant to ``<scratch>/mutation-summary.json``;
``mutmut show NAME`` (run in the copy, with the venv's mutmut) prints a
mutant's diff.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

# ---------------------------------------------------------------- settings
#: The modules that implement the paper's equations.
EQUATION_MODULES = [
    "ftdo_jax/powers.py", "ftdo_jax/arm.py", "ftdo_jax/planar.py", "ftdo_jax/observer.py",
    "ftdo_jax/controllers/bfttc.py", "ftdo_jax/controllers/ctpd.py",
    "ftdo_jax/controllers/nstsmc.py", "ftdo_jax/controllers/nstsmc_rate.py",
    "ftdo_jax/bounds.py", "ftdo_jax/metrics.py", "ftdo_jax/online.py",
]
#: The test command: the equation tests and the quick tests of those modules.
TESTS = [
    "tests/test_equations.py", "tests/test_powers.py", "tests/test_arm.py",
    "tests/test_planar.py", "tests/test_bounds.py", "tests/test_metrics.py",
    "tests/test_nstsmc.py", "tests/test_nstsmc_rate.py",
]
#: Functions left unmutated, with the reason (docs/mutation.md): input checks and
#: config parsing (covered by tests/test_hostile.py and the config tests, not by
#: the equation tests), printing, and the energy-check driver (a slow test).
NOT_EQUATIONS = {
    "ftdo_jax/arm.py": ["TwoLinkArm.checked", "validate_arm", "check_arm", "mass_matrix",
                        "coriolis_matrix", "gravity_vector", "jacobian", "potential_energy"],
    "ftdo_jax/planar.py": ["PlanarArm.checked", "validate_planar_arm", "_values", "_show",
                           "_link_array", "planar_arm_from_table", "unforced_energy",
                           "_unforced"],
    "ftdo_jax/controllers/nstsmc.py": ["validate_nstsmc_gains", "NSTSMCGains.for_joints"],
    "ftdo_jax/controllers/nstsmc_rate.py": ["validate_nstsmc_rate_gains",
                                            "NSTSMCRateGains.for_joints"],
    "ftdo_jax/metrics.py": ["Metrics.to_dict", "Metrics.__str__", "empty_windows",
                            "warn_empty_windows"],
    "ftdo_jax/bounds.py": ["metric_windows"],
}
#: Mutations of string literals: in these modules they are error messages and
#: field names of ConfigError (the static choice strings of nstsmc_rate are
#: tested by name in tests/test_equations.py).
DISABLED_MUTATIONS = ["string.wrap", "string.lower", "string.upper", "string.method.swap"]
PYTEST_ARGS = ["-m", "not slow", "-x", "-q", "-p", "no:cacheprovider"]
MUTMUT = "mutmut==3.10.0"
#: Installed into the venv: the library's dependencies and its test tools.
DEPENDENCIES = ["jax==0.10.2", "jaxlib==0.10.2", "numpy", "optax", "scipy", "pytest",
                "matplotlib", "tqdm", "cma"]
REPO = Path(__file__).resolve().parent.parent


def copy_tree(scratch: Path) -> None:
    files = subprocess.run(["git", "-C", str(REPO), "ls-files", "-co", "--exclude-standard", "-z"],
                           check=True, capture_output=True, text=True).stdout.split("\0")
    if scratch.exists():
        shutil.rmtree(scratch)
    for name in filter(None, files):
        src = REPO / name
        if src.is_file():
            (scratch / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, scratch / name)


def exclude_functions(scratch: Path) -> None:
    """Mark each function of :data:`NOT_EQUATIONS` in the copy with mutmut's
    ``# pragma: no mutate block`` (after the colon of its ``def``)."""
    import ast

    for module, names in NOT_EQUATIONS.items():
        path = scratch / module
        lines = path.read_text().splitlines()
        tree = ast.parse(path.read_text())
        found = []
        for node in [tree, *(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef))]:
            owner = node.name + "." if isinstance(node, ast.ClassDef) else ""
            for child in node.body:
                if isinstance(child, ast.FunctionDef) and owner + child.name in names:
                    colon = child.body[0].lineno - 2  # 0-based line of the def's colon
                    if not lines[colon].rstrip().endswith(":"):
                        raise SystemExit(f"{module}:{colon + 1}: no colon to mark")
                    lines[colon] = lines[colon].rstrip() + "  # pragma: no mutate block"
                    found.append(owner + child.name)
        if sorted(found) != sorted(names):
            raise SystemExit(f"{module}: found {found} of {names}")
        path.write_text("\n".join(lines) + "\n")


def write_config(scratch: Path) -> None:
    py = scratch / "pyproject.toml"
    text = py.read_text()
    # mutmut runs pytest in its own process: no xdist workers
    text = text.replace('addopts = "-ra -n auto --maxprocesses 4 --dist worksteal"',
                        'addopts = "-ra"')
    q = lambda xs: "[" + ", ".join(json.dumps(x) for x in xs) + "]"  # noqa: E731
    text += f"""
[tool.mutmut]
source_paths = ["ftdo_jax"]
only_mutate = {q(EQUATION_MODULES)}
also_copy = ["tune", "experiments"]
pytest_add_cli_args = {q(PYTEST_ARGS)}
pytest_add_cli_args_test_selection = {q(TESTS)}
# a fresh worker process per mutant, forked from a server that has imported only
# these modules: no compiled JAX program of the clean run is reused by a mutant
process_isolation = "forkserver"
forkserver_warmup = "import"
preload_modules = ["numpy", "jax", "jax.numpy", "pytest", "scipy"]
use_git_change_detection = false
disable_mutation_types = {q(DISABLED_MUTATIONS)}
"""
    py.write_text(text)


def make_venv(venv: Path) -> Path:
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", *DEPENDENCIES, MUTMUT], check=True)
    return venv / "bin"


def summarise(scratch: Path) -> dict:
    """Counts per module from mutmut's result files (mutants/**/*.py.meta)."""
    status = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests",
              34: "skipped", 36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout",
              255: "timeout", None: "not checked"}
    out = {}
    for module in EQUATION_MODULES:
        meta = scratch / "mutants" / (module + ".meta")
        codes = json.loads(meta.read_text())["exit_code_by_key"] if meta.exists() else {}
        counts = Counter(status.get(c, "suspicious") for c in codes.values())
        out[module] = {"mutants": len(codes), **counts,
                       "survivors": sorted(k for k, c in codes.items() if c == 0),
                       "timeouts": sorted(k for k, c in codes.items()
                                          if status.get(c) == "timeout")}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scratch", type=Path, default=Path("/tmp/ftdo-mutation"))
    p.add_argument("--venv", type=Path, default=Path("/tmp/ftdo-mutation-venv"))
    p.add_argument("--max-children", type=int, default=1)
    p.add_argument("patterns", nargs="*",
                   help="mutmut's mutant-name patterns (e.g. 'ftdo_jax.powers*'); default all")
    p.add_argument("--keep", action="store_true",
                   help="keep the copy and mutmut's results in --scratch (run further patterns)")
    p.add_argument("--summary-only", action="store_true",
                   help="only summarise the results already in --scratch")
    a = p.parse_args(argv)
    scratch = a.scratch.resolve()
    if scratch == REPO or REPO in scratch.parents:
        p.error(f"--scratch {scratch} lies in the repository; mutate a copy")
    if not a.summary_only:
        if not (a.keep and (scratch / "mutants").exists()):
            copy_tree(scratch)
            exclude_functions(scratch)
            write_config(scratch)
        bin_dir = make_venv(a.venv.resolve())
        env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
        env.pop("PYTHONPATH", None)
        subprocess.run([str(bin_dir / "mutmut"), "run", "--max-children", str(a.max_children),
                        *a.patterns],
                       cwd=scratch, env=env)
    summary = summarise(scratch)
    (scratch / "mutation-summary.json").write_text(json.dumps(summary, indent=1))
    keys = ("mutants", "killed", "survived", "timeout", "no tests", "not checked", "suspicious")
    print(f"{'module':<34}" + "".join(f"{k:>12}" for k in keys))
    for module, c in summary.items():
        print(f"{module:<34}" + "".join(f"{c.get(k, 0):>12}" for k in keys))
    for c in summary.values():
        for name in c["survivors"]:
            print(f"survived: {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
