"""The import layers of pyproject.toml's [tool.importlinter] hold (``lint-imports``).

import-linter reads a package from its folder; tune/ and experiments/ install
inside ftdo_jax (pyproject's package-dir), so the check runs on a copy laid out
as installed.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_layers_hold(tmp_path):
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.skip("import-linter is not installed (pip install '.[test]')")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    pkg = tmp_path / "ftdo_jax"
    shutil.copytree(ROOT / "ftdo_jax", pkg, ignore=ignore)
    shutil.copytree(ROOT / "tune", pkg / "tune", ignore=ignore)
    shutil.copytree(ROOT / "experiments", pkg / "experiments", ignore=ignore)
    r = subprocess.run([exe, "--no-cache", str(ROOT / "pyproject.toml")], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "Contracts: 2 kept, 0 broken." in r.stdout, r.stdout[-4000:]
