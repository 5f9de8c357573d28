"""Controller and observer gains, kept apart from the arm and the state."""

from __future__ import annotations

import dataclasses

import numpy as np

from ftdo_jax._pytree import pytree_dataclass
from ftdo_jax.errors import ConfigError
from ftdo_jax.tracing import concrete_array, is_concrete


@pytree_dataclass(static=("m", "n"))
class Gains:
    """Gains of B-FTTC (eqs. 15, 21, 38) and the FTDO (eq. 31), paper defaults.

    Leaves (differentiable; a scalar or one value per joint, broadcast):
      k0, k1: linear gains of the kinematic and torque laws (> 0).
      alpha, beta: fractional-power gains α, β (> 0).
      kappa1 … kappa4: diagonal observer gains κ1 … κ4, per joint (> 0).
      alpha1: observer exponent α1 ∈ (0, 1).
      beta1: observer exponent β1 > 1.

    Static (hashed, not traced):
      m, n: positive odd integers with m < n; the exponent m/n.
    """

    k0: float = 0.5
    k1: float = 15.0
    alpha: float = 20.0
    beta: float = 5.0
    kappa1: tuple = (35.0, 35.0)
    kappa2: tuple = (4.0, 4.0)
    kappa3: tuple = (5.0, 5.0)
    kappa4: tuple = (100.0, 1000.0)
    alpha1: float = 0.6
    beta1: float = 2.0
    m: int = 9
    n: int = 13

    @property
    def mn(self) -> float:
        """The exponent m/n."""
        return self.m / self.n

    def for_joints(self, n_joints: int) -> "Gains":
        """These gains on an arm of ``n_joints`` joints (see :func:`per_joint`).

        Scalars apply to every joint unchanged; a per-joint gain of length L
        gives joint j (0-based) its entry min(j, L − 1): the paper's two-link
        κ4 = (100, 1000) becomes (100, 1000, 1000) on three joints, every
        joint beyond the second taking the distal joint's value.
        """
        kw = {f.name: per_joint(getattr(self, f.name), n_joints)
              for f in dataclasses.fields(self) if f.name not in ("m", "n")}
        return dataclasses.replace(self, **kw)

    @classmethod
    def stack(cls, gains_list) -> "Gains":
        """One batched ``Gains`` from a list: every leaf gets a leading axis.

        Within one field, scalars and per-joint vectors are broadcast to a
        common shape first, so ``Gains.stack([Gains(), Gains(k1=20.0)])`` has
        ``k1`` of shape (2,) and ``kappa4`` of shape (2, 2). ``m`` and ``n``
        are static and must agree. Use it with ``jax.vmap(..., in_axes=0)``.

        Example:
          >>> batch = Gains.stack([Gains(), Gains(k1=20.0)])
          >>> batch.k1.shape, batch.kappa4.shape
          ((2,), (2, 2))
        """
        import jax.numpy as jnp

        gains_list = list(gains_list)
        if not gains_list:
            raise ConfigError("gains", gains_list, "Gains.stack needs at least one Gains")
        first = gains_list[0]
        for g in gains_list:
            if not isinstance(g, type(first)):
                raise ConfigError("gains", type(g).__name__,
                                  f"Gains.stack needs {type(first).__name__} objects only")
            for name in getattr(first, "__pytree_static__", ()):
                if getattr(g, name) != getattr(first, name):
                    raise ConfigError(f"gains.{name}", getattr(g, name),
                                      f"is static and must equal {getattr(first, name)} "
                                      "in every stacked Gains")
        kw = {}
        for f in dataclasses.fields(first):
            if f.name in getattr(first, "__pytree_static__", ()):
                continue
            vals = np.broadcast_arrays(*[np.asarray(getattr(g, f.name), float)
                                         for g in gains_list])
            kw[f.name] = jnp.stack([jnp.asarray(v) for v in vals])
        return dataclasses.replace(first, **kw)

    def broadcast(self, batch: int) -> "Gains":
        """These gains repeated ``batch`` times along a new leading axis.

        Example:
          >>> Gains().broadcast(3).kappa4.shape
          (3, 2)
        """
        import jax.numpy as jnp

        if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
            raise ConfigError("batch", batch, "must be an integer >= 1")
        kw = {}
        for f in dataclasses.fields(self):
            if f.name in getattr(self, "__pytree_static__", ()):
                continue
            v = jnp.asarray(getattr(self, f.name))
            if not jnp.issubdtype(v.dtype, jnp.floating):
                v = v.astype(jnp.result_type(float))
            kw[f.name] = jnp.broadcast_to(v, (int(batch),) + v.shape)
        return dataclasses.replace(self, **kw)


def per_joint(value, n_joints: int):
    """A gain for ``n_joints`` joints: scalars unchanged (they broadcast),
    a vector of length L extended or cut so joint j takes entry min(j, L − 1).

    Tuples stay tuples of floats; arrays (possibly traced) stay arrays.
    """
    if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)) or n_joints < 1:
        raise ConfigError("n_joints", n_joints, "must be an integer >= 1")
    if np.ndim(value) == 0:
        return value
    if np.ndim(value) != 1 or np.shape(value)[0] < 1:
        raise ConfigError("gains", value, "a gain must be a scalar or one value per joint")
    idx = np.minimum(np.arange(n_joints), np.shape(value)[0] - 1)
    if isinstance(value, (tuple, list)):
        return tuple(float(value[i]) for i in idx)
    return value[idx]


POSITIVE = ("k0", "k1", "alpha", "beta", "kappa1", "kappa2", "kappa3", "kappa4")


#: Gains that enter the bounds T1 … T5 as scalars (eqs. 18, 29, 37): one value
#: for every joint, never per joint.
SCALAR = ("alpha", "beta", "alpha1", "beta1")


def validate_gains(gains: Gains, n_joints: int | None = None) -> Gains:
    """Check the constraints the proofs need; raise ConfigError naming the field.

    k0, k1 and κ1 … κ4 are scalars or one finite value > 0 per joint; α, β,
    α1 and β1 are finite scalars (the bounds take them as such) with α, β > 0,
    α1 ∈ (0, 1), β1 > 1; m < n are positive odd integers.
    Values that are traced (inside jit/vmap/grad) are not checked.
    """
    if not isinstance(gains, Gains):
        raise ConfigError("gains", type(gains).__name__, "must be Gains")
    for name in ("m", "n"):
        v = getattr(gains, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0 or v % 2 == 0:
            raise ConfigError(f"gains.{name}", v, "must be a positive odd integer")
    if gains.m >= gains.n:
        raise ConfigError("gains.m", gains.m, f"must be smaller than gains.n = {gains.n}")
    for name in POSITIVE + ("alpha1", "beta1"):
        v = getattr(gains, name)
        a = concrete_array(v)
        if a is None:
            if not is_concrete(v):
                continue
            raise ConfigError(f"gains.{name}", v, "must be a number or a list of numbers")
        if name in SCALAR and a.ndim != 0:
            raise ConfigError(f"gains.{name}", a.tolist(), "must be a single number (the "
                              "bounds T1 … T5 take it as a scalar), not one per joint")
        if a.ndim > 1 or a.size == 0:
            raise ConfigError(f"gains.{name}", a.tolist(),
                              "must be a number or a flat, non-empty list (one value per joint)")
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"gains.{name}", v, "must be finite (no NaN or inf)")
        if name in POSITIVE and np.any(a <= 0):
            raise ConfigError(f"gains.{name}", v, "must be > 0")
        if n_joints is not None and a.ndim > 0 and a.shape != (n_joints,):
            raise ConfigError(
                f"gains.{name}", v,
                f"must be a scalar or have one value per joint ({n_joints})",
            )
    a1 = concrete_array(gains.alpha1)
    if a1 is not None and not (np.all(a1 > 0) and np.all(a1 < 1)):
        raise ConfigError("gains.alpha1", gains.alpha1, "must lie in (0, 1)")
    b1 = concrete_array(gains.beta1)
    if b1 is not None and not np.all(b1 > 1):
        raise ConfigError("gains.beta1", gains.beta1, "must be > 1")
    return gains


def gains_from_dict(d: dict, base=None, prefix: str = "gains"):
    """Build gains of the type of ``base`` (default ``Gains()``) from a mapping.

    Values are numbers or flat, non-empty lists of numbers (m and n integers);
    unknown keys, strings, booleans, nested or empty lists raise ConfigError
    naming the key.
    """
    base = Gains() if base is None else base
    if not isinstance(d, dict):
        raise ConfigError(prefix, d, "must be a table of gains (name = value)")
    fields = {f.name: f for f in dataclasses.fields(base)}
    kw = {}
    for k, v in d.items():
        if k not in fields:
            raise ConfigError(f"{prefix}.{k}", v, f"unknown key; allowed: {', '.join(fields)}")
        default = getattr(base, k)
        if k in ("m", "n") or (isinstance(default, int) and not isinstance(default, bool)):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{prefix}.{k}", v, "must be a positive odd integer"
                                  if k in ("m", "n") else "must be an integer")
        elif isinstance(v, list):
            if not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                for x in v):
                raise ConfigError(f"{prefix}.{k}", v, "must be a number or a flat, non-empty "
                                  "list of numbers (one per joint)")
            v = tuple(float(x) for x in v)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            v = float(v)
        else:
            raise ConfigError(f"{prefix}.{k}", v, "must be a number or a list of numbers")
        kw[k] = v
    return dataclasses.replace(base, **kw)


def gains_to_dict(gains) -> dict:
    """A JSON-able dict of the gains (inverse of ``gains_from_dict``)."""
    out = {}
    for f in dataclasses.fields(gains):
        v = getattr(gains, f.name)
        if f.name in ("m", "n"):
            out[f.name] = int(v)
            continue
        a = np.asarray(v, dtype=float)
        out[f.name] = a.tolist() if a.ndim else float(a)
    return out
