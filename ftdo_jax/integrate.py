"""Fixed-step RK4 and the one rollout of the library.

Vector fields follow diffrax: ``f(t, y, args) -> (dy, aux)`` where ``y`` is any
pytree and ``aux`` a pytree of outputs at (t, y) (torques, estimates) that the
rollout hands to its recorder; RK4 returns the aux of its first stage, which is
evaluated at (t_k, y_k) anyway, so recording costs no extra evaluation.

:func:`rollout` is the only step loop of ftdo-jax: ``simulate``, the batched
rollout, the study engine, the tuner's objective and the worst-case search all
call it. What it keeps is an argument, a :class:`Recorder` (optax's
``init``/``update`` pattern, diffrax's ``SaveAt(fn=...)``): the trajectory, the
online metrics, the tuner's objective terms, or nothing but the final state.
How a batch is laid out is another argument, a :class:`Layout`: one sample (and
``jax.vmap`` outside for a batch), or struct of arrays (:mod:`ftdo_jax.soa`).
Every function the rollout calls per step — the vector field, the recorder,
the divergence check — is written for one sample.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ftdo_jax.soa import soa_call


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


#: Stages 2–4 of classical RK4: input y + a·k_prev at t + a, weight w in the sum.
_STAGE_A = (0.5, 0.5, 1.0)
_STAGE_W = (2.0, 2.0, 1.0)


def time_inputs(inputs: Callable):
    """Mark a vector field's inputs that depend on t and ``args`` alone.

    ``@time_inputs(inputs)`` on ``field(t, y, args, u)`` gives the vector
    field ``f(t, y, args, u=None)`` with ``u = inputs(t, args)`` when ``u`` is
    None (any caller, e.g. diffrax, sees ``f(t, y, args)``), and with
    ``f.time_inputs = inputs``. :func:`rk4_step` then evaluates ``inputs``
    once per distinct stage time (t, t + dt/2, t + dt) and hands each stage its
    value (stages 2 and 3 share t + dt/2), and :func:`rollout` carries the
    value at t + dt on as the next step's value at t: an external force that
    is a function of time (the closed loop's f(t), a study's per-sample
    sinusoids) is evaluated twice per step instead of four times. The value
    carried is the one at t_k + dt, which may differ in the last place from
    t_{k+1} = t0 + (k + 1)·dt, the time the next step's other terms see.
    """

    def mark(field):
        def f(t, y, args, u=None):
            return field(t, y, args, inputs(t, args) if u is None else u)

        f.time_inputs = inputs
        f.__doc__ = field.__doc__
        return f

    return mark


def rk4_step(f, t, y, dt, args, *, compact: bool = False, inputs_at_t=None):
    """One classical Runge–Kutta step. Returns ``(y_next, aux_at_t)``.

    Stages 2–4 run as a ``lax.scan`` over one copy of ``f``: the same
    arithmetic as writing them out (inputs y + (dt/2)·k, sum
    ((k1 + 2 k2) + 2 k3) + k4), but XLA compiles ``f`` twice instead of four
    times, and on the CPU each stage's derivative is materialised once instead
    of being recomputed inside every fused op of the next stage.

    ``compact=True`` runs all four stages in the scan (stage 1 as
    y + 0·0 at t + 0, the sum started from 0 + k1: the same values), so XLA
    compiles ``f`` once: a rollout compiles faster, but ``aux`` is evaluated
    at every stage and the loop runs slower. ``simulate`` (compile-bound) uses
    it; the batched engines (run-time-bound) keep the default.
    ``ftdo bench --rk4-layouts`` measures both (docs/performance.md).
    ``f`` must return a derivative with the shapes of ``y``, as any ODE's does.

    A field marked with :func:`time_inputs` gets its inputs evaluated once per
    distinct stage time (t, t + dt/2, t + dt), the values ``f`` would compute
    itself. ``inputs_at_t``: its inputs at t, carried from the step before (the
    value that step computed at its t + dt, as :func:`rollout` carries it);
    the step then evaluates them at t + dt/2 and t + dt only and returns
    ``(y_next, aux_at_t, inputs at t + dt)``.
    """
    dtype = jax.tree_util.tree_leaves(y)[0].dtype
    inputs = getattr(f, "time_inputs", None)
    if inputs_at_t is not None and inputs is None:
        raise ValueError("rk4_step: inputs_at_t needs a field marked with time_inputs")

    def stage(carry, awu):
        k_prev, acc = carry
        a, w, u = awu
        extra = () if inputs is None else (u,)
        k, aux = f(t + a, _axpy(a, k_prev, y), args, *extra)
        return (k, jax.tree_util.tree_map(lambda s, ki: s + w * ki, acc, k)), aux

    at = {} if inputs_at_t is None else {0.0: inputs_at_t}

    def stage_inputs(offsets, a):
        """``inputs`` at the stage times t + a (``offsets``: a / dt), stacked,
        once per distinct time; None without inputs."""
        if inputs is None:
            return None
        for i, c in enumerate(offsets):
            if c not in at:
                at[c] = inputs(t + a[i], args)
        return jax.tree_util.tree_map(lambda *u: jnp.stack(u), *(at[c] for c in offsets))

    if compact:
        zeros = jax.tree_util.tree_map(jnp.zeros_like, y)
        offsets = (0.0,) + _STAGE_A
        a = jnp.asarray(offsets, dtype) * dt
        w = jnp.asarray((1.0,) + _STAGE_W, dtype)
        (_, acc), auxs = lax.scan(stage, (zeros, zeros), (a, w, stage_inputs(offsets, a)))
        aux = jax.tree_util.tree_map(lambda x: x[0], auxs)
    else:
        k1, aux = f(t, y, args, *([] if inputs_at_t is None else [inputs_at_t]))
        a = jnp.asarray(_STAGE_A, dtype) * dt
        w = jnp.asarray(_STAGE_W, dtype)
        (_, acc), _ = lax.scan(stage, (k1, k1), (a, w, stage_inputs(_STAGE_A, a)))
    y_next = jax.tree_util.tree_map(lambda y0, s: y0 + dt / 6 * s, y, acc)
    if inputs_at_t is not None:
        return y_next, aux, at[_STAGE_A[-1]]
    return y_next, aux


def all_finite(tree):
    """() bool: every leaf of ``tree`` is finite."""
    ok = jnp.array(True)
    for leaf in jax.tree_util.tree_leaves(tree):
        ok = ok & jnp.all(jnp.isfinite(leaf))
    return ok


def _depending_on(source, tree):
    """``tree``, value for value, made to depend on every float leaf of ``source``.

    Each float leaf x of ``tree`` becomes ``where(True, x, s)`` with s a sum of
    ``source``'s float leaves: the same value (XLA folds the select), but under
    ``jax.jvp``, ``jax.vmap`` or ``jax.grad`` with respect to ``source`` the
    loop's initial carry already has the tangents, batch axes and unknowns that
    its body gives it. ``lax.scan`` and its nested scans (the RK4 stages, the
    checkpointed chunks) then reach their fixpoint on the first pass over the
    body instead of transforming it again per level of nesting: for a large
    body (a spatial arm's dynamics) a shorter trace and a somewhat shorter
    compile (docs/spatial.md, "Tuning").
    """
    floats = [x for x in jax.tree_util.tree_leaves(source)
              if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.inexact)]
    if not floats:
        return tree
    s = floats[0].sum()
    for x in floats[1:]:
        s = s + x.sum().astype(s.dtype)

    def seed(x):
        x = jnp.asarray(x)
        if not jnp.issubdtype(x.dtype, jnp.inexact):
            return x
        return jnp.where(True, x, s.astype(x.dtype))

    return jax.tree_util.tree_map(seed, tree)


# --------------------------------------------------------------------------- recorders


class Sample(NamedTuple):
    """What a recorder sees at each iteration of the rollout (one sample).

    Attributes:
      k: () int32 index of the sample, t_k = t0 + k·dt.
      t: () its time [s].
      last: () bool, True for the final sample k = N (recorded after the last
        step; its own step is discarded).
      y: the state at t_k.
      out: the vector field's aux at (t_k, y_k).
    """

    k: Any
    t: Any
    last: Any
    y: Any
    out: Any


class Recorder(NamedTuple):
    """What a rollout keeps: pure functions written for one sample.

    Attributes:
      init: ``init(y0) -> state``, the recorder's state before sample 0.
      update: ``update(state, sample: Sample) -> state``, once per sample
        k = 0 … N − 1 (and N with ``include_final``).
      finalize: ``finalize(state, n_steps) -> result`` after the loop
        (``n_steps`` may be traced).
      save: optional ``save(sample) -> pytree`` kept at every sample and
        returned time-leading (the trajectory); one-sample layout only.
    """

    init: Callable
    update: Callable
    finalize: Callable
    save: Callable | None = None


def _nothing(*_):
    return ()


#: Keeps nothing: the rollout's final state and divergence are the result.
FINAL_STATE = Recorder(init=_nothing, update=lambda state, sample: state, finalize=_nothing)


def trajectory_recorder(fn: Callable | None = None) -> Recorder:
    """Saves ``fn(sample)`` at every kept sample (default ``(sample.y, sample.out)``)."""
    return FINAL_STATE._replace(save=fn or (lambda s: (s.y, s.out)))


# --------------------------------------------------------------------------- layouts


class Layout(NamedTuple):
    """How the rollout applies its per-sample functions.

    Attributes:
      name: "sample" or "soa".
      call: ``call(fn, *args, spread=False)``: ``fn`` (written for one sample)
        applied to the rollout's values.
    """

    name: str
    call: Callable


def _direct(fn, *args, spread: bool = False):
    return fn(*args)


#: One sample: the functions are called as they are (batch with ``jax.vmap`` outside).
SAMPLE = Layout("sample", _direct)
#: Struct of arrays: values are :class:`ftdo_jax.soa.Soa` pytrees, one (B,)
#: array per entry, and every function is evaluated by :func:`ftdo_jax.soa.soa_call`.
SOA = Layout("soa", soa_call)

LAYOUTS = {"sample": SAMPLE, "soa": SOA}


class Rollout(NamedTuple):
    """The result of :func:`rollout`.

    Attributes:
      y: the state at t0 + N·dt (frozen at the last good state if diverged).
      record: ``recorder.finalize`` of the recorder's state.
      saved: ``recorder.save``'s values, time-leading (None without ``save``).
      diverged: () bool; t_diverged: () time of divergence, +inf if never.
    """

    y: Any
    record: Any
    saved: Any
    diverged: Any
    t_diverged: Any


def rollout(f, y0, args, *, dt: float, n_steps, recorder: Recorder = FINAL_STATE,
            layout: Layout = SAMPLE, bounded=None, t0=0.0, include_final: bool = False,
            save_every: int = 1, compact: bool = False, checkpoint=True, tick=None) -> Rollout:
    """Integrate ``f`` with RK4 for ``n_steps`` steps: the one step loop.

    Iteration k (t_k = t0 + k·dt) first applies ``tick`` (a discrete update of
    the state, e.g. a sampled controller's: :mod:`ftdo_jax.sampled`), then takes
    one RK4 step from y_k, hands
    ``Sample(k, t_k, last, y_k, aux_k)`` to the recorder, and keeps the new
    state unless it is non-finite or fails ``bounded``: then the rollout is
    marked diverged at t_k + dt and the state stays frozen at its last good
    value, so no NaN spreads. With ``include_final`` one more iteration
    records the final sample (k = N, ``last`` True) and discards its step, so
    the program holds one copy of ``f``, inside the loop. A field marked with
    :func:`time_inputs` gets its inputs at t_k + dt carried on to step k + 1
    (:func:`rk4_step`'s ``inputs_at_t``), so each step evaluates them twice.

    Args:
      f: vector field ``f(t, y, args) -> (dy, aux)``, for one sample.
      y0: initial state pytree (:class:`~ftdo_jax.soa.Soa` leaves under
        :data:`SOA`).
      args: pytree passed to ``f``.
      dt: step (static).
      n_steps: number of steps: a Python int, or a traced int (the loop is
        then a ``lax.fori_loop`` whose program does not depend on it; no
        ``save``, no reverse-mode gradient).
      recorder: what to keep (:class:`Recorder`; default the final state only).
      layout: :data:`SAMPLE` or :data:`SOA`.
      bounded: optional per-sample ``y -> bool`` (False = diverged).
      t0: initial time.
      include_final: also record the final sample (see above).
      save_every: keep every k-th saved sample (bounds memory; must divide
        ``n_steps``); the recorder's ``update`` still sees every sample.
      compact: one copy of ``f`` in the step (:func:`rk4_step`).
      checkpoint: ``True``: each iteration under ``jax.checkpoint``, so reverse
        mode keeps one carry per step and recomputes the step's stages
        (O(N) carries instead of every stage's intermediates); an int K > 0:
        also checkpoint chunks of K iterations, which keeps one carry per
        chunk plus one chunk's (O(N/K + K)); ``False``: none. Values are the
        same either way, and nothing changes without differentiation.
      tick: optional per-sample ``tick(k, t, y, args) -> y``, applied at every
        iteration before the step (None: none, the continuous loop).

    Returns:
      A :class:`Rollout`.
    """
    call = layout.call
    static_n = isinstance(n_steps, int)
    if not static_n and (recorder.save is not None or save_every != 1 or
                         checkpoint not in (True, False)):
        raise ValueError("rollout: a traced n_steps takes no save, save_every or chunks")
    if recorder.save is not None and layout is not SAMPLE:
        raise ValueError("rollout: save (a trajectory) needs the one-sample layout")
    if save_every < 1 or (static_n and n_steps % save_every):
        raise ValueError(f"rollout: save_every = {save_every} must divide n_steps = {n_steps}")
    dtype = jax.tree_util.tree_leaves(y0)[0].dtype
    n_record = n_steps + int(include_final)  # iterations that record a sample
    chunk = 0 if isinstance(checkpoint, bool) else int(checkpoint)
    if save_every > 1:
        n_iter = (n_steps // save_every + int(include_final)) * save_every
    elif chunk and chunk < n_steps:
        n_iter = -(-n_record // chunk) * chunk
    else:
        chunk = 0
        n_iter = n_record
    padded = static_n and n_iter > n_record  # iterations that must change nothing

    def vector_field(t, y, a, *u):
        return call(f, t, y, a, *u, spread=True)

    carried = getattr(f, "time_inputs", None) is not None  # its t + dt inputs carried on
    if carried:
        vector_field.time_inputs = lambda t, a: call(f.time_inputs, t, a)

    def update(state, sample, pad):
        new = recorder.update(state, sample)
        if not padded:
            return new
        return jax.tree_util.tree_map(lambda u, v: jnp.where(pad, u, v), state, new)

    def freeze(y, y_new, div, t_div, t, last):
        ok = all_finite(y_new)
        if bounded is not None:
            ok = ok & bounded(y_new)
        ok = ok | last
        t_div = jnp.where((~ok) & (~div), t + dt, t_div)
        div = div | (~ok)
        y = jax.tree_util.tree_map(lambda u, v: jnp.where(div | last, u, v), y, y_new)
        return y, div, t_div

    def time_of(k):
        t = k.astype(dtype) * dt
        if not (isinstance(t0, (int, float)) and t0 == 0):
            t = t0 + t
        return t

    def body(carry, k):
        y, div, t_div, rec, u = carry
        t = time_of(k)
        last = k >= n_steps
        if tick is not None:
            y = call(tick, k, t, y, args, spread=True)
        if carried:
            y_new, out, u = rk4_step(vector_field, t, y, dt, args, compact=compact,
                                     inputs_at_t=u)
        else:
            y_new, out = rk4_step(vector_field, t, y, dt, args, compact=compact)
        sample = Sample(k, t, last, y, out)
        rec = call(update, rec, sample, k >= n_record, spread=True)
        saved = recorder.save(sample) if recorder.save is not None else None
        y, div, t_div = call(freeze, y, y_new, div, t_div, t, last, spread=True)
        return (y, div, t_div, rec, u), saved

    if checkpoint is not False:
        body = jax.checkpoint(body, prevent_cse=False)

    def start(y):
        return jnp.asarray(False), jnp.asarray(jnp.inf, dtype)

    div0, t_div0 = call(start, y0, spread=True)
    u0 = vector_field.time_inputs(time_of(jnp.asarray(0)), args) if carried else None
    carry = _depending_on(args, (y0, div0, t_div0, call(recorder.init, y0, spread=True), u0))
    saved = None
    if not static_n:
        carry = lax.fori_loop(0, n_iter, lambda k, c: body(c, k)[0], carry)
    elif save_every > 1:
        def block(c, b):
            c, s = lax.scan(body, c, b * save_every + jnp.arange(save_every))
            return c, jax.tree_util.tree_map(lambda x: x[0], s)

        carry, saved = lax.scan(block, carry, jnp.arange(n_iter // save_every))
    elif chunk:
        @jax.checkpoint
        def run_chunk(c, ks):
            return lax.scan(body, c, ks)

        carry, saved = lax.scan(run_chunk, carry, jnp.arange(n_iter).reshape(-1, chunk))
        saved = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), saved)
    else:
        carry, saved = lax.scan(body, carry, jnp.arange(n_iter))
    y, div, t_div, rec, _ = carry
    if recorder.save is None:
        saved = None
    elif padded:
        saved = jax.tree_util.tree_map(lambda x: x[:n_record], saved)
    record = call(recorder.finalize, rec, n_steps)
    return Rollout(y, record, saved, div, t_div)
