"""Validation of user input, shared by the CLI and the library entry points.

Every check raises :class:`~ftdo_jax.errors.ConfigError` naming the field, the
value received and what is allowed, before anything is computed or written.
Values that are legal but suspicious (a tolerance of 0, a horizon shorter than
the observer's bound T4) give one :class:`InputWarning` and go on.

What is checked:

- types: numbers are ``int``/``float`` (never ``bool`` or strings), flags are
  ``bool`` (never ``"yes"``), lists hold numbers (not strings, nested or empty
  lists); NaN and ±inf are refused everywhere a finite number belongs;
- shapes against the arm's joint count (q0, q̇0, per-joint gains, the
  reference), and the planar force's two axes;
- ranges, the RK4 stability limit of the gains (:func:`stable_dt`, the check
  ``simulate`` makes), a horizon that is a whole number of steps;
- resources, estimated before anything runs (:func:`check_resources`): steps
  per rollout at most :data:`MAX_STEPS`, sample-steps of a study at most
  :data:`MAX_SAMPLE_STEPS`, memory at most :func:`memory_limit` (half the
  machine's RAM; ``FTDO_MEMORY_LIMIT_GB`` overrides it), planar arms of at
  most :data:`MAX_JOINTS` joints;
- output paths (:func:`output_dir`, :func:`output_file`) and input files.

Nothing here compiles or runs JAX code.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from ftdo_jax.errors import ConfigError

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


class InputWarning(UserWarning):
    """A legal but suspicious input (the CLI prints it as one line)."""


def warn(message: str) -> None:
    warnings.warn(message, InputWarning, stacklevel=3)


#: Warnings held back by the CLI until the input is known to be valid (a
#: refused input prints its one error line and nothing else).
_held: list | None = None


def hold_warnings() -> None:
    """Hold :class:`InputWarning` lines until :func:`ready` (the CLI's main)."""
    global _held
    _held = []


def show_warning(message) -> None:
    line = f"ftdo: warning: {' '.join(str(message).split())}"
    if _held is not None:
        if line not in _held:
            _held.append(line)
    else:
        import sys

        print(line, file=sys.stderr)


def ready() -> None:
    """The input is valid: print the held warnings, and print later ones at once."""
    global _held
    held, _held = _held, None
    if held:
        import sys

        for line in held:
            print(line, file=sys.stderr)


def drop_warnings() -> None:
    """The input was refused: forget the held warnings."""
    global _held
    _held = None


# --------------------------------------------------------------------------- scalars


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def number(name: str, v, *, lo=None, hi=None, lo_open=False, hi_open=False,
           allow_inf=False) -> float:
    """A finite real number in [lo, hi] (open ends with ``lo_open``/``hi_open``)."""
    rng = _range_text(lo, hi, lo_open, hi_open)
    if not _is_number(v):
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
    flat = _flatten(v)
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


def _flatten(v):
    """The numbers of a rectangular nested list, or None if it is not one."""
    if _is_number(v):
        return [v]
    if isinstance(v, (list, tuple)):
        if not v:
            return []
        parts = [_flatten(x) for x in v]
        if any(p is None for p in parts):
            return None
        shapes = {np.shape(np.asarray(x, dtype=object)) if not _is_number(x) else () for x in v}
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


# --------------------------------------------------------------------------- model pieces


def arm(a, name="arm"):
    """A concrete arm: physical values, and at most :data:`MAX_JOINTS` joints."""
    from ftdo_jax.arm import TwoLinkArm, validate_arm
    from ftdo_jax.planar import PlanarArm, validate_planar_arm

    if isinstance(a, PlanarArm):
        n = a.n_joints
        if n > MAX_JOINTS:
            per_step = 8.0 * n**3
            raise ConfigError(name, f"planar:{n}", f"{n} joints: the Christoffel symbols alone "
                              f"take {_gib(per_step)} per sample-step (n^3 values); allowed: "
                              f"at most {MAX_JOINTS} joints")
        for f in dataclasses.fields(a):
            v = getattr(a, f.name)
            if _concrete(v) is not None and _flatten(_tolist(v)) is None:
                raise ConfigError(f"{name}.{f.name}", v, "must be numbers")
        validate_planar_arm(a)
    elif isinstance(a, TwoLinkArm):
        for f in dataclasses.fields(a):
            v = getattr(a, f.name)
            c = _concrete(v)
            if c is not None and c.ndim != 0:
                raise ConfigError(f"{name}.{f.name}", _tolist(v), "must be a single number")
        validate_arm(a)
    elif not hasattr(a, "n_joints"):
        raise ConfigError(name, type(a).__name__, "must be an arm (TwoLinkArm or PlanarArm)")
    return a


def _concrete(v):
    try:
        return np.asarray(v, dtype=float)
    except Exception:  # a tracer, or not numbers
        return None


def _tolist(v):
    a = _concrete(v)
    return a.tolist() if a is not None else v


def reference(ref, n: int, name="reference"):
    """A reference on ``n`` joints (None: the default, put on ``n`` joints)."""
    from ftdo_jax.reference import SinusoidReference

    if ref is None:
        r = SinusoidReference()
        return r if n == 2 else r.for_joints(n)
    if isinstance(ref, SinusoidReference):
        for f in dataclasses.fields(ref):
            v = getattr(ref, f.name)
            if _concrete(v) is None and not _is_traced(v):
                raise ConfigError(f"{name}.{f.name}", v, "must be numbers")
            if _concrete(v) is not None:
                numbers(f"{name}.{f.name}", _tolist(v), shapes=[(), (n,)],
                        what=f"a number or one finite number per joint ({n})")
        return ref
    if not callable(ref):
        raise ConfigError(name, ref, "must be a callable t -> q_d(t)")
    return ref


def disturbance(dist, name="disturbance"):
    """A planar end-effector force: its fields have 2 axes (multisine: K x 2)."""
    from ftdo_jax.disturbance import ConstantForce, MultiSineForce, SinusoidForce

    if dist is None:
        return dist
    shapes = {SinusoidForce: [(), (2,)], ConstantForce: [(), (2,)],
              MultiSineForce: [(None, 2)]}.get(type(dist))
    if shapes is not None:
        for f in dataclasses.fields(dist):
            v = getattr(dist, f.name)
            if _concrete(v) is not None or not _is_traced(v):
                numbers(f"{name}.{f.name}", _tolist(v), shapes=shapes,
                        what="a number or 2 finite numbers (the force's x and y)"
                        if type(dist) is not MultiSineForce else "a K x 2 table of finite numbers")
        return dist
    if not callable(dist):
        raise ConfigError(name, dist, "must be a callable t -> f(t) of shape (2,)")
    return dist


def _is_traced(v) -> bool:
    import jax

    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(v))


def gains_for(controller, gains, n: int):
    """The controller's gains on ``n`` joints (None: its defaults, put on n joints),
    checked against the controller and the joint count."""
    from ftdo_jax.gains import Gains, validate_gains

    if gains is None:
        gains = controller.gains_type()
        if n != 2 and hasattr(gains, "for_joints"):
            gains = gains.for_joints(n)
    if not isinstance(gains, controller.gains_type):
        raise ConfigError("gains", type(gains).__name__,
                          f"controller {controller.name!r} takes {controller.gains_type.__name__}")
    if isinstance(gains, Gains):
        validate_gains(gains, n)
    elif not _is_traced(gains):
        default = controller.gains_type()
        for f in dataclasses.fields(gains) if dataclasses.is_dataclass(gains) else ():
            v = getattr(gains, f.name)
            if not _is_number(getattr(default, f.name)) and _concrete(getattr(default, f.name)) is None:
                continue  # a setting (a string, a flag), checked by the controller
            a = _concrete(v)
            if a is None or isinstance(v, (bool, str)):
                if isinstance(v, (bool, str)) or not callable(v):
                    raise ConfigError(f"gains.{f.name}", v, "must be a number or a list of numbers")
                continue
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"gains.{f.name}", a.tolist(), "must be finite (no NaN or inf)")
            if a.ndim > 1 or (a.ndim == 1 and a.shape != (n,)):
                raise ConfigError(f"gains.{f.name}", a.tolist(),
                                  f"must be a scalar or have one value per joint ({n})")
        if controller.validate is not None:
            controller.validate(gains)
    return gains


def stable_dt(gains, dt: float, eps: float, name="dt") -> None:
    """The step must be within RK4's stability limit for these gains (as ``simulate``)."""
    from ftdo_jax.gains import Gains

    if not isinstance(gains, Gains) or _is_traced(gains):
        return
    from ftdo_jax.simulate import fastest_rate, max_stable_dt

    dt_max = max_stable_dt(gains, eps)
    if dt > dt_max:
        raise ConfigError(name, dt, f"too large for RK4 stability with these gains and eps = "
                          f"{eps}: the fastest rate is {fastest_rate(gains, eps):.4g}/s, use "
                          f"dt <= {dt_max:.3g}")


def tol(v, name="tol") -> float:
    x = number(name, v, lo=0)
    if x == 0:
        warn(f"{name} = 0: |e1| is never exactly 0 in floating point, so no run will count "
             "as converged (convergence time +inf)")
    return x


def eps(v, name="eps") -> float:
    return number(name, v, lo=0)


def horizon(t_final: float, gains) -> None:
    """Warn when the horizon is shorter than the observer's bound T4."""
    from ftdo_jax.gains import Gains

    if not isinstance(gains, Gains) or _is_traced(gains):
        return
    from ftdo_jax.bounds import bound_T4

    t4 = float(bound_T4(gains))
    if t_final < t4:
        warn(f"t_final = {t_final:g} s is shorter than the observer's bound T4 = {t4:.4g} s: "
             "observer_rms (measured for t >= T4) covers no sample")


def exact_gradient(gains, eps_value: float) -> None:
    """Warn when a rollout with exact signed powers (eps = 0) is differentiated."""
    if eps_value != 0:
        return
    import jax

    for x in jax.tree_util.tree_leaves(gains):
        t = x
        while isinstance(t, jax.core.Tracer):
            if type(t).__name__ in ("JVPTracer", "LinearizeTracer"):
                warn("eps = 0 under differentiation: gradients through exact signed powers are "
                     "wrong by orders of magnitude (|e1|^(m/n - 1) is unbounded at e1 = 0); "
                     "use eps > 0, e.g. 1e-4")
                return
            t = getattr(t, "primal", None) if hasattr(t, "primal") else getattr(t, "val", None)


#: |q| beyond this [rad] counts as divergence (``simulate``'s and the studies' q_bound).
Q_BOUND = 100.0


def initial_state(name: str, v, n: int, q_bound: float | None = None) -> None:
    """q0 / q̇0 of ``n`` joints, finite, |q0| within ``q_bound`` (skipped when traced)."""
    if _is_traced(v):
        return
    a = _concrete(v)
    if a is None:
        raise ConfigError(name, v, f"must be one finite number per joint ({n})")
    if a.shape[-1:] != (n,):
        raise ConfigError(name, a.tolist(), f"must have one value per joint ({n})")
    if not np.all(np.isfinite(a)):
        raise ConfigError(name, a.tolist(), "must be finite numbers (no NaN or inf)")
    if q_bound is not None and np.any(np.abs(a) > q_bound):
        raise ConfigError(name, a.tolist(), f"|q0| beyond the divergence bound {q_bound:g} rad "
                          "would count as diverged at once; allowed: |q0| <= q_bound")


def scenario_config(cfg, n: int):
    """A ScenarioConfig whose per-joint boxes fit ``n`` joints."""
    from ftdo_jax.scenarios import ScenarioConfig

    if not isinstance(cfg, ScenarioConfig):
        raise ConfigError("scenarios", type(cfg).__name__, "must be a ScenarioConfig")
    for f in ("q0", "dq0", "q0_low", "q0_high", "dq0_low", "dq0_high"):
        v = getattr(cfg, f)
        if len(v) not in (1, n):
            raise ConfigError(f"scenarios.{f}", list(v),
                              f"must have one value per joint ({n}) or one value")
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == "tau_max" or isinstance(v, str) or v is None:
            continue  # tau_max = inf: no actuator limit
        a = _concrete(v)
        if a is not None and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ConfigError(f"scenarios.{f.name}", _tolist(v), "must be finite (no NaN or inf)")
    if cfg.multisine_components > MAX_MULTISINE:
        raise ConfigError("scenarios.multisine_components", cfg.multisine_components,
                          f"allowed: at most {MAX_MULTISINE} components per axis")
    return cfg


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


# --------------------------------------------------------------------------- entry points


def simulate_inputs(*, q0, dq0, n: int, t_final, dt, eps_value, save_every, gains,
                    dtype, q_bound=None) -> None:
    """What ``simulate`` checks beyond its own: finite initial state, a whole
    number of steps, resources, and exact-power gradients."""
    initial_state("q0", q0, n, q_bound)
    initial_state("dq0", dq0, n)
    n_steps = steps(t_final, dt)
    name = np.dtype(dtype).name if dtype is not None else "float64"
    check_float32_steps(n_steps, name, t_final)
    if isinstance(save_every, int) and save_every >= 1:
        check_resources(n_steps=n_steps, n_joints=n, itemsize=np.dtype(dtype).itemsize,
                        stored_samples=n_steps // save_every + 1, value=t_final)
    exact_gradient(gains, eps_value)


def study_spec(spec, dtype=None, *, n_runs: int = 1):
    """Check a :class:`~ftdo_jax.study.StudySpec` and fill its defaults.

    Returns the spec with ``gains``, ``model`` and ``reference`` set; the
    defaults follow the model's joint count (the paper's gains and reference
    put on n joints by their ``for_joints``).
    """
    from ftdo_jax.arm import TwoLinkArm
    from ftdo_jax.controllers import get_controller
    from ftdo_jax.study import LoopSpec, StudySpec

    if not isinstance(spec, StudySpec):
        raise ConfigError("spec", type(spec).__name__, "must be a StudySpec")
    loop = spec.loop
    if not isinstance(loop, LoopSpec):
        raise ConfigError("loop", type(loop).__name__, "must be a LoopSpec")
    ctrl = get_controller(loop.controller)
    n = integer("n", spec.n, lo=0, hi=MAX_SAMPLES)
    integer("seed", spec.seed, lo=0, hi=MAX_SEED)
    integer("chunk", spec.chunk, lo=1)
    if spec.block is not None:
        integer("block", spec.block, lo=1)
    dname = dtype_name("dtype", dtype) if dtype is not None else None
    if dname is not None:
        check_x64(dname)
    n_steps = steps(loop.t_final, loop.dt)
    check_float32_steps(n_steps, dname or "float64", loop.t_final)
    eps_value = eps(loop.eps, "eps")
    tol(loop.tol)
    number("t_obs", loop.t_obs, lo=0)
    number("q_bound", loop.q_bound, lo=0, lo_open=True)
    model = TwoLinkArm() if spec.model is None else spec.model
    arm(model, "model")
    nj = model.n_joints
    gains = gains_for(ctrl, spec.gains, nj)
    stable_dt(gains, loop.dt, eps_value)
    ref = reference(spec.reference, nj)
    scenario_config(spec.scenarios, nj)
    sc = spec.scenarios
    if sc.has("initial_state"):
        lo, hi, name = np.asarray(sc.q0_low), np.asarray(sc.q0_high), "scenarios.q0_low/q0_high"
    else:
        lo = hi = np.asarray(sc.q0)
        name = "scenarios.q0"
    nearest = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    if np.any(nearest > loop.q_bound):
        raise ConfigError(name, [lo.tolist(), hi.tolist()] if lo is not hi else lo.tolist(),
                          f"lies beyond the divergence bound q_bound = {loop.q_bound:g} rad "
                          "(every run would count as diverged at once)")
    if spec.block is not None:
        check_block(spec.block, nj)
    check_resources(n_steps=n_steps, n_samples=max(n, 1), n_joints=nj, n_runs=n_runs, value=n)
    return dataclasses.replace(spec, gains=gains, model=model, reference=ref)


def draw_inputs(n, config, nominal_arm, start, dtype) -> None:
    """Arguments of ``draw_scenarios``."""
    from ftdo_jax.arm import TwoLinkArm

    n = integer("n", n, lo=0, hi=MAX_SAMPLES)
    start = integer("start", start, lo=0, hi=MAX_SAMPLES)
    if start + n > MAX_SAMPLES + 1:
        raise ConfigError("start", start, f"start + n must be <= 2^32 (32-bit sample indices); "
                          f"got start + n = {start + n}")
    a = TwoLinkArm() if nominal_arm is None else nominal_arm
    if not _is_traced(a):
        arm(a, "nominal_arm")
    if config is not None:
        scenario_config(config, a.n_joints)
    if dtype is not None:
        check_x64(dtype_name("dtype", dtype))


# --------------------------------------------------------------------------- output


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
