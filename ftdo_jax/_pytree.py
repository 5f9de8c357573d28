"""A decorator for frozen dataclasses that are JAX pytrees."""

from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(cls=None, *, static: tuple[str, ...] = ()):
    """Make ``cls`` a frozen dataclass registered as a pytree.

    Fields named in ``static`` are metadata (hashed, not traced); every other
    field is a leaf (or a subtree).
    """

    def wrap(c):
        c = dataclasses.dataclass(frozen=True)(c)
        names = [f.name for f in dataclasses.fields(c)]
        data = [n for n in names if n not in static]
        meta = [n for n in names if n in static]
        jax.tree_util.register_dataclass(c, data_fields=data, meta_fields=meta)
        c.replace = lambda self, **kw: dataclasses.replace(self, **kw)
        c.__pytree_static__ = frozenset(meta)
        return c

    return wrap if cls is None else wrap(cls)


def as_arrays(obj, dtype=None):
    """Copy of a pytree dataclass with every data field as one jnp array.

    Tuples and lists of numbers become one array (so a per-joint gain is one
    leaf of shape (n,), which vmap can batch); floating arrays are cast to
    ``dtype`` when given. Static fields and non-dataclass objects pass through.
    """
    import jax.numpy as jnp

    check_dtype(dtype)
    if not dataclasses.is_dataclass(obj):
        return obj
    kw = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if f.name in getattr(obj, "__pytree_static__", ()):
            continue
        if dataclasses.is_dataclass(v):
            kw[f.name] = as_arrays(v, dtype)
            continue
        a = jnp.asarray(v)
        if jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer):
            a = a.astype(dtype) if dtype is not None else a.astype(jnp.result_type(float))
        kw[f.name] = a
    return dataclasses.replace(obj, **kw)


def check_dtype(dtype) -> None:
    """Refuse a 64-bit dtype while JAX's x64 mode is off (it would silently run in 32 bits)."""
    import numpy as np

    from ftdo_jax.errors import ConfigError

    if dtype is None or jax.config.jax_enable_x64:
        return
    if np.dtype(dtype).itemsize == 8 and np.dtype(dtype).kind in "fc":
        raise ConfigError("dtype", str(np.dtype(dtype)), 'needs 64-bit JAX: call '
                          'jax.config.update("jax_enable_x64", True) before any JAX array '
                          "is made, or ask for float32")
