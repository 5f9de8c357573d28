"""The CLI's :class:`~ftdo_jax.errors.InputWarning` lines, held until the input
is known to be valid, so that a refused input prints its one error line and
nothing else."""

from __future__ import annotations

import sys

#: Lines held back (None: print at once).
_held: list | None = None
#: Lines printed since :func:`hold_warnings` (each is printed once).
_shown: set = set()


def hold_warnings() -> None:
    """Hold :class:`~ftdo_jax.errors.InputWarning` lines until :func:`ready` (the CLI's main)."""
    global _held, _shown
    _held, _shown = [], set()


def show_warning(message) -> None:
    """Print ``message`` as one ``ftdo: warning:`` line, or hold it while held;
    a line already printed or held is not repeated."""
    line = f"ftdo: warning: {' '.join(str(message).split())}"
    if _held is not None:
        if line not in _held:
            _held.append(line)
    elif line not in _shown:
        _shown.add(line)
        print(line, file=sys.stderr)


def ready() -> None:
    """The input is valid: print the held warnings, and print later ones at once."""
    global _held
    held, _held = _held, None
    if held:
        for line in held:
            _shown.add(line)
            print(line, file=sys.stderr)


def drop_warnings() -> None:
    """The input was refused: forget the held warnings."""
    global _held
    _held = None
