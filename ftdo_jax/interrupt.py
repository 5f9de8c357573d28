"""Stop requests: SIGINT and SIGTERM as a flag that long loops check between steps.

Inside :func:`deferred`, the first SIGINT or SIGTERM only sets a flag
(:func:`requested`); a loop that checks it between its steps (each one
jitted call) stops at the next, writes what it has and the command exits
with :func:`exit_status` (130 for SIGINT, 143 for SIGTERM, as a shell
reports a process ended by that signal). A second signal stops at once
(``KeyboardInterrupt``). Outside :func:`deferred` the signals keep Python's
behaviour, except that :func:`terminate_as_interrupt` (the ``ftdo``
command's) makes SIGTERM raise :class:`Terminated`, so that ``finally``
blocks run (output folder locks are released) and the command exits 143.
"""

from __future__ import annotations

import contextlib
import signal
import threading

#: The signal received inside :func:`deferred` (None: none yet).
_received: int | None = None


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised as an interrupt (the command exits with status 143)."""


def requested() -> bool:
    """Whether a stop was requested (a signal arrived inside :func:`deferred`)."""
    return _received is not None


def received() -> int | None:
    """The signal number that requested the stop, or None."""
    return _received


def exit_status(signum: int | None = None) -> int:
    """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM."""
    signum = _received if signum is None else signum
    return 128 + int(signum if signum is not None else signal.SIGINT)


def request(signum: int = signal.SIGINT) -> None:
    """Request a stop as the signal ``signum`` would (tests, callbacks)."""
    global _received
    if _received is None:
        _received = int(signum)


def reset() -> None:
    """Forget a stop request."""
    global _received
    _received = None


def _on_signal(signum, frame):
    if _received is not None:  # a second signal: stop now
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    request(signum)


@contextlib.contextmanager
def deferred():
    """Within the block, SIGINT and SIGTERM request a stop instead of raising.

    The previous handlers are restored on exit; the request stays readable
    (:func:`requested`) until :func:`reset`. Outside the main thread this
    installs nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _raise_terminated(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def terminate_as_interrupt():
    """Within the block, SIGTERM raises :class:`Terminated` (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
