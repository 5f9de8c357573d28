"""Batched studies: many closed-loop runs, chunked and spread over every device.

A study runs one controller over a batch of scenarios and keeps, per sample,
only its metrics (online accumulators in the scan carry, :mod:`ftdo_jax.online`),
so memory is O(chunk), not O(chunk × steps). The batch is split into chunks of
``chunk`` samples and each chunk into blocks of ``block`` samples; the blocks
are spread over all the devices JAX sees (every device runs the same
single-device program on its blocks, concurrently, no communication; it is
compiled once and loaded on every device, :mod:`ftdo_jax.executables`), so
one command uses all CPU cores, one GPU or many.

Determinism: sample i is drawn from ``fold_in(key, i)``, and its rollout
depends on nothing else, and every block runs the same compiled program, so
results are bit-identical whatever the chunk size or device count for one
block size (the tests check 1, 2 and 4 host devices). Why not ``shard_map``:
see :func:`make_block_fn`.

Resumability: with a :class:`ChunkStore`, each finished chunk is written
atomically (temporary file + ``os.replace``); a restarted study skips the
chunks already on disk, so an interrupted study loses no finished chunk.

Multi-host: call ``jax.distributed.initialize()`` in every process before
anything else (``ftdo montecarlo --distributed``); ``jax.devices()`` then lists
every host's devices, each process runs the blocks of its own devices, the
results are all-gathered per chunk and process 0 writes the chunks (see
docs/montecarlo.md).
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
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ftdo_jax import validate
from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import TwoLinkArm, check_arm
from ftdo_jax.batch import closed_loop_batch
from ftdo_jax.controllers import get_controller
from ftdo_jax.errors import ConfigError
from ftdo_jax.metrics import DEFAULT_T_SS, DEFAULT_TOL, Metrics, warn_empty_windows
from ftdo_jax.online import metrics_recorder
from ftdo_jax.powers import DEFAULT_EPS
from ftdo_jax.reference import as_reference, check_reference
from ftdo_jax.sampled import ControlConfig
from ftdo_jax.scenarios import (
    Scenario,
    ScenarioConfig,
    draw_from_indices,
    sampled_control,
    scenario_parameters,
    scenario_setup,
    wrap_for_scenario,
)
from ftdo_jax.spatial import program_options
from ftdo_jax.stability import check_stable_dt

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
      t_ss: steady-state chattering is measured for t ≥ t_ss [s] (T5 in the CLI).
      q_bound: |q| beyond this [rad] counts as divergence (as in ``simulate``).
      model_is_plant: the plant is the controller's model (no model error):
        the closed loop's fast path (``make_vector_field(model_is_plant=True)``),
        equal to the full form to rounding. :func:`run_study` sets it from the
        scenario families.
      control: a :class:`~ftdo_jax.sampled.ControlConfig`: every sample runs
        the sampled controller (None: the continuous loop).
    """

    controller: str = "bfttc_ftdo"
    t_final: float = 10.0
    dt: float = 1e-3
    eps: float = DEFAULT_EPS
    tol: float = DEFAULT_TOL
    t_obs: float = 0.0
    t_ss: float = DEFAULT_T_SS
    q_bound: float = 100.0
    model_is_plant: bool = False
    control: ControlConfig | None = None

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.dt))


#: The :class:`LoopSpec` fields a compiled block takes as arguments
#: (:class:`LoopValues`), not as part of its program.
VALUE_FIELDS = ("t_final", "tol", "t_obs", "t_ss", "q_bound")


class LoopValues(NamedTuple):
    """The numbers of a :class:`LoopSpec` that the closed loop reads as values:
    its number of steps, tolerance, window starts and divergence bound.

    A study's block program takes them as arguments, so one compile serves
    every horizon and tolerance (:func:`make_block_fn`).
    """

    n_steps: Any
    tol: Any
    t_obs: Any
    t_ss: Any
    q_bound: Any


def loop_values(spec: LoopSpec, dtype) -> LoopValues:
    """The :class:`LoopValues` of ``spec`` as arrays (int32 steps, ``dtype`` numbers)."""
    return LoopValues(np.int32(spec.n_steps), *(np.asarray(getattr(spec, f), dtype)
                                                for f in LoopValues._fields[1:]))


def program_spec(spec: LoopSpec) -> LoopSpec:
    """``spec`` with its :data:`VALUE_FIELDS` at their defaults: what the block
    program depends on (controller, step, ``eps``, plant = model)."""
    default = LoopSpec()
    return dataclasses.replace(spec, **{f: getattr(default, f) for f in VALUE_FIELDS})


def batch_metrics(scenarios: Scenario, gains, model, reference, spec: LoopSpec,
                  values: LoopValues | None = None, *, layout: str = "soa",
                  plant=None) -> dict:
    """Metrics of a batch of scenarios (leading axis B), with no per-step outputs.

    Every sample runs the one rollout (:func:`ftdo_jax.batch.closed_loop_batch`
    of ``make_vector_field``, divergence frozen as in ``simulate``) with the
    online metrics of :mod:`ftdo_jax.online` as its recorder; the per-sample
    functions run struct of arrays by default (``layout="vmap"``: under
    ``jax.vmap``). The metrics equal ``trajectory_metrics`` of
    ``simulate_scenario`` on each scenario to rounding.

    ``values`` (default: those of ``spec``) gives N, the tolerance, the window
    starts and the divergence bound; traced values make the loop a
    ``lax.fori_loop`` of N + 1 iterations, so the program does not depend on them.
    ``plant``: the true plant of every scenario, shared by the batch (draws
    that no family perturbs: :attr:`DrawSource.plant_unperturbed`), in place of
    the scenarios' per-sample copies (:func:`~ftdo_jax.scenarios.scenario_setup`).

    Returns:
      A dict of (B,) arrays: the :class:`~ftdo_jax.metrics.Metrics` fields,
      ``diverged`` and ``t_diverged``.
    """
    n = int(scenarios.q0.shape[-1])
    dtype = scenarios.q0.dtype
    values = loop_values(spec, dtype) if values is None else values
    proto = jax.tree_util.tree_map(lambda x: x[0], scenarios)
    ctrl, _ = wrap_for_scenario(spec.controller, gains, proto, spec.dt)
    recorder = metrics_recorder(n, dtype, h=spec.dt, tol=values.tol, t_obs=values.t_obs,
                                t_ss=values.t_ss)
    control = sampled_control(spec.control, proto, spec.dt)
    shared = (gains, model, reference) + (() if plant is None else (plant,))
    setup = scenario_setup(spec.controller, spec.dt, control, shared_plant=plant is not None)
    r = closed_loop_batch(ctrl, spec.eps, setup, scenarios, shared, recorder=recorder, dt=spec.dt,
                          n_steps=values.n_steps, layout=layout,
                          model_is_plant=spec.model_is_plant, q_bound=values.q_bound,
                          include_final=True, control=control, max_delay=proto.max_delay)
    return {**r.record._asdict(), "diverged": r.diverged, "t_diverged": r.t_diverged}


# --------------------------------------------------------------------------- sharding


def study_devices(devices=None) -> list:
    """The devices a study spreads over (default: every device, all hosts)."""
    return list(jax.devices() if devices is None else devices)


def make_block_fn(source: Callable, spec: LoopSpec, *, cached: bool = True):
    """A jitted ``fn(indices, data, gains, model, reference, values) -> dict of (block,) arrays``.

    ``source(indices, data) -> Scenario`` builds the scenarios of the global
    sample indices (:class:`DrawSource`: random draws; :func:`take_source`: an
    explicit batch). ``values`` is :func:`loop_values` of the study's
    :class:`LoopSpec`: the program depends only on :func:`program_spec` of
    ``spec``, so studies that differ in horizon, tolerance, windows or bound
    run the same compiled program. Cached on (source, program spec), so
    repeated studies compile once (``cached=False``: a new function).

    One call computes one block on one device, and :func:`run_chunks` spreads
    the blocks over the devices (each device runs the same single-device
    program). So the compiled code that computes a sample is the same whatever
    the chunk size and device count. It is not otherwise: XLA
    compiles the rollout of a ``shard_map``/``pmap``-partitioned program
    differently from a 1-device one, and the chattering and observer error of
    some samples then differed in the last bit between 1 and 2 devices; a
    different vmap batch (a chunk of another size, a degenerate batch of 1)
    changed it too.
    """

    return (_block_fn if cached else _block_fn.__wrapped__)(source, program_spec(spec))


@functools.lru_cache(maxsize=32)
def _block_fn(source: Callable, spec: LoopSpec):
    def block(idx, data, gains, model, reference, values):
        scen = source(idx, data)
        plant = source.nominal_plant(data) if isinstance(source, DrawSource) else None
        return {**batch_metrics(scen, gains, model, reference, spec, values, plant=plant),
                **scenario_parameters(scen)}

    return jax.jit(block)


@dataclasses.dataclass(frozen=True)
class DrawSource:
    """Random scenarios: ``data = (key, nominal_arm)``, sample i from ``fold_in(key, i)``."""

    config: ScenarioConfig

    def __call__(self, idx, data):
        key, nominal = data
        dtype = jax.tree_util.tree_leaves(nominal)[0].dtype
        return draw_from_indices(key, idx, self.config, nominal, dtype)

    @property
    def plant_unperturbed(self) -> bool:
        """No family of the draw changes the plant (no model error, no payload):
        every sample's plant is the nominal arm of ``data``."""
        return not (self.config.has("model_error") or self.config.has("payload"))

    def nominal_plant(self, data):
        """The plant every sample shares (the nominal arm, as the draw casts it),
        or None when the draw perturbs it per sample."""
        if not self.plant_unperturbed:
            return None
        nominal = data[1]
        return as_arrays(nominal, jax.tree_util.tree_leaves(nominal)[0].dtype)


def take_source(idx, batch):
    """An explicit batch of scenarios (``data``); indices past its end repeat the last."""
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    safe = jnp.minimum(idx, n - 1)
    return jax.tree_util.tree_map(lambda x: x[safe], batch)


def _gather_units(local: dict, n_units: int) -> list:
    """Every unit's host arrays, on every process (units were run by their owner)."""
    if jax.process_count() == 1:
        return [local[u] for u in range(n_units)]
    from jax.experimental import multihost_utils

    template = next(iter(local.values()))
    stacked = {k: np.stack([local[u][k] if u in local else np.zeros_like(v)
                            for u in range(n_units)]) for k, v in template.items()}
    owner = np.array([u in local for u in range(n_units)])
    every = multihost_utils.process_allgather((stacked, owner))  # leading axis: process
    got, owners = every
    pick = np.argmax(np.asarray(owners), axis=0)
    return [{k: np.asarray(v)[pick[u], u] for k, v in got.items()} for u in range(n_units)]


# --------------------------------------------------------------------------- storage


class ChunkStore:
    """Finished chunks of one study as ``DIR/chunk_XXXXX.npz``, written atomically
    and verified before use.

    ``DIR/study.json`` holds the study's fingerprint and its SHA-256; every
    chunk file carries that hash, its index, first sample and sample count
    (``__fingerprint__``, ``__chunk__``, ``__start__``, ``__count__``). A
    chunk is used only if it opens, carries this study's hash and the
    expected index, start and count, and has the study's keys with one row
    per sample; any other chunk (corrupt, truncated, from another study, with
    other keys, of another chunking) is recomputed, with a one-line note
    naming its path, and never merged. A chunk path that is a directory, a
    corrupt ``study.json`` or one of a different study that has finished
    chunks raise ConfigError naming the path.

    Opening a store writes nothing: ``study.json`` is written with the first
    chunk, so a run that stops before finishing a chunk leaves no fingerprint
    behind (and a ``study.json`` without any chunk is replaced).

    Args:
      directory: the chunk folder.
      fingerprint: :meth:`StudySpec.fingerprint` (JSON-able).
      plan: ``(n, chunk)`` as :func:`chunk_plan` resolves them (samples, samples
        per chunk); None: chunk counts are not checked.
    """

    MANIFEST = "study.json"
    META = ("__fingerprint__", "__chunk__", "__start__", "__count__")

    def __init__(self, directory, fingerprint: dict, plan: tuple | None = None, *,
                 quiet: bool = False):
        self.dir = Path(directory)
        self.quiet = quiet
        self.fingerprint = json.loads(json.dumps(fingerprint))
        self.hash = fingerprint_hash(self.fingerprint)
        self.plan = plan
        self._write_manifest = True
        self._keys = None
        self._valid = set()
        self._check_manifest()
        self._scan()

    @classmethod
    def check(cls, directory, fingerprint: dict) -> None:
        """Raise ConfigError if ``directory`` cannot hold this study (reads only)."""
        cls(directory, fingerprint, quiet=True)

    # ------------------------------------------------------------ reading

    def _check_manifest(self) -> None:
        if self.dir.exists() and not self.dir.is_dir():
            raise ConfigError("out", str(self.dir), "exists and is not a directory (a study's "
                              "chunk folder)")
        manifest = self.dir / self.MANIFEST
        if not (manifest.exists() or manifest.is_symlink()):
            return
        if not manifest.is_file():
            raise ConfigError("study", str(manifest), "is not a file; remove it to start over")
        try:
            old = json.loads(manifest.read_text(), parse_constant=float)
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ConfigError("study", str(manifest), f"is corrupt ({' '.join(str(exc).split())})"
                              "; remove it (and the chunks beside it) to start over") from None
        if not isinstance(old, dict):
            raise ConfigError("study", str(manifest), "is corrupt (not a JSON object); remove it "
                              "(and the chunks beside it) to start over")
        old_fp = old.get("study") if "sha256" in old else old
        if old_fp == self.fingerprint:
            self._write_manifest = "sha256" not in old  # an older format: rewrite it
            return
        if not any(self._chunk_paths()):
            # a run that stopped before its first chunk: nothing to lose
            return
        if not isinstance(old_fp, dict):
            raise ConfigError("study", str(manifest), "is corrupt (no fingerprint); remove it "
                              "(and the chunks beside it) to start over")
        diff = sorted(k for k in set(old_fp) | set(self.fingerprint)
                      if old_fp.get(k) != self.fingerprint.get(k))
        raise ConfigError("resume", str(self.dir),
                          f"holds a different study (differs in: {', '.join(diff)}); use another "
                          "--out, or --resume with the study's own settings")

    def _chunk_paths(self):
        if not self.dir.is_dir():
            return []
        return sorted(p for p in self.dir.glob("chunk_*.npz"))

    def _expected(self, i: int):
        if self.plan is None:
            return None
        n, chunk = self.plan
        if i * chunk >= n:
            return None
        return i * chunk, min(chunk, n - i * chunk)

    def _scan(self) -> None:
        bad = []
        for p in self._chunk_paths():
            if p.is_dir():
                raise ConfigError("chunk", str(p), "is a directory, not a chunk file; remove or "
                                  "rename it")
            stem = p.name[len("chunk_"):-len(".npz")]
            if not stem.isdigit():
                continue
            why = self._verify(int(stem), p)[1]
            if why is None:
                self._valid.add(int(stem))
            else:
                bad.append((p, why))
        if bad and not self.quiet and jax.process_index() == 0:
            import sys

            p, why = bad[0]
            more = f" (and {len(bad) - 1} more chunk(s) in {self.dir})" if len(bad) > 1 else ""
            print(f"ftdo: note: {p}: {why}{more}; recomputing", file=sys.stderr)

    def _verify(self, i: int, path: Path):
        """(arrays, None) for a usable chunk, or (None, why not)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:  # noqa: BLE001 - any unreadable file is unusable
            return None, f"unreadable ({type(exc).__name__}: {' '.join(str(exc).split())[:80]})"
        meta = {k: arrays.pop(k, None) for k in self.META}
        if meta["__fingerprint__"] is None:
            return None, "carries no study fingerprint (written by another version or program)"
        if str(meta["__fingerprint__"]) != self.hash:
            return None, "belongs to a different study (fingerprint mismatch)"
        try:
            index, start, count = (int(meta[k]) for k in ("__chunk__", "__start__", "__count__"))
        except (TypeError, ValueError):
            return None, "has no chunk index, start and count"
        if index != i:
            return None, f"holds chunk {index}, not chunk {i}"
        want = self._expected(i)
        if self.plan is not None and want is None:
            return None, f"is beyond the study's {self.plan[0]} samples"
        if want is not None and (start, count) != want:
            return None, (f"holds samples {start}..{start + count - 1}, expected "
                          f"{want[0]}..{want[0] + want[1] - 1} (another chunking)")
        required = set(METRIC_NAMES) | {"diverged", "t_diverged"}
        if not required <= set(arrays):
            return None, f"lacks the keys {sorted(required - set(arrays))}"
        if self._keys is not None and set(arrays) != self._keys:
            return None, "has other keys than the study's other chunks"
        for k, v in arrays.items():
            if v.ndim < 1 or v.shape[0] != count:
                return None, f"key {k!r} has {v.shape[0] if v.ndim else 0} rows, expected {count}"
        if self._keys is None:
            self._keys = set(arrays)
        return arrays, None

    def path(self, i: int) -> Path:
        return self.dir / f"chunk_{i:05d}.npz"

    def has(self, i: int) -> bool:
        return i in self._valid

    def load(self, i: int) -> dict:
        arrays, why = self._verify(i, self.path(i))
        if arrays is None:
            raise ConfigError("chunk", str(self.path(i)), f"changed while the study ran: {why}")
        return arrays

    # ------------------------------------------------------------ writing

    def save(self, i: int, arrays: dict) -> None:
        if jax.process_index() != 0:
            return
        import io

        if set(arrays) & set(self.META):
            raise ConfigError("chunk", sorted(set(arrays) & set(self.META)), "reserved key")
        count = int(next(iter(arrays.values())).shape[0]) if arrays else 0
        want = self._expected(i)
        start = want[0] if want is not None else -1
        self.dir.mkdir(parents=True, exist_ok=True)
        if self._write_manifest:
            doc = {"sha256": self.hash, "study": self.fingerprint}
            atomic_write(self.dir / self.MANIFEST, json.dumps(doc, indent=2).encode())
            self._write_manifest = False
        buf = io.BytesIO()
        np.savez(buf, **arrays, __fingerprint__=np.array(self.hash), __chunk__=np.array(i),
                 __start__=np.array(start), __count__=np.array(count))
        atomic_write(self.path(i), buf.getvalue())
        self._valid.add(i)
        if self._keys is None:
            self._keys = set(arrays)


def fingerprint_hash(fingerprint: dict) -> str:
    """SHA-256 of the canonical JSON of a study's fingerprint."""
    import hashlib

    text = json.dumps(fingerprint, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``
    (a reader sees the old file or the new one, never a part)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError("out", str(path), "is a directory; cannot write a file there")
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


def chunk_note(requested: int, n: int, n_devices: int, block: int, *,
               name: str = "chunk") -> str | None:
    """One line saying what a requested chunk size became (:func:`chunk_plan`)
    and why, or None when the study runs it as asked (or in one chunk of all
    ``n`` samples)."""
    chunk, n_chunks = chunk_plan(n, requested, n_devices, block)
    if chunk == requested or requested >= n:
        return None
    return (f"{name} = {requested} became {chunk} samples per chunk ({n_chunks} chunk(s)): a "
            f"chunk is a whole number of blocks of {block} samples on each of {n_devices} "
            "device(s); a smaller block allows smaller chunks (the results are bit-identical "
            "across chunk sizes, not across block sizes)")


def batch_block(n: int, n_devices: int) -> int:
    """The block of :func:`run_batch` for an explicit batch of ``n`` samples:
    :func:`default_block`, or less, the next power of two of the samples per device."""
    return min(default_block(), 1 << max(math.ceil(n / n_devices) - 1, 0).bit_length())


def run_chunks(block_fn, args: tuple, n: int, chunk: int, devices: list, block: int, *,
               store: ChunkStore | None = None, progress=None) -> StudyResult:
    """Run samples 0 … n − 1 in chunks; skip (load) chunks already in ``store``.

    A chunk is a whole number of blocks; block u of a chunk runs on device
    ``devices[u % len(devices)]`` (those of this process, one thread per
    device, so the devices run and compile concurrently). The last block is
    padded with the following indices (their results are dropped).
    ``progress`` is a callable ``(n_done_samples_increment) -> None``, True
    (a tqdm bar on stderr) or None.
    """
    from concurrent.futures import ThreadPoolExecutor

    from ftdo_jax.executables import compile_on_devices
    from ftdo_jax.progress import compiling, progress_callback

    n_dev = len(devices)
    chunk, n_chunks = chunk_plan(n, chunk, n_dev, block)
    me = jax.process_index()
    mine = [d for d in devices if d.process_index == me]
    placed = {d.id: jax.device_put(args, d) for d in mine}
    progress = progress_callback(progress, n)  # None, True (a tqdm bar) or a callable
    programs = {}
    if store is None or not all(store.has(c) for c in range(n_chunks)):
        # one compile, loaded on every device (ftdo_jax.executables): the same binary
        # everywhere, and no concurrent compiles adding their memory to the peak
        with compiling("the study's block program"):
            programs = compile_on_devices(block_fn, {
                d: (jax.device_put(np.arange(block, dtype=np.uint32), d), *placed[d.id])
                for d in mine}, program_options(args[2]))

    def run_on(d, starts):
        return {u: jax.tree_util.tree_map(np.asarray, programs[d.id](
            jax.device_put(np.arange(s, s + block, dtype=np.uint32), d), *placed[d.id]))
            for u, s in starts}

    parts, computed, wall = [], 0, 0.0
    with ThreadPoolExecutor(max_workers=max(len(mine), 1)) as pool:
        for c in range(n_chunks):
            start, count = c * chunk, min(chunk, n - c * chunk)
            if store is not None and store.has(c):
                part = store.load(c)
            else:
                t0 = time.perf_counter()
                units = list(enumerate(range(start, start + chunk, block)))
                jobs = [pool.submit(run_on, d, [(u, s) for u, s in units
                                                if devices[u % n_dev] is d]) for d in mine]
                local = {}
                for j in jobs:
                    local.update(j.result())
                outs = _gather_units(local, len(units))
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
        device count. None: :func:`default_block` (1024 on CPU, 8192 otherwise).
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
        model = TwoLinkArm() if self.model is None else self.model
        n_joints = getattr(model, "n_joints", 2)
        gains = ctrl.gains_type() if self.gains is None else self.gains
        if self.gains is None and n_joints != 2 and hasattr(gains, "for_joints"):
            gains = gains.for_joints(n_joints)
        loop = dataclasses.asdict(self.loop)
        if loop["control"] is None:
            del loop["control"]  # the continuous loop: the fingerprint of earlier versions
        scen = self.scenarios.to_dict()
        if not self.scenarios.has("sampling"):  # the fingerprint of earlier versions
            scen = {k: v for k, v in scen.items() if not k.startswith("sampling_")}
        return {
            "loop": loop, "scenarios": scen,
            "n": int(self.n), "seed": int(self.seed), "chunk": int(self.chunk),
            "block": int(self.block or default_block()),
            "dtype": str(np.dtype(jnp.result_type(float) if dtype is None else dtype)),
            "gains": _tree_json(gains), "model": _tree_json(model),
            "reference": _tree_json(as_reference(self.reference, n_joints)),
        }

    def checked(self, dtype=None, *, n_runs: int = 1) -> "StudySpec":
        """This study, checked, with its defaults filled in.

        Returns the spec with ``gains``, ``model`` and ``reference`` set; the
        defaults follow the model's joint count (the paper's gains and
        reference put on n joints by their ``for_joints``). ``n_runs``: the
        controllers run on the same samples (for the resource limits).
        ConfigError names the first bad field.
        """
        loop = self.loop
        if not isinstance(loop, LoopSpec):
            raise ConfigError("loop", type(loop).__name__, "must be a LoopSpec")
        ctrl = get_controller(loop.controller)
        n = validate.integer("n", self.n, lo=0, hi=validate.MAX_SAMPLES)
        validate.integer("seed", self.seed, lo=0, hi=validate.MAX_SEED)
        validate.integer("chunk", self.chunk, lo=1)
        if self.block is not None:
            validate.integer("block", self.block, lo=1)
        dname = validate.dtype_name("dtype", dtype) if dtype is not None else None
        if dname is not None:
            validate.check_x64(dname)
        n_steps = validate.steps(loop.t_final, loop.dt)
        validate.check_float32_steps(n_steps, dname or "float64", loop.t_final)
        eps_value = validate.eps(loop.eps, "eps")
        validate.tol(loop.tol)
        validate.number("t_obs", loop.t_obs, lo=0)
        validate.number("q_bound", loop.q_bound, lo=0, lo_open=True)
        model = TwoLinkArm() if self.model is None else self.model
        check_arm(model, "model")
        nj = model.n_joints
        gains = ctrl.gains_for(self.gains, nj)
        control = loop.control
        if control is not None and not isinstance(control, ControlConfig):
            raise ConfigError("control", type(control).__name__, "must be a ControlConfig or None")
        if control is not None and control.sampled:
            control.ticks(loop.dt)  # a sampled loop's stability is what the study measures
        else:
            check_stable_dt(gains, loop.dt, eps_value)
        ref = check_reference(self.reference, nj)
        if not isinstance(self.scenarios, ScenarioConfig):
            raise ConfigError("scenarios", type(self.scenarios).__name__,
                              "must be a ScenarioConfig")
        sc = self.scenarios.checked(nj)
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
        if self.block is not None:
            validate.check_block(self.block, nj)
        validate.check_resources(n_steps=n_steps, n_samples=max(n, 1), n_joints=nj,
                                 n_runs=n_runs, value=n)
        return dataclasses.replace(self, gains=gains, model=model, reference=ref)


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
      progress: ``(n_samples_done_increment) -> None`` called after each chunk,
        or True for a tqdm bar on stderr.
      devices: devices to shard over (default all).
      dtype: float dtype (default JAX's default float).

    Returns:
      A :class:`StudyResult`.
    """
    if not isinstance(spec, StudySpec):
        raise ConfigError("spec", type(spec).__name__, "must be a StudySpec")
    # ConfigError for bad input; the default gains, model and reference follow the arm's joints
    spec = spec.checked(dtype)
    warn_empty_loop_windows(spec.loop)
    ctrl = get_controller(spec.loop.controller)
    dtype = jnp.result_type(float) if dtype is None else dtype
    gains = as_arrays(ctrl.gains_type() if spec.gains is None else spec.gains, dtype)
    model = as_arrays(TwoLinkArm() if spec.model is None else spec.model, dtype)
    reference = as_arrays(as_reference(spec.reference), dtype)
    devices = study_devices(devices)
    block = spec.block or default_block()
    # the draws start the plant from the model and only these families change it
    same = not (spec.scenarios.has("model_error") or spec.scenarios.has("payload"))
    loop = dataclasses.replace(spec.loop, model_is_plant=spec.loop.model_is_plant or same)
    fn = make_block_fn(DrawSource(spec.scenarios), loop)
    store = ChunkStore(out_dir, spec.fingerprint(dtype),
                       plan=(spec.n, chunk_plan(spec.n, spec.chunk, len(devices), block)[0])
                       ) if out_dir is not None else None
    key = jax.random.PRNGKey(spec.seed)
    return run_chunks(fn, ((key, model), gains, model, reference, loop_values(loop, dtype)),
                      spec.n, spec.chunk, devices, block, store=store, progress=progress)


def warn_empty_loop_windows(loop: LoopSpec, *, depth: int = 1) -> tuple:
    """:func:`ftdo_jax.metrics.warn_empty_windows` for the samples t_k = k dt,
    k = 0 … n_steps, of ``loop``: the metrics that read NaN, named in one line."""
    t = np.arange(loop.n_steps + 1) * float(loop.dt)
    return warn_empty_windows(t, loop.t_obs, loop.t_ss, depth=depth + 1)


def default_block() -> int:
    """Samples per block: 1024 on CPU, 8192 on accelerators.

    A block runs struct of arrays, one (block,) array per entry of the state and
    of every intermediate: on a CPU, 1024 keeps those arrays in cache while
    amortising the per-kernel cost of the loop body over many samples."""
    return 1024 if jax.default_backend() == "cpu" else 8192


def run_batch(scenarios: Scenario, spec: LoopSpec, *, gains=None, model=None, reference=None,
              chunk: int = 1024, block: int | None = None, progress=None, devices=None
              ) -> StudyResult:
    """Run an explicit batch of scenarios (e.g. a grid of initial states)."""
    warn_empty_loop_windows(spec)
    ctrl = get_controller(spec.controller)
    dtype = scenarios.q0.dtype
    gains = as_arrays(ctrl.gains_type() if gains is None else gains, dtype)
    model = as_arrays(TwoLinkArm() if model is None else model, dtype)
    reference = as_arrays(as_reference(reference), dtype)
    devices = study_devices(devices)
    n = int(scenarios.q0.shape[0])
    # an explicit batch (a grid) is not padded beyond the next power of two per device
    block = block or batch_block(n, len(devices))
    fn = make_block_fn(take_source, spec)
    return run_chunks(fn, (scenarios, gains, model, reference, loop_values(spec, dtype)), n,
                      chunk, devices, block, progress=progress)


# --------------------------------------------------------------------------- summary

QUANTILES = (5, 50, 95, 99)


def summarize(samples: dict, *, t5: float | None = None) -> dict:
    """``summary.json``'s content for one controller.

    Statistics of every metric are over the samples that did not diverge
    (diverged samples are counted and listed by index, never averaged in);
    infinite values (a convergence time of +inf: not converged by the end)
    are counted in ``n_inf`` and left out of the mean, while quantiles use
    the "inverted CDF" rule so that they are actual sample values (null in
    JSON when +inf). A NaN (a metric whose window holds no sample) enters no
    statistic; a metric NaN in every sample has null statistics.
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
        v = v[~np.isnan(v)]  # NaN: a window that holds no sample (metrics.empty_windows)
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
