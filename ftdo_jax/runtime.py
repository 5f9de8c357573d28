"""XLA settings: host devices, the CPU thread pool and compile preset, and the CPU lowering of the PRNG.

XLA reads ``XLA_FLAGS`` once, when the first computation starts the backend, so
:func:`configure_xla` edits the environment and must run before that (``ftdo``
calls it first thing; a script calls it before its first JAX operation). It
does not import JAX.

``ftdo`` names XLA's default CPU compile preset,
``--xla_cpu_opt_preset=DEFAULT`` (jaxlib ≥ 0.10), unless ``XLA_FLAGS``
already names a preset, which then wins. The batched closed loop takes its
logarithms from :mod:`ftdo_jax.logarithm`, a polynomial that LLVM
vectorises under the default preset and leaves slower than the C library's
``log`` under ``FAST_COMPILE`` (``ftdo bench --log`` compares the four
combinations). ``FAST_COMPILE`` compiles the reverse-mode gradient somewhat
faster and runs the batched rollouts and their gradients slower
(``ftdo bench --xla-flags``; the figures are in ``docs/performance.md``).

XLA's CPU client sizes its thread pools when the backend starts: one thread
per CPU core, or the value of the ``NPROC`` environment variable. With one
host device and the default pool, XLA hands parts of each program to the
pool's other threads, which cost CPU time between the small kernels of a
closed-loop step and gain little or no wall time (``ftdo bench --threads``
measures both side by side; the figures are in docs/performance.md).
``configure_xla(threads=1)`` sets
``NPROC=1``: ``ftdo``'s one-device commands (``ONE_THREAD_COMMANDS`` in
:mod:`ftdo_jax.cli`) run that way, on one host device; studies run one host
device per core instead, which keeps every core busy.

On a CPU with 512-bit vector registers (AVX-512: ``avx512f`` among the
flags of ``/proc/cpuinfo``), ``ftdo`` also asks LLVM for 512-bit vectors
(``--xla_cpu_prefer_vector_width=512``; XLA's default is 256): the batched
closed loop's element-wise kernels then work on 8 doubles at a time instead
of 4. The results are the same bits (no arithmetic is reordered);
``ftdo bench --vector-width`` compares the two widths side by side, and the
figures are in docs/performance.md. Without AVX-512 the flag is left out.

The programs the tuner compiles for its loops (``ftdo_jax.tune``: the
gradient steps, the baselines' population evaluation, the worst-case ascent)
get :data:`TUNER_COMPILER_OPTIONS`, per program, when they are compiled
(:func:`tuner_compiler_options`; the jitted functions themselves carry no
options, so they can still be called inside another ``jit``): LLVM
vectorises their loops for 512-bit registers where the CPU has them. Their
arrays are short (a batch of 8 scenarios, times a dozen tangent lanes in
forward mode), and one 512-bit register holds 8 doubles; the results are the
same bits (``ftdo bench``'s ``tune_*`` rows against the ``tune_*_plain``
rows, compiled without them). The batched rollouts and studies keep XLA's
width (``ftdo bench --xla-flags`` compares them).

:func:`unroll_threefry` makes JAX lower its threefry PRNG on CPU with the 20
rounds written out, as it does on GPU, instead of a five-iteration while loop.
The random bits are the same, and XLA CPU compiles the unrolled form faster
(``ftdo bench --compile`` measures it; docs/performance.md).
:mod:`ftdo_jax.scenarios` calls it before it draws scenarios or measurement
noise, so every study, sweep and tuning run uses it.

:func:`configure_compile_cache` turns on JAX's persistent compilation cache
for ``ftdo``'s commands, in :func:`user_cache_dir` ``("xla")`` unless
``JAX_COMPILATION_CACHE_DIR`` or ``FTDO_COMPILE_CACHE`` says otherwise: a
program compiled once (the study's block program, a simulation, the tuner's
steps, each for its shapes and options) is loaded, not compiled, by the next
run that needs it. JAX keys each entry on the program, its compile options,
the backend and the jax and jaxlib versions, so a change to any of them
compiles afresh; programs that compiled in under a second are not kept (JAX's
``jax_persistent_cache_min_compile_time_secs``).
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from importlib import metadata
from pathlib import Path

#: The CPU compile preset ``ftdo`` asks for.
COMPILE_PRESET = "DEFAULT"

#: The first jaxlib whose XLA knows ``--xla_cpu_opt_preset`` (an unknown flag
#: aborts the process when the backend starts).
PRESET_SINCE = (0, 10)


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text)[:3])


def preset_supported() -> bool:
    """Whether the installed jaxlib's XLA accepts ``--xla_cpu_opt_preset``."""
    try:
        return _version(metadata.version("jaxlib")) >= PRESET_SINCE
    except metadata.PackageNotFoundError:
        return False


def with_flag(flags: str, name: str, value) -> str:
    """``flags`` with ``--name=value`` appended, unless ``flags`` already sets ``name``."""
    if re.search(rf"(^|\s)--{re.escape(name)}(=|\s|$)", flags):
        return flags
    return f"{flags} --{name}={value}".strip()


def without_flags(flags: str, names) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) less every ``--name=…`` of ``names``."""
    names = {names} if isinstance(names, str) else set(names)
    return " ".join(f for f in flags.split() if f.lstrip("-").split("=")[0] not in names)


#: XLA's flag for the width LLVM vectorises with, and the width ``ftdo`` asks
#: for where the CPU has 512-bit registers (module docstring).
VECTOR_WIDTH_FLAG, WIDE_VECTOR_BITS = "xla_cpu_prefer_vector_width", 512


def cpu_has_avx512(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU has 512-bit vector registers: ``avx512f`` among the
    ``flags`` of ``cpuinfo`` (False where the file cannot be read, as on
    systems without ``/proc``)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return "avx512f" in line.split(":", 1)[-1].split()
    except OSError:
        pass
    return False


def configure_xla(*, host_devices: int | None = None, preset: bool = True,
                  threads: int | None = None, wide_vectors: bool | None = None,
                  environ=os.environ) -> str:
    """Set ``XLA_FLAGS`` (and ``NPROC``) for the closed loop before JAX's backend starts.

    Args:
      host_devices: expose this many CPU host devices
        (``--xla_force_host_platform_device_count``); None leaves the count
        alone, 0 means one per CPU core.
      preset: ask for :data:`COMPILE_PRESET` where the installed jaxlib has it.
      threads: the size of XLA's CPU thread pools (``NPROC``; module
        docstring); 1 runs each program on one thread, for one host device.
        None leaves XLA's default (one thread per core).
      wide_vectors: ask for :data:`WIDE_VECTOR_BITS`-bit vectors
        (:data:`VECTOR_WIDTH_FLAG`); None: where :func:`cpu_has_avx512`.
      environ: the environment to edit (default ``os.environ``).

    Flags already in ``XLA_FLAGS``, and an ``NPROC`` already set, are kept and
    win. Returns the new ``XLA_FLAGS``.
    """
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads = {threads!r}; allowed: an integer >= 1 or None")
        environ.setdefault("NPROC", str(int(threads)))
    flags = environ.get("XLA_FLAGS", "")
    if host_devices is not None:
        n = host_devices or os.cpu_count() or 1
        flags = with_flag(flags, "xla_force_host_platform_device_count", n)
    if cpu_has_avx512() if wide_vectors is None else wide_vectors:
        flags = with_flag(flags, VECTOR_WIDTH_FLAG, WIDE_VECTOR_BITS)
    if preset and preset_supported() and not _named_preset(flags):
        flags = with_flag(flags, "xla_cpu_opt_preset", COMPILE_PRESET)
        environ[PRESET_MARK] = COMPILE_PRESET
    if flags:
        environ["XLA_FLAGS"] = flags
    return flags


#: Set by :func:`configure_xla` to the preset it put in ``XLA_FLAGS``, so that a
#: preset there is known to be ``ftdo``'s and not the user's.
PRESET_MARK = "FTDO_XLA_PRESET"


def _named_preset(flags: str) -> str | None:
    named = re.findall(r"--xla_cpu_opt_preset=(\S+)", flags)
    return named[-1] if named else None


def preset_options(preset: str, environ=os.environ) -> dict:
    """Per-program XLA options that compile one program under the CPU preset
    ``preset`` (``"DEFAULT"``, ``"FAST_COMPILE"``, …) instead of the process's:
    ``{"xla_cpu_opt_preset": "CPU_OPT_PRESET_<preset>"}`` where JAX's default
    backend is the CPU and the installed jaxlib knows presets, else none. A
    preset the user named in ``XLA_FLAGS`` (one :func:`configure_xla` did not
    put there) wins: no options then either."""
    import jax

    if jax.default_backend() != "cpu" or not preset_supported():
        return {}
    named = _named_preset(environ.get("XLA_FLAGS", ""))
    if named is not None and environ.get(PRESET_MARK) != named:
        return {}
    return {"xla_cpu_opt_preset": f"CPU_OPT_PRESET_{preset}"}


#: Per-program XLA options of the tuner's programs (module docstring).
TUNER_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


def tuner_compiler_options() -> dict:
    """The ``compiler_options`` the tuner compiles its programs with
    (``jax.jit(f).lower(...).compile(tuner_compiler_options())``):
    :data:`TUNER_COMPILER_OPTIONS` where JAX's default backend is the CPU and
    the installed jaxlib takes per-program options (as :func:`preset_supported`),
    else none."""
    import jax

    if jax.default_backend() != "cpu" or not preset_supported():
        return {}
    return dict(TUNER_COMPILER_OPTIONS)


#: ``FTDO_COMPILE_CACHE`` values that turn the compilation cache off.
CACHE_OFF = frozenset({"0", "off", "false", "no", "none"})


def user_cache_dir(name: str, environ=os.environ) -> Path:
    """``$XDG_CACHE_HOME/ftdo_jax/<name>`` (default ``~/.cache``), created; where
    that folder cannot be made writable, ``ftdo_jax-<name>-<uid>`` in the
    temporary folder. ``ftdo`` keeps what it builds once and reuses there: the
    compiled programs (``"xla"``) and the C reference's library (``"c_ref"``)."""
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    folder = Path(base) / "ftdo_jax" / name
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if os.access(folder, os.W_OK):
            return folder
    except OSError:
        pass
    uid = os.getuid() if hasattr(os, "getuid") else 0
    folder = Path(tempfile.gettempdir()) / f"ftdo_jax-{name}-{uid}"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def configure_compile_cache(environ=os.environ) -> str | None:
    """Turn on JAX's persistent compilation cache (module docstring) before
    anything compiles: ``JAX_COMPILATION_CACHE_DIR`` in ``environ``, and JAX's
    setting too where ``environ`` is this process's and JAX is imported.

    A ``JAX_COMPILATION_CACHE_DIR`` already set wins. Otherwise
    ``FTDO_COMPILE_CACHE`` names the folder (default
    :func:`user_cache_dir` ``("xla")``), or turns the cache off with one of
    :data:`CACHE_OFF`. Returns the folder, or None when the cache is off.
    """
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return environ["JAX_COMPILATION_CACHE_DIR"]
    value = environ.get("FTDO_COMPILE_CACHE", "").strip()
    if value.lower() in CACHE_OFF:
        return None
    folder = value or str(user_cache_dir("xla", environ))
    environ["JAX_COMPILATION_CACHE_DIR"] = folder
    jax = sys.modules.get("jax")
    if environ is os.environ and jax is not None:  # imported already: it read the variable
        jax.config.update("jax_compilation_cache_dir", folder)
    return folder


_THREEFRY_CHOSEN = False


def set_threefry_lowering(unrolled: bool = True) -> bool:
    """Lower ``threefry2x32`` on CPU with its rounds unrolled (JAX's GPU/TPU
    lowering), or, with ``unrolled=False``, in JAX's own CPU while loop.

    Both compute the same bits (tests/test_runtime.py); programs lowered
    afterwards use the choice. It uses private JAX names: where this JAX
    lacks them, nothing changes and False is returned.
    """
    global _THREEFRY_CHOSEN
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        rule = tf._threefry2x32_lowering_rule if unrolled else tf._threefry2x32_cpu_lowering_rule
        mlir.register_lowering(tf.threefry2x32_p, rule, platform="cpu")
    except (ImportError, AttributeError):
        return False
    _THREEFRY_CHOSEN = True
    return True


def unroll_threefry() -> None:
    """:func:`set_threefry_lowering` ``(True)``, unless a lowering was already
    chosen (then that choice stands); later calls cost nothing."""
    if not _THREEFRY_CHOSEN:
        set_threefry_lowering(True)
