"""Whether values are concrete or traced (inside ``jit``, ``vmap`` or ``grad``).

Input checks run on concrete values only: a traced value has no number to
check, so every check asks these helpers first and skips what is traced.
"""

from __future__ import annotations

import jax
import numpy as np


def is_concrete(tree) -> bool:
    """True when no leaf of ``tree`` is a JAX tracer (its values can be read)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def concrete_array(v):
    """``v`` as a float NumPy array, or None when it is traced or not numbers."""
    try:
        return np.asarray(v, dtype=float)
    except Exception:  # a tracer, or not numbers
        return None


def is_differentiated(tree) -> bool:
    """True when a leaf of ``tree`` is traced by forward- or reverse-mode
    differentiation (a JVP or linearize tracer, possibly under vmap or jit)."""
    for x in jax.tree_util.tree_leaves(tree):
        t = x
        while isinstance(t, jax.core.Tracer):
            if type(t).__name__ in ("JVPTracer", "LinearizeTracer"):
                return True
            t = getattr(t, "primal", None) if hasattr(t, "primal") else getattr(t, "val", None)
    return False
