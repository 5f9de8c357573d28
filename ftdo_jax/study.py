"""Batched studies: many closed-loop runs, chunked and sharded over every device.

A study runs one controller over a batch of scenarios and keeps, per sample,
only its metrics (online accumulators in the scan carry, :mod:`ftdo_jax.online`),
so memory is O(chunk), not O(chunk × steps). The batch is split into chunks of
``chunk`` samples; each chunk is sharded over a 1-D mesh of all the devices
JAX sees (``jax.shard_map``: every device runs ``vmap`` of the same per-sample
function on its slice, no communication), so one command uses all CPU cores,
one GPU or many.

Determinism: sample i is drawn from ``fold_in(key, i)``, and its rollout
depends on nothing else, so results are the same whatever the chunk size or
device count (the tests check bit-identity for 1, 2 and 4 host devices).

Resumability: with a :class:`ChunkStore`, each finished chunk is written
atomically (temporary file + ``os.replace``); a restarted study skips the
chunks already on disk, so an interrupted study loses no finished chunk.

Multi-host: call ``jax.distributed.initialize()`` in every process before
anything else; the mesh then spans all hosts' devices, each process feeds its
addressable shards and process 0 writes the chunks (see docs/sections/montecarlo.md).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import TwoLinkArm
from ftdo_jax.closed_loop import LoopArgs, LoopState, make_vector_field
from ftdo_jax.controllers import get_controller
from ftdo_jax.errors import ConfigError
from ftdo_jax.integrate import _finite, rk4_step
from ftdo_jax.metrics import DEFAULT_TOL, Metrics
from ftdo_jax.online import accumulate, finalize, init_accumulator
from ftdo_jax.powers import DEFAULT_EPS
from ftdo_jax.reference import as_reference
from ftdo_jax.scenarios import (
    Scenario,
    ScenarioConfig,
    draw_from_indices,
    scenario_parameters,
    wrap_for_scenario,
)

METRIC_NAMES = Metrics._fields

# --------------------------------------------------------------------------- one sample


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """Static settings of the per-sample rollout (hashable).

    Attributes:
      controller: registered controller name.
      t_final, dt: horizon and RK4 step [s]; n_steps = round(t_final / dt).
      eps: signed-power regularisation.
      tol: convergence tolerance [rad].
      t_obs: observer error is measured for t ≥ t_obs [s] (T4 by default in the CLI).
      q_bound: |q| beyond this [rad] counts as divergence (as in ``simulate``).
    """

    controller: str = "bfttc_ftdo"
    t_final: float = 10.0
    dt: float = 1e-3
    eps: float = DEFAULT_EPS
    tol: float = DEFAULT_TOL
    t_obs: float = 0.0
    q_bound: float = 100.0

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))


def sample_metrics(scenario: Scenario, gains, model, reference, spec: LoopSpec):
    """Metrics of one scenario, with no per-step outputs.

    The step is ``rk4_step`` of ``make_vector_field`` (the same closed loop as
    ``simulate``), and divergence is handled as ``integrate.rollout`` does: a
    non-finite or out-of-bound step freezes the state at its last good value
    and records the time. The metrics equal ``trajectory_metrics`` of
    ``simulate_scenario`` on the same scenario.

    Returns:
      ``(Metrics, diverged (), t_diverged ())``.
    """
    ctrl, wgains = wrap_for_scenario(spec.controller, gains, scenario, spec.dt)
    f = make_vector_field(ctrl, spec.eps)
    args = LoopArgs(scenario.plant, model, wgains, reference, scenario.disturbance)
    q0, dq0 = scenario.q0, scenario.dq0
    dtype = q0.dtype
    n = q0.shape[-1]
    dt, n_steps = spec.dt, spec.n_steps
    acc_kw = dict(tol=spec.tol, t_obs=spec.t_obs)

    def step(carry, k):
        y, div, t_div, acc = carry
        t = k.astype(dtype) * dt
        y_new, out = rk4_step(f, t, y, dt, args)
        acc = accumulate(acc, k, t, y.q - out.q_ref, out.tau, out.omega, out.omega_hat, **acc_kw)
        ok = _finite(y_new) & jnp.all(jnp.abs(y_new.q) <= spec.q_bound)
        t_div = jnp.where((~ok) & (~div), t + dt, t_div)
        div = div | (~ok)
        y = jax.tree_util.tree_map(lambda a, b: jnp.where(div, a, b), y, y_new)
        return (y, div, t_div, acc), None

    y0 = LoopState(q0, dq0, ctrl.init(wgains, q0, dq0))
    carry0 = (y0, jnp.array(False), jnp.array(jnp.inf, dtype), init_accumulator(n, dtype))
    (y, div, t_div, acc), _ = lax.scan(step, carry0, jnp.arange(n_steps))
    t_fin = jnp.asarray(n_steps * dt, dtype)
    _, out = f(t_fin, y, args)
    acc = accumulate(acc, jnp.asarray(n_steps), t_fin, y.q - out.q_ref, out.tau, out.omega,
                     out.omega_hat, last=True, **acc_kw)
    return finalize(acc, n_samples=n_steps + 1, h=dt, n_joints=n), div, t_div


def batch_metrics(scenarios: Scenario, gains, model, reference, spec: LoopSpec) -> dict:
    """``sample_metrics`` vmapped over a batch; a dict of (B,) arrays."""
    m, div, t_div = jax.vmap(lambda s: sample_metrics(s, gains, model, reference, spec))(scenarios)
    return {**m._asdict(), "diverged": div, "t_diverged": t_div}


# --------------------------------------------------------------------------- sharding


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh ``('batch',)`` over ``devices`` (default: every device, all hosts)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("batch",))


def _shard_map(fn, mesh, in_specs, out_specs):
    # No collectives run inside (each device maps over its own slice), so the
    # varying-manual-axes check, which rejects a scan carry that starts
    # replicated and becomes per-device, is switched off.
    if hasattr(jax, "shard_map"):
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)
    from jax.experimental.shard_map import shard_map  # older JAX

    return shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


@functools.lru_cache(maxsize=32)
def make_chunk_fn(source: Callable, spec: LoopSpec, mesh: Mesh):
    """A jitted ``fn(indices, data, gains, model, reference) -> dict of (B,) arrays``,
    sharded over ``mesh``.

    ``source(indices, data) -> Scenario`` builds the scenarios of the global
    sample indices (:class:`DrawSource`: random draws; :func:`take_source`: an
    explicit batch); ``data``, the gains, the nominal model and the reference
    are replicated; ``indices`` is split over the mesh's ``batch`` axis.
    Cached on (source, spec, mesh), so repeated studies compile once.

    One call runs one block of ``block`` samples per device (the indices have
    shape (n_devices × block,)); a chunk is several calls. So the compiled code
    that computes a sample is the same whatever the chunk size, and it is the
    same per device whatever the device count: XLA's CPU code generation
    (vector body vs remainder loop, FMA contraction, a degenerate batch of 1)
    otherwise changes the last bit of some results with the batch shape.
    """
    batch, rep = PartitionSpec("batch"), PartitionSpec()

    def local(idx, data, gains, model, reference):
        scen = source(idx, data)
        return {**batch_metrics(scen, gains, model, reference, spec), **scenario_parameters(scen)}

    fn = _shard_map(local, mesh, in_specs=(batch, rep, rep, rep, rep), out_specs=batch)
    return jax.jit(fn)


@dataclasses.dataclass(frozen=True)
class DrawSource:
    """Random scenarios: ``data = (key, nominal_arm)``, sample i from ``fold_in(key, i)``."""

    config: ScenarioConfig

    def __call__(self, idx, data):
        key, nominal = data
        dtype = jax.tree_util.tree_leaves(nominal)[0].dtype
        return draw_from_indices(key, idx, self.config, nominal, dtype)


def take_source(idx, batch):
    """An explicit batch of scenarios (``data``); indices past its end repeat the last."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    safe = jnp.minimum(idx, n - 1)
    return jax.tree_util.tree_map(lambda x: x[safe], batch)


def _global_indices(idx: np.ndarray, mesh: Mesh):
    """``idx`` as a global array sharded over the mesh (works across hosts)."""
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.make_array_from_callback(idx.shape, sharding, lambda s: idx[s])


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


# --------------------------------------------------------------------------- storage


class ChunkStore:
    """Finished chunks of one study as ``DIR/chunk_XXXXX.npz``, written atomically.

    ``DIR/study.json`` holds the study's fingerprint; opening a store whose
    fingerprint differs raises ConfigError (a resume must not mix studies).
    """

    def __init__(self, directory, fingerprint: dict):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        manifest = self.dir / "study.json"
        fp = json.loads(json.dumps(fingerprint))
        if manifest.is_file():
            old = json.loads(manifest.read_text())
            if old != fp:
                diff = sorted(k for k in set(old) | set(fp) if old.get(k) != fp.get(k))
                raise ConfigError("resume", str(self.dir),
                                  f"holds a different study (differs in: {', '.join(diff)})")
        elif jax.process_index() == 0:
            _atomic_write(manifest, json.dumps(fp, indent=2).encode())

    def path(self, i: int) -> Path:
        return self.dir / f"chunk_{i:05d}.npz"

    def has(self, i: int) -> bool:
        return self.path(i).is_file()

    def load(self, i: int) -> dict:
        with np.load(self.path(i)) as z:
            return {k: z[k] for k in z.files}

    def save(self, i: int, arrays: dict) -> None:
        if jax.process_index() != 0:
            return
        import io

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        _atomic_write(self.path(i), buf.getvalue())


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------- the study


@dataclasses.dataclass(frozen=True)
class StudyResult:
    """Per-sample results of a study: ``samples[name]`` has shape (n, ...).

    Attributes:
      samples: metrics (``METRIC_NAMES``), ``diverged``, ``t_diverged`` and
        scenario parameters, for the n samples in order.
      n: number of samples.
      wall_s: seconds spent computing (chunks loaded from disk cost ~0).
      n_computed: samples computed in this call (the rest were resumed).
    """

    samples: dict
    n: int
    wall_s: float
    n_computed: int


def chunk_plan(n: int, chunk: int, n_devices: int, block: int = 1) -> tuple[int, int]:
    """(chunk size rounded up to a multiple of ``n_devices × block``, number of chunks)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ConfigError("n", n, "must be an integer >= 0")
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ConfigError("chunk", chunk, "must be an integer >= 1")
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
        raise ConfigError("block", block, "must be an integer >= 1")
    unit = n_devices * block
    chunk = int(math.ceil(min(chunk, max(n, 1)) / unit) * unit)
    return chunk, int(math.ceil(n / chunk)) if n else 0


def run_chunks(chunk_fn, args: tuple, n: int, chunk: int, mesh: Mesh, block: int, *,
               store: ChunkStore | None = None, progress=None) -> StudyResult:
    """Run samples 0 … n − 1 in chunks; skip (load) chunks already in ``store``.

    ``chunk_fn`` takes ``n_devices × block`` indices per call; a chunk is a
    whole number of calls, and the last one is padded with the following
    indices (their results are dropped).
    ``progress`` is a callable ``(n_done_samples_increment) -> None`` or None.
    """
    chunk, n_chunks = chunk_plan(n, chunk, mesh.devices.size, block)
    unit = mesh.devices.size * block
    parts, computed, wall = [], 0, 0.0
    for c in range(n_chunks):
        start, count = c * chunk, min(chunk, n - c * chunk)
        if store is not None and store.has(c):
            part = store.load(c)
        else:
            t0 = time.perf_counter()
            outs = [chunk_fn(_global_indices(np.arange(s, s + unit, dtype=np.uint32), mesh), *args)
                    for s in range(start, start + chunk, unit)]  # dispatched asynchronously
            outs = [_to_host(o) for o in outs]
            part = {k: np.concatenate([o[k] for o in outs])[:count] for k in outs[0]}
            wall += time.perf_counter() - t0
            computed += count
            if store is not None:
                store.save(c, part)
        parts.append(part)
        if progress is not None:
            progress(count)
    if parts:
        samples = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    else:
        samples = {}
    return StudyResult(samples, n, wall, computed)


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """A Monte Carlo study: one controller over n random scenarios.

    Attributes:
      loop: the per-sample rollout settings.
      scenarios: the scenario families and ranges.
      n, seed: number of samples and the PRNG seed.
      chunk: samples per chunk (rounded up to a multiple of devices × block).
      block: samples vmapped together on a device (:func:`make_chunk_fn`); the
        results are bit-identical for one block size, whatever the chunk and
        device count. None: :func:`default_block` (64 on CPU, 1024 otherwise).
      gains: the controller's gains (default its defaults).
      model: the controller's nominal arm (default ``TwoLinkArm()``).
      reference: q_d(t) (default [sin t, cos t]).
    """

    loop: LoopSpec = LoopSpec()
    scenarios: ScenarioConfig = ScenarioConfig()
    n: int = 1000
    seed: int = 0
    chunk: int = 1024
    block: int | None = None
    gains: Any = None
    model: Any = None
    reference: Any = None

    def fingerprint(self, dtype=None) -> dict:
        """What makes two studies the same (JSON-able)."""
        ctrl = get_controller(self.loop.controller)
        gains = ctrl.gains_type() if self.gains is None else self.gains
        model = TwoLinkArm() if self.model is None else self.model
        return {
            "loop": dataclasses.asdict(self.loop), "scenarios": self.scenarios.to_dict(),
            "n": int(self.n), "seed": int(self.seed), "chunk": int(self.chunk),
            "block": int(self.block or default_block()),
            "dtype": str(np.dtype(jnp.result_type(float) if dtype is None else dtype)),
            "gains": _tree_json(gains), "model": _tree_json(model),
            "reference": _tree_json(as_reference(self.reference)),
        }


def _tree_json(obj):
    if dataclasses.is_dataclass(obj):
        return {"type": type(obj).__name__,
                **{f.name: _tree_json(getattr(obj, f.name)) for f in dataclasses.fields(obj)}}
    try:
        return np.asarray(obj, dtype=float).tolist()
    except (TypeError, ValueError):
        return repr(obj)


def run_study(spec: StudySpec, *, out_dir=None, progress=None, devices=None, dtype=None
              ) -> StudyResult:
    """Run a Monte Carlo study (see the module docstring).

    Args:
      spec: the study.
      out_dir: if given, finished chunks go to ``out_dir`` and chunks already
        there are reused (resume); the fingerprint must match.
      progress: ``(n_samples_done_increment) -> None`` called after each chunk.
      devices: devices to shard over (default all).
      dtype: float dtype (default JAX's default float).

    Returns:
      A :class:`StudyResult`.
    """
    ctrl = get_controller(spec.loop.controller)
    dtype = jnp.result_type(float) if dtype is None else dtype
    gains = as_arrays(ctrl.gains_type() if spec.gains is None else spec.gains, dtype)
    model = as_arrays(TwoLinkArm() if spec.model is None else spec.model, dtype)
    reference = as_arrays(as_reference(spec.reference), dtype)
    mesh = device_mesh(devices)
    block = spec.block or default_block()
    fn = make_chunk_fn(DrawSource(spec.scenarios), spec.loop, mesh)
    store = ChunkStore(out_dir, spec.fingerprint(dtype)) if out_dir is not None else None
    key = jax.random.PRNGKey(spec.seed)
    return run_chunks(fn, ((key, model), gains, model, reference), spec.n, spec.chunk, mesh,
                      block, store=store, progress=progress)


def default_block() -> int:
    """Samples per vmapped block: 64 on CPU (SIMD width × a few), 1024 on accelerators."""
    return 64 if jax.default_backend() == "cpu" else 1024


def run_batch(scenarios: Scenario, spec: LoopSpec, *, gains=None, model=None, reference=None,
              chunk: int = 1024, block: int | None = None, progress=None, devices=None
              ) -> StudyResult:
    """Run an explicit batch of scenarios (e.g. a grid of initial states)."""
    ctrl = get_controller(spec.controller)
    dtype = scenarios.q0.dtype
    gains = as_arrays(ctrl.gains_type() if gains is None else gains, dtype)
    model = as_arrays(TwoLinkArm() if model is None else model, dtype)
    reference = as_arrays(as_reference(reference), dtype)
    mesh = device_mesh(devices)
    block = block or default_block()
    fn = make_chunk_fn(take_source, spec, mesh)
    n = int(scenarios.q0.shape[0])
    return run_chunks(fn, (scenarios, gains, model, reference), n, chunk, mesh, block,
                      progress=progress)


# --------------------------------------------------------------------------- summary

QUANTILES = (5, 50, 95, 99)


def summarize(samples: dict, *, t5: float | None = None) -> dict:
    """``summary.json``'s content for one controller.

    Statistics of every metric are over the samples that did not diverge
    (diverged samples are counted and listed by index, never averaged in);
    infinite values (a convergence time of +inf: not converged by the end)
    are counted in ``n_inf`` and left out of the mean, while quantiles use
    the "inverted CDF" rule so that they are actual sample values (null in
    JSON when +inf).
    """
    div = np.asarray(samples["diverged"], bool)
    n = int(div.size)
    out = {"n": n, "n_diverged": int(div.sum()),
           "diverged": [{"index": int(i), "t_diverged": float(samples["t_diverged"][i])}
                        for i in np.flatnonzero(div)]}
    conv = np.asarray(samples["convergence_time"], float)
    if t5 is not None:
        out["T5"] = float(t5)
        out["fraction_converged_within_T5"] = float(np.mean((conv <= t5) & ~div)) if n else None
    stats = {}
    for name in METRIC_NAMES:
        v = np.asarray(samples[name], float)[~div]
        fin = np.isfinite(v)
        s = {"mean": _json_float(v[fin].mean()) if fin.any() else None,
             "n_inf": int((~fin).sum())}
        for q in QUANTILES:
            s[f"q{q:02d}"] = _json_float(np.quantile(v, q / 100, method="inverted_cdf")) \
                if v.size else None
        stats[name] = s
    out["metrics"] = stats
    return out


def _json_float(x):
    x = float(x)
    return x if math.isfinite(x) else None
