"""Tests run in float64 (turned on here, never on import of the library).

Compiled programs are shared through JAX's persistent compilation cache, in
one folder for every test process (xdist workers and the CLI subprocesses,
which inherit ``JAX_COMPILATION_CACHE_DIR``): a program that several tests
compile with the same shapes is compiled once per run. Set
``JAX_COMPILATION_CACHE_DIR`` to choose the folder.
"""

import os
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(tempfile.gettempdir()) / "ftdo-jax-tests-compile-cache"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
