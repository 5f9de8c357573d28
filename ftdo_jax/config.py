"""TOML configuration -> pytrees, with validation.

A config file has up to these tables (every key optional)::

    [simulation]   controller, t_final, dt, eps, q0, dq0, save_every, dtype
    [arm]          TwoLinkArm fields (m1 m2 l1 l2 I1 I2 r1 r2 g), or kind = "..."
    [gains]        Gains fields (k0 k1 alpha beta kappa1..4 alpha1 beta1 m n)
    [reference]    amplitude, frequency, phase, offset (per joint)
    [disturbance]  kind = "sinusoid" | "constant" | "multisine" | "none", and
                   that force's fields

    [scenarios]    ScenarioConfig fields (the scenario families of studies)

Tools add their own tables by passing them to :func:`load_toml` (``tables``;
``ftdo tune`` its ``[tune]`` and ``[objective]``). Unknown tables and keys
raise :class:`~ftdo_jax.errors.ConfigError`. The reader imports the builders it
needs (the arms, the forces, the scenario settings); nothing registers itself
here when imported.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Callable

from ftdo_jax import validate
from ftdo_jax.arm import TwoLinkArm, check_arm
from ftdo_jax.disturbance import (
    ConstantForce,
    MultiSineForce,
    NoForce,
    SinusoidForce,
    check_disturbance,
)
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains, gains_from_dict
from ftdo_jax.planar import planar_arm_from_table
from ftdo_jax.reference import SinusoidReference
from ftdo_jax.sampled import CONTROL_KEYS
from ftdo_jax.scenarios import SCENARIO_KEYS
from ftdo_jax.spatial import ROBOTS, is_spatial_spec, spatial_arm_from_table

SIMULATION_KEYS = ("controller", "t_final", "dt", "eps", "q0", "dq0", "save_every", "dtype")

#: The library's top-level tables and the keys each accepts (None: checked by its builder).
TABLES: dict[str, tuple | None] = {
    "simulation": SIMULATION_KEYS,
    "arm": None,
    "gains": None,
    "reference": None,
    "disturbance": None,
    "scenarios": SCENARIO_KEYS,
    "control": CONTROL_KEYS,
}

DISTURBANCES = {
    "sinusoid": SinusoidForce,
    "constant": ConstantForce,
    "multisine": MultiSineForce,
    "none": NoForce,
}

#: Arm builders by ``kind`` prefix (``--arm`` on the CLI), besides ``two_link``.
#: Each takes (spec, table).
#: ``urdf`` / ``mjcf`` (with ``file``) and the packaged arms' short names are spatial arms
#: (:func:`ftdo_jax.spatial.load_arm`), as is a path ending in .urdf or .xml.
ARM_KINDS: dict[str, Callable] = {"planar": planar_arm_from_table, "urdf": spatial_arm_from_table,
                                  "mjcf": spatial_arm_from_table,
                                  **{name: spatial_arm_from_table for name in ROBOTS}}


def load_toml(path, tables: dict[str, tuple | None] | None = None) -> dict:
    """Read and check a config file: known tables and keys only, and the
    ``[simulation]`` values' types.

    ``tables``: the tables a tool adds to :data:`TABLES` (name -> the keys it
    accepts, or None for any).
    """
    known = {**TABLES, **(tables or {})}
    text = validate.read_text("config", path)
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as exc:
        raise ConfigError("config", str(path), f"is not valid TOML ({str(exc)[:120]})") from None
    for section, table in data.items():
        if section not in known:
            raise ConfigError(section, table, f"unknown table; allowed: {', '.join(known)}")
        if not isinstance(table, dict):
            raise ConfigError(section, table, "must be a table")
        keys = known[section]
        if keys is not None:
            for k in table:
                if k not in keys:
                    raise ConfigError(f"{section}.{k}", table[k],
                                      f"unknown key; allowed: {', '.join(keys)}")
    if "simulation" in data:
        check_simulation_table(data["simulation"])
    return data


def check_simulation_table(sim: dict) -> dict:
    """Types and ranges of a ``[simulation]`` table (the joint count is checked later)."""
    for k, v in sim.items():
        name = f"simulation.{k}"
        if k == "controller":
            validate.string(name, v)
        elif k in ("t_final", "dt"):
            validate.number(name, v, lo=0, lo_open=True)
        elif k == "eps":
            validate.number(name, v, lo=0)
        elif k in ("q0", "dq0"):
            validate.numbers(name, v, shapes=[(None,)], what="a list of finite numbers, one "
                             "per joint")
        elif k == "save_every":
            validate.integer(name, v, lo=1)
        elif k == "dtype":
            validate.string(name, v, validate.DTYPES)
    return sim


def _dataclass_from_table(cls, table: dict, prefix: str):
    fields = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in table.items():
        if k not in fields:
            allowed = ", ".join(sorted(fields)) or "(none)"
            raise ConfigError(f"{prefix}.{k}", v, f"unknown key; allowed: {allowed}")
        a = validate.numbers(f"{prefix}.{k}", v, what="a finite number or a list of finite numbers")
        kw[k] = v if a.ndim == 0 else _tuples(a.tolist())
    return cls(**kw)


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else float(v)


def arm_from_spec(spec: str = "two_link", table: dict | None = None):
    """An arm from a CLI spec (``two_link``, or a kind of :data:`ARM_KINDS`) and a table.

    The arm is checked (:func:`ftdo_jax.arm.check_arm`): physical values, and
    at most :data:`~ftdo_jax.validate.MAX_JOINTS` joints.
    """
    table = dict(table or {})
    if spec is not None and (not isinstance(spec, str) or not spec.strip()):
        raise ConfigError("arm", spec, f"must name an arm; allowed: {', '.join(['two_link', *ARM_KINDS])}")
    spec = table.pop("kind", spec) if spec in (None, "two_link") else spec
    if spec in (None, "two_link"):
        return check_arm(_dataclass_from_table(TwoLinkArm, table, "arm"))
    if not isinstance(spec, str):
        raise ConfigError("arm.kind", spec, f"must be a string; allowed: {', '.join(['two_link', *ARM_KINDS])}")
    if is_spatial_spec(spec):
        return check_arm(spatial_arm_from_table(spec, table))
    for prefix, builder in ARM_KINDS.items():
        if spec.startswith(prefix):
            _check_size(spec)
            return check_arm(builder(spec, table))
    kinds = ", ".join(["two_link", *ARM_KINDS])
    raise ConfigError("arm", spec, f"unknown arm; allowed: {kinds}, FILE.urdf, FILE.xml (MJCF)")


def _check_size(spec: str) -> None:
    """Refuse ``planar:N`` beyond the joint limit before building it."""
    head, _, count = spec.partition(":")
    if count.strip().isdigit() and int(count) > validate.MAX_JOINTS:
        n = int(count)
        raise ConfigError("arm", spec, f"{n} joints: the Christoffel symbols alone take "
                          f"{8.0 * n**3 / 2**30:.3g} GiB per sample-step (n^3 values); allowed: "
                          f"at most {validate.MAX_JOINTS} joints")


def disturbance_from_table(table: dict | None):
    """A force from a ``[disturbance]`` table (default: the paper's)."""
    table = dict(table or {})
    kind = table.pop("kind", "sinusoid")
    if not isinstance(kind, str) or kind not in DISTURBANCES:
        raise ConfigError("disturbance.kind", kind, f"unknown; allowed: {', '.join(DISTURBANCES)}")
    return check_disturbance(_dataclass_from_table(DISTURBANCES[kind], table, "disturbance"))


def reference_from_table(table: dict | None):
    """A sinusoidal reference from a ``[reference]`` table (default [sin t, cos t])."""
    return _dataclass_from_table(SinusoidReference, dict(table or {}), "reference")


def load_gains_file(path, base=None, controller: str | None = None):
    """Gains from a JSON file (``ftdo tune``'s gains.json) or a TOML ``[gains]`` table.

    The file must hold a table of gains (``{"gains": {...}}`` or the table
    itself) that sets at least one gain; a list, a string, a binary file, NaN
    or an empty table are refused. A sub-table named after a controller
    (``[gains.nstsmc]``) holds that controller's gains (:func:`controller_gains`).
    A gain the file does not set takes the value of ``base`` (default
    ``Gains()``, the paper's), and one warning line names those gains.
    """
    p = Path(str(path))
    if p.suffix.lower() == ".json":
        d = validate.read_json("gains", path)
    else:
        text = validate.read_text("gains", path)
        try:
            d = tomllib.loads(text)
        except (tomllib.TOMLDecodeError, RecursionError) as exc:
            raise ConfigError("gains", str(path), f"is not valid TOML ({str(exc)[:120]}); allowed: a .json "
                              "file or a TOML file with a [gains] table") from None
    if isinstance(d, dict) and "gains" in d:
        d = d["gains"]
    if not isinstance(d, dict):
        raise ConfigError("gains", str(path), f"holds a {type(d).__name__}; allowed: a table of "
                          'gains, e.g. {"gains": {"k1": 15.0}}')
    if not d:
        raise ConfigError("gains", str(path), "sets no gains (an empty table); allowed: at "
                          "least one of the gains' fields (omit --gains for the defaults)")
    base = base if base is not None else Gains()
    own = controller_gains(d, controller, "gains")
    whose = f" for {controller}" if isinstance(d.get(controller), dict) else ""
    if not own:
        validate.warn(f"{path} sets no gains{whose}: running the defaults of "
                      f"{type(base).__name__}")
        return base
    gains = gains_from_dict(own, base)
    missing = [f.name for f in dataclasses.fields(base) if f.name not in own]
    if missing:
        validate.warn(f"{path} does not set {', '.join(missing)}{whose}: "
                      f"{'this gain takes its' if len(missing) == 1 else 'these gains take their'}"
                      f" default value from {type(base).__name__}")
    return gains


def controller_gains(table: dict, controller: str | None, prefix: str = "gains") -> dict:
    """The gains of ``controller`` in a gains table: its own sub-table
    (``[gains.<controller>]``) when the table has one, else the table's plain
    keys. A sub-table that names no registered controller raises ConfigError."""
    from ftdo_jax.controllers import CONTROLLERS

    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    for k in subs:
        if k not in CONTROLLERS:
            raise ConfigError(f"{prefix}.{k}", "a table", "names no controller; allowed: a "
                              f"table per controller ({', '.join(CONTROLLERS)}) or gains")
    if controller is not None and controller in subs:
        return subs[controller]
    return {k: v for k, v in table.items() if k not in subs}
