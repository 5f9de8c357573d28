"""Words for long waits: a note while XLA compiles, and study progress bars.

``compiling(what)`` wraps the first call of a jitted function. If the call is
still running after ``delay`` seconds (a compile; later calls with the same
shapes reuse it), one line goes to stderr::

    ftdo: compiling the study's block program (once per shape)…

``progress_callback(progress, total)`` turns the ``progress`` argument of a
study into a callable ``(n_done_increment) -> None``: None stays None, True
gives a tqdm bar on stderr, a callable is used as it is.
"""

from __future__ import annotations

import contextlib
import sys
import threading

#: Seconds a first call may take before the compiling note is printed.
COMPILE_NOTICE_DELAY = 1.0


class CompileNotice:
    """One line on stderr if :meth:`stop` is not called within ``delay`` seconds.

    ``start()`` before the first call of a jitted function, ``stop()`` when its
    first result is in (e.g. from a progress callback): a compile that takes
    longer than ``delay`` is announced, a quick call says nothing.
    """

    def __init__(self, what: str = "", *, delay: float = COMPILE_NOTICE_DELAY, stream=None):
        self.text = "ftdo: compiling" + (f" {what}" if what else "") + " (once per shape)…"
        self.delay = delay
        self.stream = stream
        self._timer = None

    def _say(self) -> None:
        out = sys.stderr if self.stream is None else self.stream
        try:
            from tqdm import tqdm

            tqdm.write(self.text, file=out)  # keeps an open progress bar intact
        except ImportError:  # pragma: no cover
            print(self.text, file=out, flush=True)

    def start(self) -> "CompileNotice":
        self.stop()
        self._timer = threading.Timer(self.delay, self._say)
        self._timer.daemon = True
        self._timer.start()
        return self

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None


@contextlib.contextmanager
def compiling(what: str = "", *, delay: float = COMPILE_NOTICE_DELAY, stream=None):
    """Print one line on stderr if the enclosed call takes more than ``delay`` s.

    Args:
      what: what is being compiled ("the study's block program").
      delay: seconds to wait before the note; calls that return sooner say nothing.
      stream: where to write (default ``sys.stderr``).
    """
    note = CompileNotice(what, delay=delay, stream=stream).start()
    try:
        yield
    finally:
        note.stop()


class _Bar:
    """A tqdm bar as a ``(n) -> None`` callable that closes itself at ``total``."""

    def __init__(self, total: int, desc: str):
        from tqdm import tqdm

        self.bar = tqdm(total=total, unit="sample", desc=desc, file=sys.stderr,
                        dynamic_ncols=True, smoothing=0.3)
        self.total = total

    def __call__(self, n: int) -> None:
        self.bar.update(n)
        if self.bar.n >= self.total:
            self.bar.close()


def progress_callback(progress, total: int, desc: str = "study"):
    """The callable a study reports to: None, True (a tqdm bar) or a callable."""
    if progress is None or progress is False:
        return None
    if progress is True:
        return _Bar(total, desc)
    if callable(progress):
        return progress
    from ftdo_jax.errors import ConfigError

    raise ConfigError("progress", progress, "must be None, True/False or a callable (n) -> None")
