"""Struct-of-arrays evaluation of per-sample functions: the batched layout of the one closed loop.

The closed loop is written once, for one sample (``q`` of shape (n,), ``M``
of shape (n, n), ...). ``jax.vmap`` of it keeps every array whole and adds a
batch axis, so on the CPU a 2×2 mass matrix becomes a (B, 2, 2) array that is
stacked, sliced and reduced along its short axes; XLA compiles those into
strided loops that do not vectorise, 3–5× slower than the same arithmetic on
one contiguous (B,) array per matrix entry.

:func:`soa_call` evaluates the same per-sample function with that second
layout, *struct of arrays*: it traces the function once for one sample
(:func:`jax.make_jaxpr`) and interprets the trace with every per-sample array
replaced by a NumPy object array of its entries, each entry a (B,) array (a
batched value) or a () array (a value shared by the batch, e.g. q_d(t)).
Elementwise primitives act entry by entry; slicing, reshaping, stacking,
transposing and concatenating only rearrange entries (no arithmetic, no copy
in the compiled program); sums, products of small matrices and cumulative sums
become explicit sums of entries. Any other primitive (a gather, a solve, a
random draw, a custom derivative) runs whole, under ``jax.vmap``, on arrays
stacked from its entries and unstacked again: correct for every function,
fast for the ones written with elementwise arithmetic. Float64 ``sin`` and
``cos`` of a batched entry are evaluated by :func:`ftdo_jax.trig.sincos`
(both from one evaluation; XLA's own took a third of a study step's time on
the CPU, ``ftdo bench --trig``), equal to ``jnp.sin`` and ``jnp.cos`` to one unit in the
last place.

Values are :class:`Soa` pytrees (entries as children, the per-sample shape as
static data), so they travel through ``lax.scan`` carries, ``jax.grad`` and
``jax.jit`` like any pytree. ``soa_call(f, *args)`` equals
``jax.vmap(f)(*args)`` up to floating-point summation order and the last
place of sin and cos (``tests/test_soa.py``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from ftdo_jax.trig import sincos


@jax.tree_util.register_pytree_node_class
class Soa:
    """A per-sample array of shape ``shape`` stored as its entries (row-major).

    Attributes:
      entries: tuple of ``prod(shape)`` arrays, each of shape (B,) (batched)
        or () (shared by the batch).
      shape: the per-sample shape (static).
    """

    __slots__ = ("entries", "shape")

    def __init__(self, entries, shape):
        self.entries = tuple(entries)
        self.shape = tuple(shape)

    def tree_flatten(self):
        return self.entries, self.shape

    @classmethod
    def tree_unflatten(cls, shape, entries):
        return cls(entries, shape)

    def __repr__(self):
        return f"Soa(shape={self.shape}, entries={len(self.entries)})"

    @property
    def dtype(self):
        return jnp.result_type(self.entries[0]) if self.entries else None

    def grid(self) -> np.ndarray:
        """The entries as an object array of shape ``shape``."""
        return _obj(self.entries, self.shape)

    @classmethod
    def from_grid(cls, grid) -> "Soa":
        """From an object array of entries (or one entry: a per-sample scalar)."""
        if not isinstance(grid, np.ndarray):
            return cls((grid,), ())
        return cls(tuple(grid.reshape(-1)), grid.shape)

    def __getitem__(self, index) -> "Soa":
        """Static indexing of the per-sample array (``x[0]``: the first joint's (B,) entry)."""
        return Soa.from_grid(self.grid()[index])


def batched(x, axis: int = 0) -> Soa:
    """An :class:`Soa` of a batched array (batch on ``axis``; per-sample shape the rest)."""
    x = jnp.moveaxis(jnp.asarray(x), axis, -1)
    shape, b = x.shape[:-1], x.shape[-1]
    flat = x.reshape(-1, b)
    return Soa(tuple(flat[i] for i in range(flat.shape[0])), shape)


def shared(x) -> Soa:
    """An :class:`Soa` of an array shared by every sample."""
    x = jnp.asarray(x)
    flat = x.reshape(-1)
    return Soa(tuple(flat[i] for i in range(flat.shape[0])), x.shape)


def unbatch(s: Soa, batch: int | None = None, axis: int = 0):
    """The batched array of an :class:`Soa` (batch on ``axis``); entries shared by the
    batch are broadcast to ``batch`` (required when every entry is shared)."""
    b = batch if batch is not None else _batch_of(s.entries)
    if b is None:
        raise ValueError("unbatch: every entry is shared; pass batch")
    cols = [jnp.broadcast_to(e, (b,)) for e in s.entries]
    dtype = s.dtype if cols else jnp.result_type(float)
    x = jnp.stack(cols, axis=-1) if cols else jnp.zeros((b, 0), dtype)
    x = x.reshape((b,) + s.shape)
    return jnp.moveaxis(x, 0, axis)


def spread(tree, batch: int):
    """Every entry of the :class:`Soa` leaves of ``tree`` broadcast to (``batch``,)."""
    def one(s):
        return Soa([e if jnp.ndim(e) else jnp.broadcast_to(e, (batch,)) for e in s.entries],
                   s.shape)
    return jax.tree_util.tree_map(one, tree, is_leaf=is_soa)


def is_soa(x) -> bool:
    return isinstance(x, Soa)


def tree_batched(tree, axis: int = 0):
    """Every array leaf of ``tree`` as a batched :class:`Soa`."""
    return jax.tree_util.tree_map(lambda x: batched(x, axis), tree)


def tree_shared(tree):
    """Every array leaf of ``tree`` as a shared :class:`Soa`."""
    return jax.tree_util.tree_map(shared, tree)


def tree_unbatch(tree, batch: int | None = None, axis: int = 0):
    """Every :class:`Soa` in ``tree`` back to a batched array."""
    return jax.tree_util.tree_map(lambda s: unbatch(s, batch, axis), tree, is_leaf=is_soa)


def _batch_of(entries):
    for e in entries:
        if jnp.ndim(e):
            return e.shape[0]
    return None


# --------------------------------------------------------------------------- the interpreter

#: Primitives applied entry by entry (their per-sample operands all have one shape).
_ELEMENTWISE = frozenset("""
abs acos acosh add add_any and asin asinh atan atan2 atanh cbrt ceil clamp convert_element_type
copy copy_p cos cosh div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow
is_finite le lgamma digamma log log1p logistic lt max min mul ne neg nextafter not or pow real
reduce_precision rem round rsqrt select_n shift_left shift_right_arithmetic shift_right_logical
sign sin sinh sqrt square stop_gradient sub tan tanh xor population_count clz
""".split())

#: sin and cos: the index of each in the pair that :func:`ftdo_jax.trig.sincos` returns.
_SINCOS = {"sin": 0, "cos": 1}

_REDUCERS = {
    "reduce_sum": lambda a, b: a + b,
    "reduce_prod": lambda a, b: a * b,
    "reduce_max": lax.max,
    "reduce_min": lax.min,
    "reduce_and": lambda a, b: a & b,
    "reduce_or": lambda a, b: a | b,
}


def _obj(entries, shape) -> np.ndarray:
    """An object array of ``shape`` holding ``entries`` (row-major), never converting them."""
    out = np.empty(len(entries), dtype=object)
    for i, e in enumerate(entries):
        out[i] = e
    return out.reshape(shape)


def _const_grid(value) -> np.ndarray:
    """Entries of a constant of the trace: a NumPy value, or a JAX array or tracer
    closed over by the function (shared by the batch)."""
    a = value if isinstance(value, (jax.Array, jax.core.Tracer)) else np.asarray(value)
    flat = a.reshape(-1)
    return _obj([flat[i] for i in range(flat.shape[0])], a.shape)


def _bcast(entries, b):
    """Entries of one elementwise op with equal shapes: broadcast shared ones if any is
    batched (an op on shared entries only stays shared: computed once, not per sample)."""
    batched = [bool(jnp.ndim(e)) for e in entries]
    if b is None or all(batched) or not any(batched):
        return entries
    return [e if is_batched else _spread(e, b)
            for e, is_batched in zip(entries, batched, strict=True)]


def _spread(e, b):
    """A shared entry broadcast to the batch (XLA fuses the broadcast into its consumer)."""
    return jnp.broadcast_to(e, (b,))


class _Interpreter:
    def __init__(self, batch):
        self.batch = batch
        self.sincos = {}  # id(entry) -> (entry, (sin, cos)): one evaluation per entry

    # -- helpers
    def read(self, env, v):
        if isinstance(v, jcore.Literal):
            return _const_grid(np.asarray(v.val, dtype=v.aval.dtype))
        return env[v]

    def elementwise(self, prim, grids, params):
        shape = np.broadcast_shapes(*(g.shape for g in grids))
        grids = [np.broadcast_to(g, shape) for g in grids]
        out = np.empty(shape, dtype=object)
        for idx in np.ndindex(shape):
            ents = _bcast([g[idx] for g in grids], self.batch)
            out[idx] = self.bind(prim, ents, params)
        return out

    def bind(self, prim, ents, params):
        """One elementwise op on entries; float64 sin and cos of a batched entry come
        from :func:`ftdo_jax.trig.sincos`, both from one evaluation per entry."""
        if (prim.name in _SINCOS and params.get("accuracy") is None and jnp.ndim(ents[0])
                and ents[0].dtype == jnp.float64):
            x = ents[0]
            hit = self.sincos.get(id(x))
            if hit is None or hit[0] is not x:
                hit = self.sincos[id(x)] = (x, sincos(x))
            return hit[1][_SINCOS[prim.name]]
        return prim.bind(*ents, **params)

    def fallback(self, eqn, grids):
        """Run one equation whole (vmapped over the batch when an operand is batched)."""
        b = self.batch
        args, axes = [], []
        for g, v in zip(grids, eqn.invars, strict=True):
            aval = v.aval
            ents = list(g.reshape(-1))
            if any(jnp.ndim(e) for e in ents):
                cols = [jnp.broadcast_to(e, (b,)) for e in ents]
                arr = (jnp.stack(cols, axis=-1) if cols else jnp.zeros((b, 0), aval.dtype))
                args.append(arr.reshape((b,) + tuple(aval.shape)))
                axes.append(0)
            else:
                arr = jnp.stack(ents) if ents else jnp.zeros((0,), aval.dtype)
                args.append(arr.reshape(aval.shape))
                axes.append(None)
        bind_params = eqn.primitive.get_bind_params(eqn.params)

        def run(*a):
            with eqn.ctx.manager:
                out = eqn.primitive.bind(*a, **bind_params)
            return out if eqn.primitive.multiple_results else [out]

        if any(ax is not None for ax in axes):
            outs = jax.vmap(run, in_axes=axes, out_axes=0)(*args)
            batched_out = True
        else:
            outs = run(*args)
            batched_out = False
        res = []
        for o, v in zip(outs, eqn.outvars, strict=True):
            shape = tuple(v.aval.shape)
            if batched_out:
                flat = o.reshape(b, -1)
                ents = [flat[:, i] for i in range(flat.shape[1])]
            else:
                flat = o.reshape(-1)
                ents = [flat[i] for i in range(flat.shape[0])]
            res.append(_obj(ents, shape))
        return res

    # -- structural rules, each returning a list of output grids
    def rule(self, name, eqn, grids, p):
        if name == "broadcast_in_dim":
            (x,) = grids[:1]
            shape, dims = tuple(p["shape"]), tuple(p["broadcast_dimensions"])
            expanded = [1] * len(shape)
            for d, size in zip(dims, x.shape, strict=True):
                expanded[d] = size
            return [np.broadcast_to(x.reshape(expanded), shape)]
        if name == "reshape":
            return [grids[0].reshape(tuple(p["new_sizes"]))]
        if name == "squeeze":
            return [np.squeeze(grids[0], axis=tuple(p["dimensions"]))]
        if name == "expand_dims":
            return [np.expand_dims(grids[0], tuple(p["dimensions"]))]
        if name == "transpose":
            return [np.transpose(grids[0], tuple(p["permutation"]))]
        if name == "slice":
            strides = p["strides"] or (1,) * len(p["start_indices"])
            idx = tuple(slice(s, e, k) for s, e, k in
                        zip(p["start_indices"], p["limit_indices"], strides, strict=True))
            return [grids[0][idx]]
        if name == "rev":
            return [np.flip(grids[0], axis=tuple(p["dimensions"]))]
        if name == "concatenate":
            return [np.concatenate(grids, axis=p["dimension"])]
        if name == "stack":
            return [np.stack(grids, axis=p["axis"])]
        if name == "unstack":
            x = grids[0]
            return [np.take(x, i, axis=p["axis"]) for i in range(x.shape[p["axis"]])]
        if name == "split":
            x, axis = grids[0], p["axis"]
            cuts = np.cumsum(p["sizes"])[:-1]
            return list(np.split(x, cuts, axis=axis))
        if name == "iota":
            shape, dim = tuple(p["shape"]), p["dimension"]
            vals = np.broadcast_to(
                np.arange(shape[dim]).reshape([-1 if i == dim else 1 for i in range(len(shape))]),
                shape).astype(p["dtype"])
            return [_const_grid(vals)]
        if name == "pad":
            x, val = grids
            pv = val.reshape(())[()]
            cfg = p["padding_config"]
            if any(i != 0 for _, _, i in cfg) or any(lo < 0 or hi < 0 for lo, hi, _ in cfg):
                return None
            out = np.empty(tuple(s + lo + hi for s, (lo, hi, _) in zip(x.shape, cfg, strict=True)), object)
            out.fill(pv)
            out[tuple(slice(lo, lo + s) for s, (lo, _, _) in zip(x.shape, cfg, strict=True))] = x
            return [out]
        if name in _REDUCERS:
            x, axes = grids[0], tuple(p["axes"])
            if any(x.shape[a] == 0 for a in axes):
                return None
            op = _REDUCERS[name]
            keep = [d for d in range(x.ndim) if d not in axes]
            xt = np.transpose(x, keep + list(axes)).reshape([x.shape[d] for d in keep] + [-1])
            out = np.empty(xt.shape[:-1], dtype=object)
            for idx in np.ndindex(out.shape):
                row = _bcast(list(xt[idx]), self.batch)
                out[idx] = functools.reduce(op, row)
            return [out]
        if name == "cumsum":
            x, axis = grids[0], p["axis"]
            if p.get("reverse"):
                x = np.flip(x, axis)
            xm = np.moveaxis(x, axis, 0)
            out = np.empty(xm.shape, dtype=object)
            for idx in np.ndindex(xm.shape[1:]):
                acc = None
                for i in range(xm.shape[0]):
                    e = xm[(i,) + idx]
                    acc = e if acc is None else sum(_bcast([acc, e], self.batch))
                    out[(i,) + idx] = acc
            out = np.moveaxis(out, 0, axis)
            return [np.flip(out, axis) if p.get("reverse") else out]
        if name == "dot_general":
            return [self.dot_general(grids[0], grids[1], p)]
        if name in ("jit", "pjit", "closed_call", "core_call", "remat", "checkpoint"):
            sub = p.get("jaxpr") or p.get("call_jaxpr")
            if sub is None:
                return None
            closed = sub if hasattr(sub, "consts") else None
            jaxpr = sub.jaxpr if closed is not None else sub
            consts = [_const_grid(c) for c in closed.consts] if closed is not None else []
            return self.eval(jaxpr, consts, grids)
        return None

    def dot_general(self, lhs, rhs, p):
        (lc, rc), (lb, rb) = p["dimension_numbers"]
        lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
        rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
        L = np.transpose(lhs, list(lb) + lf + list(lc))
        R = np.transpose(rhs, list(rb) + list(rc) + rf)
        nb = [lhs.shape[d] for d in lb]
        nlf, nrf = [lhs.shape[d] for d in lf], [rhs.shape[d] for d in rf]
        k = int(np.prod([lhs.shape[d] for d in lc], dtype=int))
        L = L.reshape((int(np.prod(nb, dtype=int)), int(np.prod(nlf, dtype=int)), k))
        R = R.reshape((int(np.prod(nb, dtype=int)), k, int(np.prod(nrf, dtype=int))))
        out = np.empty((L.shape[0], L.shape[1], R.shape[2]), dtype=object)
        for bi in range(L.shape[0]):
            for i in range(L.shape[1]):
                for j in range(R.shape[2]):
                    acc = None
                    for kk in range(k):
                        a, c = _bcast([L[bi, i, kk], R[bi, kk, j]], self.batch)
                        term = a * c
                        acc = term if acc is None else acc + term
                    if acc is None:
                        acc = jnp.zeros((), p.get("preferred_element_type") or jnp.float32)
                    out[bi, i, j] = acc
        return out.reshape(tuple(nb) + tuple(nlf) + tuple(nrf))

    def eval(self, jaxpr, consts, args):
        env = {}
        for v, c in zip(jaxpr.constvars, consts, strict=True):
            env[v] = c
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            grids = [self.read(env, v) for v in eqn.invars]
            name = eqn.primitive.name
            outs = None
            if name in _ELEMENTWISE and not eqn.primitive.multiple_results:
                outs = [self.elementwise(eqn.primitive, grids, eqn.params)]
            else:
                outs = self.rule(name, eqn, grids, eqn.params)
            if outs is None:
                outs = self.fallback(eqn, grids)
            for v, o in zip(eqn.outvars, outs, strict=True):
                if not isinstance(v, jcore.DropVar):
                    env[v] = o
        return [self.read(env, v) for v in jaxpr.outvars]


def _aval(s):
    if isinstance(s, Soa):
        return jax.ShapeDtypeStruct(s.shape, s.dtype)
    x = jnp.asarray(s)
    return jax.ShapeDtypeStruct(x.shape, x.dtype)


def soa_call(f, *args, spread: bool = False):
    """``f`` (written for one sample) evaluated on struct-of-arrays arguments.

    Args:
      f: a function of pytrees of arrays, written for one sample.
      *args: pytrees whose leaves are :class:`Soa` (batched or shared entries)
        or arrays (shared by every sample).
      spread: broadcast every output entry to (B,) (for values that become a
        ``lax.scan`` carry, whose entry shapes must not change between steps).

    Returns:
      ``f``'s output pytree with every array leaf an :class:`Soa`: entries
      are (B,) where they depend on a batched input (or ``spread``), () otherwise.
    """
    leaves, tree = jax.tree_util.tree_flatten(args, is_leaf=is_soa)
    grids, batch = [], None
    for leaf in leaves:
        s = leaf if isinstance(leaf, Soa) else shared(leaf)
        batch = batch if batch is not None else _batch_of(s.entries)
        grids.append(s.grid())
    avals = [_aval(leaf) for leaf in leaves]

    def flat_f(*flat):
        return f(*jax.tree_util.tree_unflatten(tree, flat))

    closed, out_shape = jax.make_jaxpr(flat_f, return_shape=True)(*avals)
    interp = _Interpreter(batch)
    outs = interp.eval(closed.jaxpr, [_const_grid(c) for c in closed.consts], grids)
    out_tree = jax.tree_util.tree_structure(out_shape)
    if spread and batch is not None:
        outs = [_obj([e if jnp.ndim(e) else _spread(e, batch) for e in o.reshape(-1)], o.shape)
                for o in outs]
    return jax.tree_util.tree_unflatten(out_tree, [Soa.from_grid(o) for o in outs])


def soa_map(f, *, spread: bool = False):
    """``soa_call`` as a decorator: ``soa_map(f)(*args) == soa_call(f, *args)``."""
    return functools.wraps(f)(lambda *args: soa_call(f, *args, spread=spread))


__all__ = ["Soa", "batched", "shared", "soa_call", "soa_map", "spread", "tree_batched",
           "tree_shared", "tree_unbatch", "unbatch"]
