"""Errors raised on bad input.

Every message names the field, the value received and what is allowed, on one
line, so the CLI can print it and exit with status 2.
"""

from __future__ import annotations

import warnings

#: Longest shown representation of a value (longer ones are cut with "...").
MAX_VALUE_CHARS = 120


def show_value(value) -> str:
    """A one-line, bounded ``repr`` of ``value`` (arrays as lists)."""
    try:
        import numpy as np

        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value[:40])
    text = " ".join(repr(value).split())
    if len(text) > MAX_VALUE_CHARS:
        text = text[: MAX_VALUE_CHARS - 3] + "..."
    return text


class ConfigError(ValueError):
    """Bad user input: a field's value is outside what is allowed."""

    def __init__(self, field: str, value, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field} = {show_value(value)}: {' '.join(str(allowed).split())}")


class DivergedError(RuntimeError):
    """A rollout left the finite / bounded region."""


class InputWarning(UserWarning):
    """A legal but suspicious input (the CLI prints it as one line)."""


def warn(message: str, *, depth: int = 1) -> None:
    """Issue ``message`` as an :class:`InputWarning`, attributed to the caller's
    caller (``depth`` = 1), or to the frame ``depth`` − 1 levels above it."""
    warnings.warn(message, InputWarning, stacklevel=2 + depth)
