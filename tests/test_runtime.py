"""XLA_FLAGS set before JAX's backend starts (ftdo_jax.runtime)."""

import os
import subprocess
import sys

import pytest

from ftdo_jax import runtime
from ftdo_jax.runtime import configure_xla, with_flag


def test_flags_are_added_once_and_the_users_win(monkeypatch):
    monkeypatch.setattr(runtime, "cpu_has_avx512", lambda: False)  # the CPU's flag: below
    env = {}
    flags = configure_xla(host_devices=3, environ=env)
    assert "--xla_force_host_platform_device_count=3" in flags.split()
    assert env["XLA_FLAGS"] == flags
    assert configure_xla(host_devices=3, environ=env) == flags  # idempotent
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=5 --xla_cpu_opt_preset=DEFAULT"}
    assert configure_xla(host_devices=2, environ=env) == env["XLA_FLAGS"]
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=5",
                                        "--xla_cpu_opt_preset=DEFAULT"]
    env = {}
    configure_xla(host_devices=0, environ=env)
    assert f"--xla_force_host_platform_device_count={os.cpu_count()}" in env["XLA_FLAGS"]
    assert configure_xla(preset=False, wide_vectors=False, environ={}) == ""
    assert runtime.without_flags("--a=1 --b=2 --a", "a") == "--b=2"
    assert runtime.without_flags("--a=1 --b=2 --c", {"a", "c"}) == "--b=2"
    # a flag whose name only starts like another's does not count as it
    assert with_flag("--xla_cpu_opt_preset_x=1", "xla_cpu_opt_preset", "A").endswith(
        "--xla_cpu_opt_preset=A")


def test_wide_vectors_where_the_cpu_has_avx512_and_the_users_win(tmp_path, monkeypatch):
    flag = f"--{runtime.VECTOR_WIDTH_FLAG}={runtime.WIDE_VECTOR_BITS}"
    zen4, avx2 = tmp_path / "zen4", tmp_path / "avx2"
    zen4.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512dq avx512vl\n\n"
                    "processor\t: 1\nflags\t\t: fpu sse2 avx2 avx512f avx512dq avx512vl\n")
    avx2.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 fma avx512_not_f\n")
    assert runtime.cpu_has_avx512(str(zen4))
    assert not runtime.cpu_has_avx512(str(avx2))
    assert not runtime.cpu_has_avx512(str(tmp_path / "absent"))
    assert flag in configure_xla(wide_vectors=True, environ={}).split()
    assert flag not in configure_xla(wide_vectors=False, environ={}).split()
    users = {"XLA_FLAGS": f"--{runtime.VECTOR_WIDTH_FLAG}=256"}
    flags = configure_xla(wide_vectors=True, environ=users).split()
    assert f"--{runtime.VECTOR_WIDTH_FLAG}=256" in flags and flag not in flags
    for wide in (True, False):  # the default follows the CPU
        monkeypatch.setattr(runtime, "cpu_has_avx512", lambda wide=wide: wide)
        assert (flag in configure_xla(environ={}).split()) == wide


def test_wide_vectors_compute_the_same_bits():
    """``xla_cpu_prefer_vector_width`` reorders no arithmetic: the batched rollout
    (with model error) gives the same bits at 256 and 512 bits."""
    import jax
    import numpy as np

    from ftdo_jax import TwoLinkArm
    from ftdo_jax.batch import batch_rollout

    q0 = 0.2 + 0.3 * np.random.default_rng(1).standard_normal((64, 2))
    fn = jax.jit(lambda q: batch_rollout(q0=q, t_final=0.05, model=TwoLinkArm(m2=0.9)))
    outs = [fn.lower(q0).compile({runtime.VECTOR_WIDTH_FLAG: bits})(q0) for bits in (256, 512)]
    for a, b in zip(*(jax.tree_util.tree_leaves(o) for o in outs), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_one_thread_sets_nproc_once_and_the_users_win():
    env = {}
    configure_xla(threads=1, environ=env)
    assert env["NPROC"] == "1"
    env = {"NPROC": "3"}
    configure_xla(threads=1, environ=env)
    assert env["NPROC"] == "3"
    env = {}
    configure_xla(host_devices=2, environ=env)  # threads=None: XLA's own pool
    assert "NPROC" not in env
    with pytest.raises(ValueError, match="threads"):
        configure_xla(threads=0, environ={})


def test_one_device_commands_run_one_thread_and_studies_every_core():
    from ftdo_jax.cli import ONE_THREAD_COMMANDS, build_parser, configure_runtime

    commands = set(build_parser()._subparsers._group_actions[0].choices)
    assert ONE_THREAD_COMMANDS < commands  # every name is a command; some are not in it
    for command in ("montecarlo", "sweep", "bench"):
        env = {}
        configure_runtime(command, env)
        assert f"--xla_force_host_platform_device_count={os.cpu_count()}" in env["XLA_FLAGS"]
        assert "NPROC" not in env
    for command in ("tune", "simulate", "reproduce"):
        env = {}
        configure_runtime(command, env)
        assert "--xla_force_host_platform_device_count=1" in env["XLA_FLAGS"].split()
        assert env["NPROC"] == "1"


def test_preset_only_where_jaxlib_has_it(monkeypatch):
    monkeypatch.setattr(runtime.metadata, "version", lambda name: "0.9.0")
    assert not runtime.preset_supported()
    assert "opt_preset" not in configure_xla(wide_vectors=False, environ={})
    monkeypatch.setattr(runtime.metadata, "version", lambda name: "0.10.2")
    assert runtime.preset_supported()
    assert configure_xla(wide_vectors=False, environ={}) == (
        f"--xla_cpu_opt_preset={runtime.COMPILE_PRESET}")


def test_per_program_preset_options(monkeypatch):
    """``preset_options``: the option where jaxlib has presets and the backend is the
    CPU; none where the user named a preset in XLA_FLAGS (configure_xla marks its own)."""
    monkeypatch.setattr(runtime.metadata, "version", lambda name: "0.10.2")
    want = {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"}
    assert runtime.preset_options("FAST_COMPILE", environ={}) == want
    ours = {}
    configure_xla(environ=ours)
    assert ours[runtime.PRESET_MARK] == runtime.COMPILE_PRESET
    assert runtime.preset_options("FAST_COMPILE", environ=ours) == want
    for named in ("FAST_RUNTIME", runtime.COMPILE_PRESET):
        users = {"XLA_FLAGS": f"--xla_cpu_opt_preset={named}"}
        configure_xla(environ=users)
        assert runtime.PRESET_MARK not in users
        assert runtime.preset_options("FAST_COMPILE", environ=users) == {}
    monkeypatch.setattr(runtime.metadata, "version", lambda name: "0.9.0")
    assert runtime.preset_options("FAST_COMPILE", environ={}) == {}


@pytest.mark.skipif(not runtime.preset_supported(), reason="jaxlib < 0.10 has no CPU preset")
def test_the_cli_runs_with_the_preset_and_the_backend_accepts_it(tmp_path):
    """And a one-device command (``bounds``) runs on one host device, one thread,
    with its compiled programs kept in the user's cache folder."""
    code = ("import os, sys; from ftdo_jax.cli import main; "
            "rc = main(['bounds']); import jax; "
            "print(os.environ['XLA_FLAGS'], 'devices', jax.device_count(), "
            "'NPROC', os.environ.get('NPROC'), 'cache', jax.config.jax_compilation_cache_dir); "
            "sys.exit(rc)")
    env = dict(os.environ)
    for name in ("XLA_FLAGS", "NPROC", "JAX_COMPILATION_CACHE_DIR", "FTDO_COMPILE_CACHE"):
        env.pop(name, None)
    env["XDG_CACHE_HOME"] = str(tmp_path)
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    last = p.stdout.splitlines()[-1].split()
    assert f"--xla_cpu_opt_preset={runtime.COMPILE_PRESET}" in last
    assert last[-6:] == ["devices", "1", "NPROC", "1", "cache", str(tmp_path / "ftdo_jax" / "xla")]
    assert (tmp_path / "ftdo_jax" / "xla").is_dir()


def test_the_compile_cache_folder_and_who_wins(tmp_path):
    env = {"XDG_CACHE_HOME": str(tmp_path)}
    assert runtime.configure_compile_cache(env) == str(tmp_path / "ftdo_jax" / "xla")
    assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "ftdo_jax" / "xla")
    assert (tmp_path / "ftdo_jax" / "xla").is_dir()
    users = {"JAX_COMPILATION_CACHE_DIR": "/elsewhere", "FTDO_COMPILE_CACHE": "off"}
    assert runtime.configure_compile_cache(users) == "/elsewhere"  # JAX's own variable wins
    named = {"FTDO_COMPILE_CACHE": str(tmp_path / "mine")}
    assert runtime.configure_compile_cache(named) == str(tmp_path / "mine")
    for off in ("off", "0", "False", " none "):
        env = {"FTDO_COMPILE_CACHE": off, "XDG_CACHE_HOME": str(tmp_path / "x")}
        assert runtime.configure_compile_cache(env) is None
        assert "JAX_COMPILATION_CACHE_DIR" not in env
    assert not (tmp_path / "x").exists()


def test_every_command_but_the_bench_keeps_its_programs(tmp_path):
    from ftdo_jax.cli import build_parser, configure_runtime
    from ftdo_jax.commands import UNCACHED_COMMANDS

    commands = set(build_parser()._subparsers._group_actions[0].choices)
    assert UNCACHED_COMMANDS < commands
    for command in commands:
        env = {"XDG_CACHE_HOME": str(tmp_path)}
        configure_runtime(command, env)
        assert ("JAX_COMPILATION_CACHE_DIR" in env) == (command not in UNCACHED_COMMANDS), command
    env = {"XDG_CACHE_HOME": str(tmp_path)}
    configure_runtime("tune", env, cache=False)  # the bench's one-device children
    assert "JAX_COMPILATION_CACHE_DIR" not in env and env["NPROC"] == "1"


def test_the_help_names_the_settings_and_every_one_thread_command():
    from ftdo_jax.cli import ONE_THREAD_COMMANDS, build_parser

    text = " ".join(build_parser().format_help().split())
    for name in ("FTDO_COMPILE_CACHE=off", "JAX_COMPILATION_CACHE_DIR", "XLA_FLAGS", "NPROC",
                 "AVX-512", "ftdo bench always compiles"):
        assert name in text, name
    assert all(f" {command}" in text.split("thread, for")[1].split(")")[0]
               for command in ONE_THREAD_COMMANDS)


def test_an_unwritable_cache_home_falls_back_to_the_temporary_folder(tmp_path, monkeypatch):
    home = tmp_path / "file"
    home.write_text("")  # a file: no folder can be made under it
    monkeypatch.setattr(runtime.tempfile, "gettempdir", lambda: str(tmp_path))
    folder = runtime.user_cache_dir("xla", {"XDG_CACHE_HOME": str(home)})
    assert folder.parent == tmp_path and folder.name.startswith("ftdo_jax-xla-")
    assert folder.is_dir()


def test_unrolled_threefry_draws_the_same_bits_without_a_loop():
    """Keys, random bits, the scenario draw and the measurement noise, lowered with
    JAX's CPU loop and with the unrolled rounds: the same bits (the scenario's
    floats, computed from them in programs fused differently, to the last bit),
    and only the first has a while loop."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ftdo_jax.scenarios import NoisyGains, ScenarioConfig, draw_scenario, measurement_noise

    if not runtime.set_threefry_lowering(False):
        pytest.skip("this JAX has no threefry lowering to choose")
    # split, fold_in, uniform draws of several shapes, and normal draws (the noise)
    cfg = ScenarioConfig(families=("sinusoid", "model_error", "initial_state", "noise"))

    def bits(keys):
        k = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
        return (k, jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys),
                jax.vmap(lambda k: jax.random.bits(k, (3, 2), jnp.uint64))(keys))

    def draw(keys, t):
        s = jax.vmap(lambda k: draw_scenario(k, cfg))(keys)
        g = NoisyGains(inner=None, key=jax.random.wrap_key_data(s.noise_key[0]),
                       sigma_q=1.0, sigma_dq=1.0)
        return s, measurement_noise(t, s.q0[0], s.dq0[0], g)

    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(5))
    out, text = {}, {}
    try:
        for unrolled in (False, True):
            runtime.set_threefry_lowering(unrolled)
            # new functions, so that each is lowered anew
            lowered = jax.jit(lambda k, t: (bits(k), draw(k, t))).lower(keys, 0.0123)
            text[unrolled] = lowered.as_text()
            out[unrolled] = lowered.compile()(keys, 0.0123)
    finally:
        runtime.set_threefry_lowering(True)
    assert "stablehlo.while" in text[False] and "stablehlo.while" not in text[True]
    for a, b in zip(*(jax.tree_util.tree_leaves(out[u][0]) for u in (False, True)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(*(jax.tree_util.tree_leaves(out[u][1]) for u in (False, True)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-16, atol=0)


def test_test_processes_compile_with_the_test_flags_and_shipped_ones_without(monkeypatch):
    import conftest

    monkeypatch.setattr(runtime, "cpu_has_avx512", lambda: False)  # exact flag lists below

    flags = os.environ.get("XLA_FLAGS", "")
    names = [f"--{k}=" for k in conftest.TEST_XLA_FLAGS]
    assert conftest.TEST_FLAGS_ON == (not conftest.SHIPPED and runtime.preset_supported())
    if conftest.TEST_FLAGS_ON:
        assert all(n in flags for n in names)
    else:
        assert not any(n in flags for n in names)
    env = conftest.shipped_environ({"XLA_FLAGS": f"{flags} --xla_cpu_opt_preset=FAST_COMPILE"})
    assert env["FTDO_TEST_COMPILE"] == "shipped"
    assert not any(n in env["XLA_FLAGS"] for n in names)
    assert "--xla_cpu_opt_preset=FAST_COMPILE" in env["XLA_FLAGS"].split()
    env = conftest.subprocess_environ(
        3, {"XLA_FLAGS": "--xla_force_host_platform_device_count=5 --xla_cpu_opt_preset=DEFAULT"},
        PYTHONPATH="x")
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_opt_preset=DEFAULT",
                                        "--xla_force_host_platform_device_count=3"]
    assert env["PYTHONPATH"] == "x"


@pytest.mark.shipped_compile
def test_a_shipped_compile_test_runs_with_ftdos_flags_only():
    """Marked ``shipped_compile``: run by a child pytest whose XLA flags are ftdo's
    (where the suite's own flags are on; elsewhere it runs in the test process)."""
    import conftest

    assert not conftest.TEST_FLAGS_ON
    assert conftest.SHIPPED or not runtime.preset_supported()
    flags = os.environ.get("XLA_FLAGS", "")
    assert not any(f"--{k}=" in flags for k in conftest.TEST_XLA_FLAGS)
    assert flags.split() == configure_xla(environ={"XLA_FLAGS": flags}).split()
