"""Stage drivers: a registry of back ends, imported only when asked for.

``DRIVERS`` maps a name to ``(module, class)`` (as python-can's interface table
does), so importing this package never imports zenoh or the simulator.
"""

from __future__ import annotations

import importlib
from typing import Any

from common.errors import ValidationError

__all__ = ["DEFAULT_DRIVER", "DRIVERS", "get_driver"]

DEFAULT_DRIVER = "sim"

#: Back end name -> (module, class).
DRIVERS: dict[str, tuple[str, str]] = {
    "sim": ("target.drivers.sim", "SimDriver"),
    "zenoh-io": ("target.drivers.zenoh_io", "ZenohIODriver"),
    "cia402": ("target.drivers.cia402", "Cia402Driver"),
}


def get_driver(name: str = DEFAULT_DRIVER, **kwargs: Any):
    """Create (not open) the driver registered as ``name``.

    Parameters
    ----------
    name : str
        A key of :data:`DRIVERS`.
    **kwargs
        Passed to the driver's constructor (unknown ones are errors there).

    Returns
    -------
    target.drivers.base.Driver

    Raises
    ------
    ValidationError
        ``name`` is not registered (the message lists the known names).
    """
    try:
        module_name, class_name = DRIVERS[name]
    except (KeyError, TypeError):
        raise ValidationError(
            f"unknown driver {name!r}; known drivers: {', '.join(sorted(DRIVERS))}",
            field="driver",
        ) from None
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**kwargs)
