"""Controllers by name. Each is a :class:`Controller` of two pure functions."""

from __future__ import annotations

from ftdo_jax.controllers.base import Controller
from ftdo_jax.controllers.bfttc import BFTTC, BFTTC_FTDO
from ftdo_jax.controllers.ctpd import CTPD, PDGains

CONTROLLERS: dict[str, Controller] = {c.name: c for c in (BFTTC_FTDO, BFTTC, CTPD)}


def register_controller(controller: Controller) -> Controller:
    """Add a controller to the registry (used by other modules and users)."""
    CONTROLLERS[controller.name] = controller
    return controller


from ftdo_jax.controllers.nstsmc import NSTSMC, NSTSMCGains  # noqa: E402, F401

register_controller(NSTSMC)

from ftdo_jax.controllers.nstsmc_rate import NSTSMC_RATE, NSTSMCRateGains  # noqa: E402, F401

register_controller(NSTSMC_RATE)


def get_controller(name: str) -> Controller:
    """The controller called ``name``; ConfigError for an unknown one."""
    if isinstance(name, Controller):
        return name
    if name not in CONTROLLERS:
        from ftdo_jax.errors import ConfigError

        raise ConfigError("controller", name, f"unknown; allowed: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


__all__ = ["CONTROLLERS", "Controller", "PDGains", "get_controller", "register_controller"]
