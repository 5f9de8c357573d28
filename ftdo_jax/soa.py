"""Struct-of-arrays evaluation of per-sample functions: the batched layout of the one closed loop.

The closed loop is written once, for one sample (``q`` of shape (n,), ``M``
of shape (n, n), ...). ``jax.vmap`` of it keeps every array whole and adds a
batch axis, so on the CPU a 2×2 mass matrix becomes a (B, 2, 2) array that is
stacked, sliced and reduced along its short axes; XLA compiles those into
strided loops that do not vectorise, where the same arithmetic on one
contiguous (B,) array per matrix entry does (docs/performance.md, "What
makes the closed loop fast", and the ``ftdo bench`` rows measure the two).

:func:`soa_call` evaluates the same per-sample function with that second
layout, *struct of arrays*: it traces the function once for one sample
(:func:`jax.make_jaxpr`) and interprets the trace with every per-sample array
replaced by a NumPy object array of its entries, each entry a (B,) array (a
batched value) or a () array (a value shared by the batch, e.g. q_d(t)).
Elementwise primitives act entry by entry; slicing, reshaping, stacking,
transposing and concatenating only rearrange entries (no arithmetic, no copy
in the compiled program); sums, products of small matrices and cumulative sums
become explicit sums of entries; typed PRNG keys are entries too (one key per
sample), so the noise family's draws keep the layout. Calls of a sub-jaxpr
(``jit``, ``checkpoint``, ...) are interpreted inside, whatever their name;
calls with a custom derivative (``jax.custom_jvp``, ``jax.custom_vjp``) run
whole, so that a gradient through them keeps their rule. Rules are keyed by the primitive
objects (``lax.sin_p``), so a primitive that a JAX release renames or replaces
is not matched by a stale name. Any other primitive (a gather, a LAPACK
solve, a loop) runs whole, under ``jax.vmap``, on arrays stacked from its
entries and unstacked again: correct for every function, but in the batch
layout this module avoids; :func:`fallbacks` counts them by name (the tests
assert that a study's closed loop has none). Float64 ``sin`` and ``cos`` of a
batched entry are evaluated by :func:`ftdo_jax.trig.sincos` (both from one
evaluation; XLA's own do not vectorise with the surrounding arithmetic on the
CPU, ``ftdo bench --trig`` compares them), equal to ``jnp.sin`` and
``jnp.cos`` to one unit in the last place.

Values are :class:`Soa` pytrees (entries as children, the per-sample shape as
static data), so they travel through ``lax.scan`` carries, ``jax.grad`` and
``jax.jit`` like any pytree. ``soa_call(f, *args)`` equals
``jax.vmap(f)(*args)`` up to floating-point summation order and the last
place of sin and cos (``tests/test_soa.py``).
"""

from __future__ import annotations

import collections
import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from ftdo_jax.logarithm import log_p as _ftdo_log_p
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

# Every rule is keyed by the primitive object (``lax.sin_p``), not by its name, so
# a primitive that a JAX release renames or replaces is a visible fallback
# (:func:`fallbacks`) rather than a rule that silently stops matching.

_DropVar = getattr(jcore, "DropVar", None) or jax.core.DropVar


def _optional(*names):
    """The primitives called ``names`` that this JAX release defines (``lax.<name>_p``,
    else ``jax.extend.core.primitives.<name>_p``); names it lacks are skipped."""
    from jax.extend.core import primitives

    found = (getattr(lax, n + "_p", None) or getattr(primitives, n + "_p", None) for n in names)
    return tuple(p for p in found if p is not None)


#: Primitives applied entry by entry (operands broadcast against each other).
_ELEMENTWISE = frozenset((
    lax.abs_p, lax.acos_p, lax.acosh_p, lax.add_p, lax.and_p, lax.asin_p, lax.asinh_p,
    lax.atan_p, lax.atan2_p, lax.atanh_p, lax.cbrt_p, lax.ceil_p, lax.clamp_p, lax.clz_p,
    lax.convert_element_type_p, lax.copy_p, lax.cos_p, lax.cosh_p, lax.digamma_p, lax.div_p,
    lax.eq_p, lax.erf_p, lax.erf_inv_p, lax.erfc_p, lax.exp_p, lax.exp2_p, lax.expm1_p,
    lax.floor_p, lax.ge_p, lax.gt_p, lax.imag_p, lax.integer_pow_p, lax.is_finite_p, lax.le_p,
    lax.lgamma_p, lax.log_p, lax.log1p_p, lax.logistic_p, lax.lt_p, lax.max_p, lax.min_p,
    lax.mul_p, lax.ne_p, lax.neg_p, lax.nextafter_p, lax.not_p, lax.or_p,
    lax.population_count_p, lax.pow_p, lax.real_p, lax.reduce_precision_p, lax.rem_p,
    lax.round_p, lax.rsqrt_p, lax.select_n_p, lax.shift_left_p, lax.shift_right_arithmetic_p,
    lax.shift_right_logical_p, lax.sign_p, lax.sin_p, lax.sinh_p, lax.sqrt_p,
    lax.stop_gradient_p, lax.sub_p, lax.tan_p, lax.tanh_p, lax.xor_p,
    # newer than the oldest supported JAX, or outside lax (add_any: jax.extend's add_jaxvals_p;
    # random_fold_in acts key by key: a batch of keys and of messages, one key each)
    *_optional("square", "add_jaxvals", "random_fold_in"),
    _ftdo_log_p,  # ftdo_jax.logarithm's log, entry by entry
))

#: sin and cos: the index of each in the pair that :func:`ftdo_jax.trig.sincos` returns.
_SINCOS = {lax.sin_p: 0, lax.cos_p: 1}

#: The logarithms that a float64 batched entry takes from :mod:`ftdo_jax.logarithm`.
_LOG = frozenset((lax.log_p,))

_REDUCERS = {
    lax.reduce_sum_p: lambda a, b: a + b,
    lax.reduce_prod_p: lambda a, b: a * b,
    lax.reduce_max_p: lax.max,
    lax.reduce_min_p: lax.min,
    lax.reduce_and_p: lambda a, b: a & b,
    lax.reduce_or_p: lambda a, b: a | b,
}

def _primitive_of(fn, *args):
    """The primitive of the one equation that ``fn(*args)`` traces to (for a primitive
    that no public module exports), or None."""
    try:
        eqns = jax.make_jaxpr(fn)(*args).eqns
    except Exception:  # noqa: BLE001 - a JAX without this function: no rule, a fallback
        return None
    return eqns[0].primitive if len(eqns) == 1 else None


#: ``jax.random.wrap_key_data``'s primitive (key data -> typed key), exported by no public module.
_RANDOM_WRAP = _primitive_of(lambda d: jax.random.wrap_key_data(d, impl="threefry2x32"),
                             np.zeros(2, np.uint32))

#: Loops hold a jaxpr too, but run it many times: never inlined as a call.
_LOOPS = frozenset((lax.scan_p, lax.while_p))


def _custom_rule_primitives() -> frozenset:
    """The primitives of ``jax.custom_jvp`` and ``jax.custom_vjp`` calls (found by
    tracing one of each: JAX exports no object for them)."""
    @jax.custom_jvp
    def f(x):
        return x

    f.defjvp(lambda p, t: (p[0], t[0]))

    @jax.custom_vjp
    def g(x):
        return x

    g.defvjp(lambda x: (x, None), lambda _, ct: (ct,))
    eqns = jax.make_jaxpr(lambda x: g(f(x)))(1.0).jaxpr.eqns
    return frozenset(e.primitive for e in eqns)


#: Calls with a custom derivative run whole (under vmap), so that a gradient
#: taken through :func:`soa_call` uses their rule, not their primal's derivative.
_CUSTOM_RULES = _custom_rule_primitives()

_FALLBACKS: collections.Counter = collections.Counter()
_COUNTERS: list = []  # the Counters of the active count_fallbacks() blocks


def fallbacks() -> collections.Counter:
    """Equations run whole under ``jax.vmap`` since the last :func:`reset_fallbacks`
    (or since import), by primitive name.

    They are counted when :func:`soa_call` interprets a trace (once per trace,
    not per execution of a compiled program). A primitive with no
    struct-of-arrays rule is correct but keeps the batch layout that
    :func:`soa_call` exists to avoid, so the closed loop should have none
    (``tests/test_soa.py``)."""
    return collections.Counter(_FALLBACKS)


def reset_fallbacks() -> None:
    """Forget the equations :func:`fallbacks` has counted."""
    _FALLBACKS.clear()


@contextlib.contextmanager
def count_fallbacks():
    """``with count_fallbacks() as c:`` — ``c`` is a Counter, by primitive name, of the
    equations run whole under ``jax.vmap`` inside the block (see :func:`fallbacks`)."""
    counter = collections.Counter()
    _COUNTERS.append(counter)
    try:
        yield counter
    finally:
        _COUNTERS.remove(counter)


def _count_fallback(name: str) -> None:
    _FALLBACKS[name] += 1
    for c in _COUNTERS:
        c[name] += 1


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


def _sub_jaxpr(eqn):
    """``(jaxpr, consts)`` of an equation that is a plain call of a sub-jaxpr (``jit``,
    ``closed_call``, ``checkpoint``/``remat``, any other primitive with one
    jaxpr-valued parameter), else None.

    A call qualifies when its parameters hold exactly one jaxpr (a ``Jaxpr`` or a
    ``ClosedJaxpr``) whose inputs and outputs are the equation's, one for one with
    equal shapes and dtypes, and it is not a loop (``scan``, ``while``), which runs
    its body many times, nor a call with a custom derivative (:data:`_CUSTOM_RULES`).
    """
    if eqn.primitive in _LOOPS or eqn.primitive in _CUSTOM_RULES:
        return None
    subs = [v for v in eqn.params.values() if isinstance(v, (jcore.Jaxpr, jcore.ClosedJaxpr))]
    if len(subs) != 1:
        return None
    sub = subs[0]
    jaxpr, consts = (sub.jaxpr, sub.consts) if isinstance(sub, jcore.ClosedJaxpr) else (sub, ())
    if len(jaxpr.constvars) != len(consts):
        return None

    def same(inner, outer):
        return len(inner) == len(outer) and all(
            tuple(a.aval.shape) == tuple(b.aval.shape) and a.aval.dtype == b.aval.dtype
            for a, b in zip(inner, outer, strict=True))

    if not (same(jaxpr.invars, eqn.invars) and same(jaxpr.outvars, eqn.outvars)):
        return None
    return jaxpr, consts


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
        from :func:`ftdo_jax.trig.sincos`, both from one evaluation per entry, and its
        log from :func:`ftdo_jax.logarithm.log`."""
        if ((prim in _SINCOS or prim in _LOG) and params.get("accuracy") is None
                and jnp.ndim(ents[0]) and ents[0].dtype == jnp.float64):
            x = ents[0]
            if prim in _LOG:
                return _ftdo_log_p.bind(x)
            hit = self.sincos.get(id(x))
            if hit is None or hit[0] is not x:
                hit = self.sincos[id(x)] = (x, sincos(x))
            return hit[1][_SINCOS[prim]]
        return prim.bind(*ents, **params)

    def fallback(self, eqn, grids):
        """Run one equation whole (vmapped over the batch when an operand is batched),
        counted in :func:`fallbacks`."""
        _count_fallback(eqn.primitive.name)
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

    # -- structural rules: (equation, operand grids, params) -> output grids, or None
    #    (no rule for these params: the equation falls back)
    def broadcast_in_dim(self, eqn, grids, p):
        x = grids[0]
        shape, dims = tuple(p["shape"]), tuple(p["broadcast_dimensions"])
        if len(grids) != 1:  # a dynamic shape
            return None
        expanded = [1] * len(shape)
        for d, size in zip(dims, x.shape, strict=True):
            expanded[d] = size
        return [np.broadcast_to(x.reshape(expanded), shape)]

    def reshape(self, eqn, grids, p):
        if len(grids) != 1:
            return None
        return [grids[0].reshape(tuple(p["new_sizes"]))]

    def squeeze(self, eqn, grids, p):
        return [np.squeeze(grids[0], axis=tuple(p["dimensions"]))]

    def transpose(self, eqn, grids, p):
        return [np.transpose(grids[0], tuple(p["permutation"]))]

    def slice(self, eqn, grids, p):
        strides = p["strides"] or (1,) * len(p["start_indices"])
        idx = tuple(slice(s, e, k) for s, e, k in
                    zip(p["start_indices"], p["limit_indices"], strides, strict=True))
        return [grids[0][idx]]

    def rev(self, eqn, grids, p):
        return [np.flip(grids[0], axis=tuple(p["dimensions"]))]

    def concatenate(self, eqn, grids, p):
        return [np.concatenate(grids, axis=p["dimension"])]

    def stack(self, eqn, grids, p):
        return [np.stack(grids, axis=p["axis"])]

    def unstack(self, eqn, grids, p):
        x = grids[0]
        return [np.take(x, i, axis=p["axis"]) for i in range(x.shape[p["axis"]])]

    def split(self, eqn, grids, p):
        cuts = np.cumsum(p["sizes"])[:-1]
        return list(np.split(grids[0], cuts, axis=p["axis"]))

    def iota(self, eqn, grids, p):
        shape, dim = tuple(p["shape"]), p["dimension"]
        if grids:  # a dynamic shape
            return None
        vals = np.broadcast_to(
            np.arange(shape[dim]).reshape([-1 if i == dim else 1 for i in range(len(shape))]),
            shape).astype(p["dtype"])
        return [_const_grid(vals)]

    def bitcast_convert_type(self, eqn, grids, p):
        """Entry by entry when the bit width is kept (a float64 from a uint64, as
        ``jax.random.uniform`` builds it); other widths change the shape: no rule."""
        if eqn.invars[0].aval.dtype.itemsize != eqn.outvars[0].aval.dtype.itemsize:
            return None
        return [self.elementwise(eqn.primitive, grids, p)]

    def random_wrap(self, eqn, grids, p):
        """Typed keys from key data: the data's trailing axes (the key's own shape)
        stacked under each key's entry, one ``random_wrap`` per key entry."""
        x = grids[0]
        n = len(eqn.outvars[0].aval.shape)
        out = np.empty(x.shape[:n], dtype=object)
        for idx in np.ndindex(out.shape):
            ents = _bcast(list(x[idx].reshape(-1)), self.batch)
            data = jnp.stack(ents, axis=-1).reshape(jnp.shape(ents[0]) + x.shape[n:])
            out[idx] = eqn.primitive.bind(data, **p)
        return [out]

    def random_bits(self, eqn, grids, p):
        """Bits of each key entry: ``random_bits`` of a (B,) batch of keys is (B,) +
        ``shape``, the batch of each key's bits (as under ``jax.vmap``), split into
        entries."""
        keys, shape = grids[0], tuple(p["shape"])
        out = np.empty(tuple(eqn.outvars[0].aval.shape), dtype=object)
        for idx in np.ndindex(keys.shape):
            k = keys[idx]
            bits = eqn.primitive.bind(k, **p)
            flat = bits.reshape(jnp.shape(k) + (-1,))
            for i, sub in enumerate(np.ndindex(shape)):
                out[idx + sub] = flat[..., i]
        return [out]

    def pad(self, eqn, grids, p):
        x, val = grids
        pv = val.reshape(())[()]
        cfg = p["padding_config"]
        if any(i != 0 for _, _, i in cfg) or any(lo < 0 or hi < 0 for lo, hi, _ in cfg):
            return None
        out = np.empty(tuple(s + lo + hi for s, (lo, hi, _) in zip(x.shape, cfg, strict=True)),
                       object)
        out.fill(pv)
        out[tuple(slice(lo, lo + s) for s, (lo, _, _) in zip(x.shape, cfg, strict=True))] = x
        return [out]

    def reduce(self, eqn, grids, p):
        x, axes = grids[0], tuple(p["axes"])
        if any(x.shape[a] == 0 for a in axes):
            return None
        op = _REDUCERS[eqn.primitive]
        keep = [d for d in range(x.ndim) if d not in axes]
        xt = np.transpose(x, keep + list(axes)).reshape([x.shape[d] for d in keep] + [-1])
        out = np.empty(xt.shape[:-1], dtype=object)
        for idx in np.ndindex(out.shape):
            row = _bcast(list(xt[idx]), self.batch)
            out[idx] = functools.reduce(op, row)
        return [out]

    def cumsum(self, eqn, grids, p):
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

    def dot_general(self, eqn, grids, p):
        lhs, rhs = grids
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
        return [out.reshape(tuple(nb) + tuple(nlf) + tuple(nrf))]

    def eval(self, jaxpr, consts, args):
        env = {}
        for v, c in zip(jaxpr.constvars, consts, strict=True):
            env[v] = c
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            grids = [self.read(env, v) for v in eqn.invars]
            prim = eqn.primitive
            outs = None
            if prim in _ELEMENTWISE and not prim.multiple_results:
                outs = [self.elementwise(prim, grids, eqn.params)]
            elif prim in _RULES:
                outs = _RULES[prim](self, eqn, grids, eqn.params)
            else:
                sub = _sub_jaxpr(eqn)
                if sub is not None:
                    jx, cs = sub
                    outs = self.eval(jx, [_const_grid(c) for c in cs], grids)
            if outs is None:
                outs = self.fallback(eqn, grids)
            for v, o in zip(eqn.outvars, outs, strict=True):
                if not isinstance(v, _DropVar):
                    env[v] = o
        return [self.read(env, v) for v in jaxpr.outvars]


#: Structural rules by primitive: ``rule(interpreter, equation, grids, params)``.
_RULES = {
    lax.broadcast_in_dim_p: _Interpreter.broadcast_in_dim,
    lax.reshape_p: _Interpreter.reshape,
    lax.squeeze_p: _Interpreter.squeeze,
    lax.transpose_p: _Interpreter.transpose,
    lax.slice_p: _Interpreter.slice,
    lax.rev_p: _Interpreter.rev,
    lax.concatenate_p: _Interpreter.concatenate,
    lax.iota_p: _Interpreter.iota,
    lax.pad_p: _Interpreter.pad,
    lax.cumsum_p: _Interpreter.cumsum,
    lax.dot_general_p: _Interpreter.dot_general,
    **dict.fromkeys(_REDUCERS, _Interpreter.reduce),
    lax.bitcast_convert_type_p: _Interpreter.bitcast_convert_type,
    **({_RANDOM_WRAP: _Interpreter.random_wrap} if _RANDOM_WRAP is not None else {}),
    # newer than the oldest supported JAX, or outside lax
    **dict.fromkeys(_optional("random_bits"), _Interpreter.random_bits),
    **{p: rule for name, rule in (("stack", _Interpreter.stack), ("unstack", _Interpreter.unstack),
                                  ("split", _Interpreter.split)) for p in _optional(name)},
}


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


__all__ = ["Soa", "batched", "count_fallbacks", "fallbacks", "reset_fallbacks", "shared",
           "soa_call", "soa_map", "spread", "tree_batched", "tree_shared", "tree_unbatch",
           "unbatch"]
