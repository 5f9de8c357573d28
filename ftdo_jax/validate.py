"""Type-free checks of user input values, shared by the CLI and the library.

Every check raises :class:`~ftdo_jax.errors.ConfigError` naming the field, the
value received and what is allowed, before anything is computed or written.
Values that are legal but suspicious (a tolerance of 0) give one
:class:`~ftdo_jax.errors.InputWarning` and go on.

What is checked here, for any caller:

- types: numbers are ``int``/``float`` (never ``bool`` or strings), flags are
  ``bool`` (never ``"yes"``), lists hold numbers (not strings, nested or empty
  lists); NaN and ±inf are refused everywhere a finite number belongs;
- a horizon that is a whole number of steps (:func:`steps`);
- resources, estimated before anything runs (:func:`check_resources`): steps
  per rollout at most :data:`MAX_STEPS`, sample-steps of a study at most
  :data:`MAX_SAMPLE_STEPS`, memory at most :func:`memory_limit` (half the
  machine's RAM; ``FTDO_MEMORY_LIMIT_GB`` overrides it), planar arms of at
  most :data:`MAX_JOINTS` joints;
- output paths (:func:`output_dir`, :func:`output_file`) and input files;
- JSON output without NaN or infinities (:func:`dumps`).

The checks of model values sit beside the values they check: arms in
:mod:`ftdo_jax.arm` and :mod:`ftdo_jax.planar`, gains in :mod:`ftdo_jax.gains`
and :class:`~ftdo_jax.controllers.base.Controller`, the RK4 step in
:mod:`ftdo_jax.stability`, scenario settings in
:class:`~ftdo_jax.scenarios.ScenarioConfig`, studies in
:class:`~ftdo_jax.study.StudySpec`. This module imports no other part of
``ftdo_jax`` than its errors, so every module may use it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ftdo_jax.errors import ConfigError, InputWarning, warn  # noqa: F401  (validate.warn)

#: Steps of one rollout (t_final / dt) beyond which a run is refused.
MAX_STEPS = 10**8
#: Samples × steps of one study (or sweep) beyond which it is refused.
MAX_SAMPLE_STEPS = 10**13
#: Joints of a planar arm: its Christoffel symbols take n³ values per sample-step.
MAX_JOINTS = 64
#: Samples of one study: sample indices are 32-bit.
MAX_SAMPLES = 2**32 - 1
#: Seeds: ``jax.random.PRNGKey`` keeps 32 bits without float64.
MAX_SEED = 2**31 - 1
DTYPES = ("float64", "float32")

# --------------------------------------------------------------------------- scalars


def is_number(v) -> bool:
    """A real number (a Python or NumPy int or float, never a bool)."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def number(name: str, v, *, lo=None, hi=None, lo_open=False, hi_open=False,
           allow_inf=False) -> float:
    """A finite real number in [lo, hi] (open ends with ``lo_open``/``hi_open``)."""
    rng = _range_text(lo, hi, lo_open, hi_open)
    if not is_number(v):
        raise ConfigError(name, v, f"must be a number{rng}")
    x = float(v)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ConfigError(name, v, f"must be a finite number{rng}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ConfigError(name, v, f"must be a {'finite ' if not allow_inf else ''}number{rng}")
    if hi is not None and (x > hi or (hi_open and x == hi)):
        raise ConfigError(name, v, f"must be a {'finite ' if not allow_inf else ''}number{rng}")
    return x


def _range_text(lo, hi, lo_open, hi_open) -> str:
    f = lambda x: str(x) if isinstance(x, int) else f"{x:g}"  # noqa: E731
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{f(lo)}, {f(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {f(lo)}"
    if hi is not None:
        return f" {'<' if hi_open else '<='} {f(hi)}"
    return ""


def integer(name: str, v, *, lo=None, hi=None) -> int:
    """An integer in [lo, hi]; a float with an integral value is accepted."""
    rng = _range_text(lo, hi, False, False)
    if isinstance(v, (float, np.floating)) and math.isfinite(v) and float(v).is_integer():
        v = int(v)
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ConfigError(name, v, f"must be an integer{rng}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(name, v, f"must be an integer{rng}")
    return int(v)


def boolean(name: str, v) -> bool:
    """``true``/``false`` only (a string such as "yes" is refused)."""
    if not isinstance(v, (bool, np.bool_)):
        raise ConfigError(name, v, "must be true or false (a boolean, not a string or number)")
    return bool(v)


def string(name: str, v, choices=None) -> str:
    if not isinstance(v, str) or not v.strip():
        allowed = f"; allowed: {', '.join(choices)}" if choices else ""
        raise ConfigError(name, v, f"must be a non-empty string{allowed}")
    if choices is not None and v not in choices:
        raise ConfigError(name, v, f"unknown; allowed: {', '.join(choices)}")
    return v


def dtype_name(name: str, v) -> str:
    """'float64' or 'float32' (a numpy/JAX dtype is accepted too)."""
    if v is None:
        return "float64"
    try:
        s = np.dtype(v).name if not isinstance(v, str) else v
    except TypeError:
        s = v
    return string(name, s, DTYPES)


# --------------------------------------------------------------------------- arrays


def numbers(name: str, v, *, shapes=None, lo=None, lo_open=False, what="") -> np.ndarray:
    """A number or a rectangular (nested) list of finite numbers, as a float array.

    ``shapes``: allowed shapes (tuples; ``None`` in a shape matches any size,
    ``"n"``-style sizes are given as ints by the caller); None: any shape.
    """
    allowed = what or _shapes_text(shapes)
    if isinstance(v, np.ndarray):
        v = v.tolist()
    flat = flatten(v)
    if flat is None:
        raise ConfigError(name, v, f"must be {allowed} (numbers, not strings or nested lists)")
    a = np.asarray(v, dtype=float)
    if a.size == 0:
        raise ConfigError(name, v, f"must be {allowed} (not empty)")
    if not np.all(np.isfinite(a)):
        raise ConfigError(name, v, f"must be {allowed} of finite numbers (no NaN or inf)")
    if shapes is not None and not any(_shape_matches(a.shape, s) for s in shapes):
        raise ConfigError(name, v, f"must be {allowed}")
    if lo is not None and (np.any(a < lo) or (lo_open and np.any(a == lo))):
        raise ConfigError(name, v, f"every value must be {'>' if lo_open else '>='} {lo:g}")
    return a


def flatten(v):
    """The numbers of a rectangular nested list (or one number) as a flat list,
    or None if it is not one."""
    if is_number(v):
        return [v]
    if isinstance(v, (list, tuple)):
        if not v:
            return []
        parts = [flatten(x) for x in v]
        if any(p is None for p in parts):
            return None
        shapes = {np.shape(np.asarray(x, dtype=object)) if not is_number(x) else () for x in v}
        if len(shapes) != 1:
            return None
        return [y for p in parts for y in p]
    return None


def _shape_matches(shape, want) -> bool:
    return len(shape) == len(want) and all(w is None or w == s for s, w in zip(shape, want, strict=True))


def _shapes_text(shapes) -> str:
    if shapes is None:
        return "a number or a list of numbers"
    out = []
    for s in shapes:
        if s == ():
            out.append("a number")
        elif len(s) == 1:
            out.append(f"a list of {s[0]} numbers" if s[0] is not None else "a list of numbers")
        else:
            out.append("a " + " x ".join("K" if d is None else str(d) for d in s) + " table")
    return " or ".join(out)


def vector(name: str, v, n: int, *, scalar_ok=False) -> tuple:
    """One finite number per joint (``n`` of them); a single number if ``scalar_ok``."""
    a = numbers(name, v, shapes=None, what=f"one finite number per joint ({n})")
    if a.shape != (n,) and not (scalar_ok and a.ndim == 0):
        raise ConfigError(name, v, f"must have one value per joint ({n})"
                          + (" or a single value" if scalar_ok else ""))
    return tuple(float(x) for x in np.atleast_1d(a))


# --------------------------------------------------------------------------- files


def input_file(name: str, path) -> Path:
    p = Path(str(path))
    if not str(path).strip():
        raise ConfigError(name, path, "must name a file")
    if not p.exists():
        raise ConfigError(name, str(path), "file not found")
    if not p.is_file():
        raise ConfigError(name, str(path), "is not a file")
    if not os.access(p, os.R_OK):
        raise ConfigError(name, str(path), "is not readable")
    return p


#: Largest settings file read (config, gains, run.json).
MAX_INPUT_BYTES = 16 * 2**20


def read_text(name: str, path) -> str:
    """The text of a UTF-8 file (a binary file, or one over 16 MiB, is refused)."""
    p = input_file(name, path)
    size = p.stat().st_size
    if size > MAX_INPUT_BYTES:
        raise ConfigError(name, str(path), f"is {size / 2**20:.0f} MiB; allowed: a settings file "
                          f"of at most {MAX_INPUT_BYTES // 2**20} MiB")
    data = p.read_bytes()
    if b"\x00" in data:
        raise ConfigError(name, str(path), "is a binary file; allowed: a UTF-8 text file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(name, str(path), "is not UTF-8 text") from None


def read_json(name: str, path):
    """A JSON document (NaN/Infinity refused), with the path named on error."""
    text = read_text(name, path)
    try:
        return json.loads(text, parse_constant=_no_constant)
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise ConfigError(name, str(path), f"is not valid JSON ({_one_line(exc)[:120]})") from None


def _no_constant(c):
    raise ValueError(f"{c} is not a number JSON allows")


def _one_line(exc) -> str:
    return " ".join(str(exc).split())


def _existing_ancestor(p: Path) -> Path:
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _check_parent(name, path, p: Path, create_parents: bool):
    parent = p.parent if str(p.parent) else Path(".")
    if parent.exists():
        if not parent.is_dir():
            raise ConfigError(name, str(path), f"its parent {parent} is not a directory")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise ConfigError(name, str(path), f"its parent {parent} is not writable")
        return
    if not create_parents:
        raise ConfigError(name, str(path), f"its parent directory {parent} does not exist; "
                          "create it first")
    anc = _existing_ancestor(parent)
    if not anc.is_dir():
        raise ConfigError(name, str(path), f"{anc} is not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ConfigError(name, str(path), f"{anc} is not writable")


def _check_name_lengths(name, path) -> None:
    text = os.fsencode(str(path))
    if len(text) > 4000:
        raise ConfigError(name, str(path), "path too long; allowed: at most 4000 bytes")
    for part in Path(str(path)).parts:
        if len(os.fsencode(part)) > 255:
            raise ConfigError(name, str(path), f"the name {part[:20]}... has "
                              f"{len(os.fsencode(part))} bytes; allowed: at most 255 per name")


def output_dir(name: str, path, *, create_parents: bool = False) -> Path:
    """A directory to write into: existing and writable, or creatable.

    A missing parent is refused unless ``create_parents`` (the commands'
    default folders such as ``results/planar``).
    """
    if path is None or not str(path).strip():
        raise ConfigError(name, path, "must name a directory")
    _check_name_lengths(name, path)
    p = Path(str(path))
    if p.exists():
        if not p.is_dir():
            raise ConfigError(name, str(path), "exists and is not a directory; allowed: a "
                              "directory (new or existing)")
        if not os.access(p, os.W_OK | os.X_OK):
            raise ConfigError(name, str(path), "is not writable")
        return p
    _check_parent(name, path, p, create_parents)
    return p


def output_file(name: str, path, *, suffixes=None, create_parents: bool = False) -> Path:
    """A file to write: not a directory, with one of ``suffixes``, in a writable folder."""
    if path is None or not str(path).strip():
        raise ConfigError(name, path, "must name a file")
    _check_name_lengths(name, path)
    p = Path(str(path))
    if p.is_dir() or str(path).endswith(os.sep):
        raise ConfigError(name, str(path), "is a directory; allowed: a file path"
                          + (f" ending in {' or '.join(suffixes)}" if suffixes else ""))
    if suffixes and p.suffix.lower() not in suffixes:
        raise ConfigError(name, str(path), f"must end in {' or '.join(suffixes)}")
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(name, str(path), "is not writable")
    _check_parent(name, path, p, create_parents)
    return p


# --------------------------------------------------------------------------- time steps


def steps(t_final, dt, *, t_name="t_final", dt_name="dt") -> int:
    """The number of RK4 steps t_final / dt: both finite > 0, a whole number of
    steps (within 1e-9 relative), at least one and at most :data:`MAX_STEPS`."""
    t_final = number(t_name, t_final, lo=0, lo_open=True)
    dt = number(dt_name, dt, lo=0, lo_open=True)
    k = t_final / dt
    n = int(round(k)) if k < 1e18 else None
    if n is None or n > MAX_STEPS:
        raise ConfigError(t_name, t_final, f"needs {k:.3g} steps of dt = {dt:g} s; allowed: at "
                          f"most {MAX_STEPS:.0e} steps per rollout (t_final <= {MAX_STEPS * dt:g} s)")
    if n < 1:
        raise ConfigError(t_name, t_final, f"must be at least one step (dt = {dt:g} s)")
    if abs(n * dt - t_final) > 1e-9 * t_final:
        lo, hi = math.floor(k) * dt, math.ceil(k) * dt
        raise ConfigError(t_name, t_final, f"must be a whole number of steps of dt = {dt:g} s "
                          f"(e.g. {lo:.10g} or {hi:.10g})")
    return n


def memory_limit() -> int:
    """Bytes a command may plan to use: half the physical memory, or
    ``FTDO_MEMORY_LIMIT_GB`` (GiB) when set."""
    env = os.environ.get("FTDO_MEMORY_LIMIT_GB")
    if env:
        try:
            gib = float(env)
        except ValueError:
            gib = float("nan")
        if not (math.isfinite(gib) and gib > 0):
            raise ConfigError("FTDO_MEMORY_LIMIT_GB", env, "must be a finite number of GiB > 0")
        return int(gib * 2**30)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 16 * 2**30
    return int(total // 2)


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


def check_memory(name: str, value, nbytes: float, what: str) -> None:
    limit = memory_limit()
    if nbytes > limit:
        raise ConfigError(name, value, f"{what} needs an estimated {_gib(nbytes)} of memory; "
                          f"allowed: at most {_gib(limit)} (half the RAM, or "
                          "FTDO_MEMORY_LIMIT_GB)")


def check_resources(*, n_steps: int, n_samples: int = 1, n_joints: int = 2, itemsize: int = 8,
                    stored_samples: int | None = None, n_runs: int = 1, name="n",
                    value=None) -> None:
    """Refuse a run whose sample-steps or memory exceed the limits.

    ``stored_samples``: time samples kept per rollout (``simulate``); None
    for studies, which keep only per-sample metrics.
    """
    work = n_steps * n_samples * n_runs
    if n_samples > 1 and work > MAX_SAMPLE_STEPS:
        raise ConfigError(name, n_samples if value is None else value,
                          f"{n_samples} samples x {n_steps} steps"
                          + (f" x {n_runs} controllers" if n_runs > 1 else "")
                          + f" = {work:.3g} sample-steps; allowed: at most {MAX_SAMPLE_STEPS:.0e}")
    if stored_samples is not None:
        # t, q, dq, q_ref, tau, omega, omega_hat and the controller's state, with
        # the scan's output and its concatenated copy alive at once
        nbytes = 3.0 * stored_samples * (1 + 10 * n_joints) * itemsize * n_samples
        check_memory("t_final", value, nbytes, f"a trajectory of {stored_samples} samples")
    else:
        # per sample: the metrics, divergence and scenario parameters, kept for
        # every sample, with the concatenated copies
        nbytes = 3.0 * n_samples * n_runs * (24 + 8 * n_joints) * 8
        check_memory(name, n_samples if value is None else value, nbytes,
                     f"a study of {n_samples} samples" + (f" x {n_runs} controllers"
                                                          if n_runs > 1 else ""))


def check_float32_steps(n_steps: int, dtype: str, t_final) -> None:
    if dtype == "float32" and n_steps > 2**24:
        raise ConfigError("t_final", t_final, f"{n_steps} steps: the time k * dt is not exact in "
                          "float32 beyond 2^24 steps; allowed: fewer steps, or --dtype float64")


def check_x64(dtype: str) -> None:
    """float64 needs jax_enable_x64 (JAX would silently compute in float32)."""
    if dtype == "float64":
        import jax

        if not jax.config.jax_enable_x64:
            raise ConfigError("dtype", "float64", "needs jax.config.update('jax_enable_x64', "
                              "True) first (JAX would compute in float32); allowed: float32")



def tol(v, name="tol") -> float:
    x = number(name, v, lo=0)
    if x == 0:
        warn(f"{name} = 0: |e1| is never exactly 0 in floating point, so no run will count "
             "as converged (convergence time +inf)")
    return x


def eps(v, name="eps") -> float:
    return number(name, v, lo=0)


#: |q| beyond this [rad] counts as divergence (``simulate``'s and the studies' q_bound).
Q_BOUND = 100.0


#: Components per axis of the multisine family.
MAX_MULTISINE = 256


def check_block(block: int, n_joints: int, name="block") -> None:
    """Samples vmapped together on a device: their rollout state must fit in memory."""
    check_memory(name, block, 3.0 * block * 4096 * max(n_joints, 1) ** 2,
                 f"a block of {block} samples in flight")


def unused(cfg: dict, keys: dict, command: str) -> None:
    """Warn about config settings ``command`` does not use (``keys``: table ->
    (key tuple, or None for the whole table, and why))."""
    for table, (names, why) in keys.items():
        if table not in cfg:
            continue
        if names is None:
            warn(f"[{table}] is not used by {command} ({why})")
            continue
        for k in names:
            if k in cfg[table]:
                warn(f"[{table}] {k} is not used by {command} ({why})")



# --------------------------------------------------------------------------- output


def known_keys(prefix: str, table: dict, allowed) -> None:
    """ConfigError naming the first key of ``table`` not in ``allowed`` (a TOML table)."""
    allowed = set(allowed)
    for k, v in table.items():
        if k not in allowed:
            raise ConfigError(f"{prefix}.{k}", v, f"unknown key; allowed: {', '.join(sorted(allowed))}")


def json_safe(obj):
    """``obj`` with NaN and ±inf replaced by None (valid JSON), recursively."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    return obj


def dumps(obj, **kw) -> str:
    """``json.dumps`` of :func:`json_safe` (never writes NaN or Infinity)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kw)
