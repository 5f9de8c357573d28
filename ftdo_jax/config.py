"""TOML configuration -> pytrees, with validation.

A config file has up to these tables (every key optional)::

    [simulation]   controller, t_final, dt, eps, q0, dq0, save_every, dtype
    [arm]          TwoLinkArm fields (m1 m2 l1 l2 I1 I2 r1 r2 g), or kind = "..."
    [gains]        Gains fields (k0 k1 alpha beta kappa1..4 alpha1 beta1 m n)
    [reference]    amplitude, frequency, phase, offset (per joint)
    [disturbance]  kind = "sinusoid" | "constant" | "multisine" | "none", and
                   that force's fields

Other tools add their own tables through ``register_section``. Unknown tables
and keys raise :class:`~ftdo_jax.errors.ConfigError`.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Callable

from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.disturbance import ConstantForce, MultiSineForce, NoForce, SinusoidForce
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains, gains_from_dict
from ftdo_jax.reference import SinusoidReference

SIMULATION_KEYS = ("controller", "t_final", "dt", "eps", "q0", "dq0", "save_every", "dtype")

#: Known top-level tables and the keys each accepts (None: checked by its builder).
SECTIONS: dict[str, tuple | None] = {
    "simulation": SIMULATION_KEYS,
    "arm": None,
    "gains": None,
    "reference": None,
    "disturbance": None,
}

DISTURBANCES = {
    "sinusoid": SinusoidForce,
    "constant": ConstantForce,
    "multisine": MultiSineForce,
    "none": NoForce,
}

#: Arm builders by ``kind`` (``--arm`` on the CLI). Each takes (spec, table).
ARM_KINDS: dict[str, Callable] = {}


def register_section(name: str, keys: tuple | None = None) -> None:
    """Allow a top-level table ``name`` (with ``keys``, or any when None)."""
    SECTIONS[name] = keys


def register_arm_kind(prefix: str, builder: Callable) -> None:
    """Register ``builder(spec: str, table: dict) -> arm`` for specs starting with ``prefix``."""
    ARM_KINDS[prefix] = builder


def load_toml(path) -> dict:
    """Read and check a config file: known tables and keys only."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError("config", str(path), "file not found")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError("config", str(path), f"is not valid TOML ({exc})") from None
    for section, table in data.items():
        if section not in SECTIONS:
            raise ConfigError(section, table, f"unknown table; allowed: {', '.join(SECTIONS)}")
        if not isinstance(table, dict):
            raise ConfigError(section, table, "must be a table")
        keys = SECTIONS[section]
        if keys is not None:
            for k in table:
                if k not in keys:
                    raise ConfigError(f"{section}.{k}", table[k],
                                      f"unknown key; allowed: {', '.join(keys)}")
    return data


def _dataclass_from_table(cls, table: dict, prefix: str):
    fields = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in table.items():
        if k not in fields:
            allowed = ", ".join(sorted(fields)) or "(none)"
            raise ConfigError(f"{prefix}.{k}", v, f"unknown key; allowed: {allowed}")
        if isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{prefix}.{k}", v, "must be a number or a list of numbers")
        kw[k] = v
    return cls(**kw)


def arm_from_spec(spec: str = "two_link", table: dict | None = None):
    """An arm from a CLI spec (``two_link``, or a registered kind) and a table."""
    table = dict(table or {})
    spec = table.pop("kind", spec) if spec in (None, "two_link") else spec
    if spec in (None, "two_link"):
        return _dataclass_from_table(TwoLinkArm, table, "arm")
    for prefix, builder in ARM_KINDS.items():
        if str(spec).startswith(prefix):
            return builder(str(spec), table)
    kinds = ", ".join(["two_link", *ARM_KINDS])
    raise ConfigError("arm", spec, f"unknown arm; allowed: {kinds}")


def disturbance_from_table(table: dict | None):
    """A force from a ``[disturbance]`` table (default: the paper's)."""
    table = dict(table or {})
    kind = table.pop("kind", "sinusoid")
    if kind not in DISTURBANCES:
        raise ConfigError("disturbance.kind", kind, f"unknown; allowed: {', '.join(DISTURBANCES)}")
    return _dataclass_from_table(DISTURBANCES[kind], table, "disturbance")


def reference_from_table(table: dict | None):
    """A sinusoidal reference from a ``[reference]`` table (default [sin t, cos t])."""
    return _dataclass_from_table(SinusoidReference, dict(table or {}), "reference")


def load_gains_file(path, base=None):
    """Gains from a JSON file (``ftdo tune``'s gains.json) or a TOML ``[gains]`` table."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError("gains", str(path), "file not found")
    text = p.read_text()
    try:
        if p.suffix == ".json":
            d = json.loads(text)
            d = d.get("gains", d)
        else:
            d = tomllib.loads(text)
            d = d.get("gains", d)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("gains", str(path), f"is not valid JSON/TOML ({exc})") from None
    if not isinstance(d, dict):
        raise ConfigError("gains", str(path), "must hold a table of gains")
    return gains_from_dict(d, base if base is not None else Gains())
