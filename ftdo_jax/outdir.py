"""One writer per output folder: a lock held for the whole run of a command.

Every command that writes an output folder takes its lock (:func:`hold`)
before it writes there and keeps it to the end of the run; a second writer
(another study, or ``--resume`` of a running one) is refused with
:class:`FolderBusy`, one line naming the folder and the holder.

The lock is the file ``DIR/.ftdo.lock``, locked with ``fcntl.flock`` on a
descriptor kept open, and holding the holder's pid, host, command and start
time as JSON (for the message). The kernel releases a ``flock`` when its
process ends, however it ends, so a lock left by a killed process (``kill
-9``) does not block: the next writer finds the lock free and the file still
naming the dead holder, takes it over and says so in one line. Where the
file system has no ``flock``, the JSON decides: a holder on this host whose
pid is not alive, or alive with another start time (the pid reused), is
dead. The lock is released, and its file removed, on :func:`release_all`
(the ``ftdo`` command calls it on every exit) or at interpreter exit.
"""

from __future__ import annotations

import atexit
import datetime
import errno
import json
import os
import socket
import sys
from pathlib import Path

from ftdo_jax.errors import ConfigError

try:
    import fcntl
except ImportError:  # pragma: no cover  (not POSIX)
    fcntl = None

#: The lock file's name inside the folder.
LOCK_NAME = ".ftdo.lock"

#: Folders held by this process: realpath -> open lock file.
_HELD: dict[str, object] = {}


class FolderBusy(ConfigError):
    """Another live process holds the folder's lock."""

    def __init__(self, folder, holder: dict):
        self.folder, self.holder = str(folder), holder
        ValueError.__init__(self, f"out = {self.folder!r}: in use by another writer "
                                  f"({describe(holder)}); wait for it to end or use another "
                                  "folder")
        self.field, self.value, self.allowed = "out", self.folder, "in use by another writer"


def describe(holder: dict) -> str:
    """``pid 123 on host, started 2025-01-01 12:00:00: ftdo montecarlo ...``."""
    if not holder:
        return "holder unknown"
    return (f"pid {holder.get('pid')} on {holder.get('host')}, started "
            f"{holder.get('started')}: {holder.get('command')}")


def proc_start(pid: int):
    """The start time of process ``pid`` (clock ticks since boot, field 22 of
    ``/proc/PID/stat``), or None where it cannot be read."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as fh:
            stat = fh.read().decode(errors="replace")
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def alive(holder: dict) -> bool:
    """Whether the process ``holder`` names is still running (True where this
    host cannot tell: another host, or no pid)."""
    pid = holder.get("pid")
    if holder.get("host") != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    start, now = holder.get("proc_start"), proc_start(pid)
    return start is None or now is None or start == now


def _me(command: str | None) -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "command": command or " ".join(["ftdo", *sys.argv[1:]]),
            "started": datetime.datetime.now().isoformat(sep=" ", timespec="seconds"),
            "proc_start": proc_start(os.getpid())}


def _read(fh) -> dict:
    try:
        fh.seek(0)
        data = json.loads(fh.read() or "{}")
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _flock(fh, kind) -> bool:
    """``flock`` without waiting: True if taken, False if another holds it; None
    where the file system has no ``flock``."""
    if fcntl is None:
        return None
    try:
        fcntl.flock(fh.fileno(), kind | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as exc:
        if exc.errno in (errno.ENOLCK, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOSYS):
            return None
        raise


def probe(folder) -> None:
    """Refuse (:class:`FolderBusy`) if a live writer holds ``folder``; writes
    nothing (a command checks this before it checks the folder's contents)."""
    path = Path(folder) / LOCK_NAME
    if os.path.realpath(folder) in _HELD or not path.is_file():
        return
    try:
        fh = open(path)
    except OSError:
        return
    with fh:
        got = _flock(fh, fcntl.LOCK_SH) if fcntl is not None else None
        if got is False or (got is None and _read(fh) and alive(_read(fh))):
            raise FolderBusy(folder, _read(fh))


def hold(folder, command: str | None = None) -> Path:
    """Create ``folder`` (and its parents) and take its lock for this process.

    Holding it already is fine (one process may call this more than once).

    Raises:
      FolderBusy: another live process holds it.
      OSError: the folder or its lock file cannot be written (read-only).
    """
    folder = Path(folder)
    key = os.path.realpath(folder)
    if key in _HELD:
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    for _ in range(20):  # a holder may remove the file between our open and flock
        fh = open(path, "a+")
        got = _flock(fh, fcntl.LOCK_EX) if fcntl is not None else None
        old = _read(fh)
        if got is False or (got is None and old and alive(old)):
            fh.close()
            raise FolderBusy(folder, old)
        try:
            same = os.fstat(fh.fileno()).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        fh.close()
    else:  # pragma: no cover
        raise FolderBusy(folder, {})
    if old and old.get("pid") != os.getpid():
        print(f"ftdo: note: {folder}: took over the lock left by a writer that is no longer "
              f"running ({describe(old)})", file=sys.stderr)
    fh.seek(0)
    fh.truncate()
    fh.write(json.dumps(_me(command)) + "\n")
    fh.flush()
    _HELD[key] = (fh, path)
    return folder


def release(folder) -> None:
    """Release ``folder``'s lock (if this process holds it) and remove its file."""
    entry = _HELD.pop(os.path.realpath(folder), None)
    if entry is None:
        return
    fh, path = entry
    try:
        os.unlink(path)
    except OSError:
        pass
    fh.close()


def release_all() -> None:
    """Release every lock this process holds."""
    for key in list(_HELD):
        release(key)


def held() -> list[str]:
    """The folders this process holds (real paths)."""
    return list(_HELD)


atexit.register(release_all)
