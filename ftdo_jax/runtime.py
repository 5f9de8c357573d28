"""XLA settings read when JAX's backend starts: host devices and the CPU compile preset.

XLA reads ``XLA_FLAGS`` once, when the first computation starts the backend, so
these functions edit the environment and must run before that (``ftdo`` calls
:func:`configure_xla` first thing; a script calls it before its first JAX
operation). Nothing here imports JAX.

The CPU compile preset ``--xla_cpu_opt_preset=FAST_COMPILE`` (jaxlib ≥ 0.10)
spends less of XLA's optimisation pipeline on each program. On the closed
loop it costs nothing at run time and makes the reverse-mode gradient
cheaper to compile and to run (``ftdo bench --xla-flags``; the figures are in
``docs/performance.md``). ``ftdo`` therefore sets it unless ``XLA_FLAGS``
already names a preset; ``--xla_cpu_opt_preset=DEFAULT`` in ``XLA_FLAGS``
keeps XLA's own.
"""

from __future__ import annotations

import os
import re
from importlib import metadata

#: The CPU compile preset ``ftdo`` asks for.
COMPILE_PRESET = "FAST_COMPILE"

#: The first jaxlib whose XLA knows ``--xla_cpu_opt_preset`` (an unknown flag
#: aborts the process when the backend starts).
PRESET_SINCE = (0, 10)


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text)[:3])


def preset_supported() -> bool:
    """Whether the installed jaxlib's XLA accepts ``--xla_cpu_opt_preset``."""
    try:
        return _version(metadata.version("jaxlib")) >= PRESET_SINCE
    except metadata.PackageNotFoundError:
        return False


def with_flag(flags: str, name: str, value) -> str:
    """``flags`` with ``--name=value`` appended, unless ``flags`` already sets ``name``."""
    if re.search(rf"(^|\s)--{re.escape(name)}(=|\s|$)", flags):
        return flags
    return f"{flags} --{name}={value}".strip()


def configure_xla(*, host_devices: int | None = None, preset: bool = True,
                  environ=os.environ) -> str:
    """Set ``XLA_FLAGS`` for the closed loop before JAX's backend starts.

    Args:
      host_devices: expose this many CPU host devices
        (``--xla_force_host_platform_device_count``); None leaves the count
        alone, 0 means one per CPU core.
      preset: ask for :data:`COMPILE_PRESET` where the installed jaxlib has it.
      environ: the environment to edit (default ``os.environ``).

    Flags already in ``XLA_FLAGS`` are kept and win. Returns the new value.
    """
    flags = environ.get("XLA_FLAGS", "")
    if host_devices is not None:
        n = host_devices or os.cpu_count() or 1
        flags = with_flag(flags, "xla_force_host_platform_device_count", n)
    if preset and preset_supported():
        flags = with_flag(flags, "xla_cpu_opt_preset", COMPILE_PRESET)
    if flags:
        environ["XLA_FLAGS"] = flags
    return flags
