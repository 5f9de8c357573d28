"""One compile for every device: ftdo_jax.executables.compile_on_devices."""

import os
import subprocess
import sys
import textwrap

from conftest import subprocess_environ

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import sys
    import jax, jax.numpy as jnp, numpy as np
    from jax._src import compiler
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from ftdo_jax.executables import compile_on_devices

    real = [0]
    original = compiler.backend_compile_and_load
    def counting(*a, **k):
        real[0] += 1
        return original(*a, **k)
    compiler.backend_compile_and_load = counting

    @jax.jit
    def f(x, w):
        def body(c, _):
            return jnp.sin(c) * w + jnp.exp(-c * c), None
        return jax.lax.scan(body, x, None, length=50)[0]

    devs = jax.devices()
    x = np.linspace(-1.0, 1.0, 64)
    args = {d: (jax.device_put(x, d), jax.device_put(np.float64(0.7), d)) for d in devs}
    # the first device alone, then all: a device added later loads the same executable
    first = compile_on_devices(f, {devs[0]: args[devs[0]]})
    progs = compile_on_devices(f, args)
    assert progs[devs[0].id] is first[devs[0].id]
    n_compiles = real[0]
    outs = [progs[d.id](*args[d]) for d in devs]
    assert [next(iter(o.devices())) for o in outs] == devs
    ref = np.asarray(f(x, 0.7))
    assert all(np.array_equal(np.asarray(o), ref) for o in outs)
    again = compile_on_devices(f, args)
    assert all(again[d.id] is progs[d.id] for d in devs)
    print(len(devs), n_compiles)
""")


def _run(tmp_path, cache=None):
    script = tmp_path / "exe.py"
    script.write_text(SCRIPT)
    env = subprocess_environ(host_devices=2, PYTHONPATH=ROOT)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return [int(v) for v in out.stdout.split()[-2:]]


def test_two_devices_compile_once_and_run_the_same_binary(tmp_path):
    assert _run(tmp_path) == [2, 1]


def test_a_program_from_the_persistent_cache_still_runs_on_every_device(tmp_path):
    """An executable JAX loaded from its cache is not serialised again (it would lack
    kernels when loaded again): the other device loads the bytes JAX read there."""
    cache = tmp_path / "cache"
    assert _run(tmp_path, cache) == [2, 1]  # fills the cache for device 0
    assert _run(tmp_path, cache) == [2, 0]  # device 0 from the cache, device 1 its bytes


def test_per_program_options_reach_the_compile_and_key_the_cache(monkeypatch):
    """``compiler_options`` are handed to ``Lowered.compile``; the same program with
    other options is compiled again, not taken from the cache."""
    import jax
    import jax.numpy as jnp
    from jax import stages

    from ftdo_jax.executables import compile_on_devices

    seen = []
    original = stages.Lowered.compile

    def recording(self, compiler_options=None, **kw):
        seen.append(dict(compiler_options or {}))
        return original(self, compiler_options, **kw)

    monkeypatch.setattr(stages.Lowered, "compile", recording)
    f = jax.jit(lambda x: jnp.sin(x) * 2.0)
    d = jax.devices()[0]
    args = {d: (jax.device_put(jnp.linspace(0.0, 1.0, 8), d),)}
    plain = compile_on_devices(f, args)
    fast = compile_on_devices(f, args, {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"})
    assert fast[d.id] is not plain[d.id]
    assert seen == [{}, {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"}]
    assert compile_on_devices(f, args)[d.id] is plain[d.id]
    assert len(seen) == 2
