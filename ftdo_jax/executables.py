"""One compile of a jitted function for several devices of one kind.

``jax.jit`` compiles a function once per device it runs on: a study spread
over N host devices (one per CPU core) compiles its block program N
times, although the machine code is the same. :func:`compile_on_devices`
compiles it for the first device and loads that executable, serialised, onto
the others, so every device runs the same binary (its results are bit-identical
across devices by construction) and the compile is paid once. Loading uses
JAX's own path for executables from its persistent compilation cache (the
serialised executable with the compile options of the device it is loaded on).
If loading fails (another backend, a future JAX), the device compiles as
``jax.jit`` would.

When JAX loads the first device's executable from its persistent compilation
cache, the other devices load the bytes it read there (the serialisation of
the compile that filled the cache entry), not a serialisation of the loaded
executable: that one is not whole (its kernels are not all found after a
second load). The serialised executable is kept with the compiled ones, so a
device added later (a study on ``devices[:1]``, then on all of them) loads it
too.
"""

from __future__ import annotations

import collections
import contextlib
import threading

import jax

_LOCK = threading.Lock()
_HITS = [0]  # persistent-cache hits seen (JAX's monitoring event)
_LISTENING = [False]


_READS = threading.local()  # .entries: serialised executables JAX read from its cache


def _on_event(event: str, **kwargs) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS[0] += 1


def _listen() -> None:
    if not _LISTENING[0]:
        jax.monitoring.register_event_listener(_on_event)
        _watch_cache_reads()
        _LISTENING[0] = True


def _watch_cache_reads() -> None:
    """Keep, in the reading thread, each serialised executable JAX reads from its
    persistent cache while :func:`_cache_reads` is active there."""
    try:
        from jax._src import compilation_cache as cc

        original = cc.extract_executable_and_time
    except (ImportError, AttributeError):
        return

    def extract(entry):
        out = original(entry)
        reads = getattr(_READS, "entries", None)
        if reads is not None:
            reads.append(out[0])
        return out

    cc.extract_executable_and_time = extract


@contextlib.contextmanager
def _cache_reads():
    _READS.entries = []
    try:
        yield _READS.entries
    finally:
        _READS.entries = None


#: (function, device id, argument signature) -> compiled executable; most recent last.
_CACHE: collections.OrderedDict = collections.OrderedDict()
#: (function, argument signature) -> serialised executable of its fresh compile.
_SERIALIZED: collections.OrderedDict = collections.OrderedDict()
_CACHE_SIZE = 64


def _signature(args) -> tuple:
    leaves, tree = jax.tree_util.tree_flatten(args)
    return tree, tuple((tuple(jax.numpy.shape(x)), str(jax.numpy.result_type(x)))
                       for x in leaves)


@contextlib.contextmanager
def _load_instead_of_compiling(serialized: bytes):
    """Within the block, JAX's compile step loads ``serialized`` instead of compiling."""
    from jax._src import compiler

    original = compiler.compile_or_get_cached

    def load(backend, computation, devices, compile_options, host_callbacks,
             executable_devices, *args, **kwargs):
        return backend.deserialize_executable(serialized, executable_devices, compile_options)

    compiler.compile_or_get_cached = load
    try:
        yield
    finally:
        compiler.compile_or_get_cached = original


def _remember(cache, key, value):
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > _CACHE_SIZE:
        cache.popitem(last=False)
    return value


def compile_on_devices(fn, args_by_device: dict, compiler_options: dict | None = None) -> dict:
    """Compiled ``fn`` for each device, compiling at most once.

    Args:
      fn: a ``jax.jit``-wrapped function.
      args_by_device: ``{device: args}``, each ``args`` a tuple of arguments
        committed to that device (same shapes and dtypes on every device).
      compiler_options: per-program XLA options (``Lowered.compile``'s), or None.

    Returns:
      ``{device.id: compiled}``; ``compiled(*args)`` runs on that device.
      Executables are cached per (fn, device, argument shapes, options).
    """
    out = {}
    options = dict(compiler_options or {})
    with _LOCK:
        _listen()
        for d, args in args_by_device.items():
            sig = (_signature(args), tuple(sorted(options.items())))
            key = (fn, d.id, sig)
            serialized = _SERIALIZED.get((fn, sig))
            if key in _CACHE:
                _CACHE.move_to_end(key)
                out[d.id] = _CACHE[key]
                continue
            lowered = fn.lower(*args)
            compiled = None
            if serialized is not None:
                try:
                    with _load_instead_of_compiling(serialized):
                        compiled = lowered.compile(options or None)
                except Exception:  # noqa: BLE001 - any failure: compile as jit would
                    compiled = None
            if compiled is None:
                hits = _HITS[0]
                with _cache_reads() as reads:
                    compiled = lowered.compile(options or None)
                if _HITS[0] == hits:  # compiled here, not loaded from JAX's cache
                    serialized = _serialize(compiled, d)
                elif len(reads) == 1:  # loaded: pass on the bytes JAX read
                    serialized = reads[0]
                else:
                    serialized = None
                if serialized is not None:
                    _remember(_SERIALIZED, (fn, sig), serialized)
            out[d.id] = _remember(_CACHE, key, compiled)
    return out


def _serialize(compiled, device):
    try:
        return device.client.serialize_executable(compiled._executable.xla_executable)
    except Exception:  # noqa: BLE001 - not serialisable: every device compiles
        return None
