"""Tests run in float64 (turned on here, never on import of the library)."""

import jax

jax.config.update("jax_enable_x64", True)
