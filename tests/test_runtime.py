"""XLA_FLAGS set before JAX's backend starts (ftdo_jax.runtime)."""

import os
import subprocess
import sys

import pytest

from ftdo_jax import runtime
from ftdo_jax.runtime import configure_xla, with_flag


def test_flags_are_added_once_and_the_users_win():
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
    assert configure_xla(preset=False, environ={}) == ""
    # a flag whose name only starts like another's does not count as it
    assert with_flag("--xla_cpu_opt_preset_x=1", "xla_cpu_opt_preset", "A").endswith(
        "--xla_cpu_opt_preset=A")


def test_preset_only_where_jaxlib_has_it(monkeypatch):
    monkeypatch.setattr(runtime.metadata, "version", lambda name: "0.9.0")
    assert not runtime.preset_supported()
    assert "opt_preset" not in configure_xla(environ={})
    monkeypatch.setattr(runtime.metadata, "version", lambda name: "0.10.2")
    assert runtime.preset_supported()
    assert configure_xla(environ={}) == f"--xla_cpu_opt_preset={runtime.COMPILE_PRESET}"


@pytest.mark.skipif(not runtime.preset_supported(), reason="jaxlib < 0.10 has no CPU preset")
def test_the_cli_runs_with_the_preset_and_the_backend_accepts_it():
    code = ("import os, sys; from ftdo_jax.cli import main; "
            "rc = main(['bounds']); import jax; jax.devices(); "
            "print(os.environ['XLA_FLAGS']); sys.exit(rc)")
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"--xla_cpu_opt_preset={runtime.COMPILE_PRESET}" in p.stdout.split()
