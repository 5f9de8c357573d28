"""Errors raised on bad input.

Every message names the field, the value received and what is allowed, so the
CLI can print it as one line and exit with status 2.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """Bad user input: a field's value is outside what is allowed."""

    def __init__(self, field: str, value, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field} = {value!r}: {allowed}")


class DivergedError(RuntimeError):
    """A rollout left the finite / bounded region."""
