"""Controller design on the seed's plant models: pole placement, root locus, margins.

Pure numpy/scipy (python-control is only used by the tests, as the reference).
Everything public is re-exported here: ``from common.design import design_controller``.
The re-exports are loaded on first use (PEP 562 ``__getattr__``): the host declares
the design route with :mod:`common.design.request` alone and pays for scipy only at
the first design.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

#: Each public name and the submodule that defines it.
_HOME = {
    "DesignReport": "design",
    "MovePrediction": "design",
    "design_controller": "design",
    "parse_pole": "design",
    "predict_move": "design",
    "DesignRequest": "request",
    "RootLocus": "locus",
    "default_gains": "locus",
    "root_locus": "locus",
    "base_channel": "loop",
    "controller_response": "loop",
    "loop_response": "loop",
    "plant_response": "loop",
    "plant_zeros": "loop",
    "Margins": "stability_margins",
    "margins": "stability_margins",
    "FORMS": "placement",
    "Placement": "placement",
    "controller_params": "placement",
    "place_poles": "placement",
    "s_to_z": "placement",
    "wn_zeta_to_z": "placement",
    "z_to_s": "placement",
}

__all__ = [
    "FORMS",
    "DesignReport",
    "DesignRequest",
    "Margins",
    "MovePrediction",
    "Placement",
    "RootLocus",
    "base_channel",
    "controller_params",
    "controller_response",
    "default_gains",
    "design_controller",
    "loop_response",
    "margins",
    "parse_pole",
    "place_poles",
    "plant_response",
    "plant_zeros",
    "predict_move",
    "root_locus",
    "s_to_z",
    "wn_zeta_to_z",
    "z_to_s",
]  # the keys of _HOME (tests/common/test_control_design.py checks)

if TYPE_CHECKING:
    from common.design.design import (
        DesignReport,
        MovePrediction,
        design_controller,
        parse_pole,
        predict_move,
    )
    from common.design.locus import RootLocus, default_gains, root_locus
    from common.design.loop import (
        base_channel,
        controller_response,
        loop_response,
        plant_response,
        plant_zeros,
    )
    from common.design.placement import (
        FORMS,
        Placement,
        controller_params,
        place_poles,
        s_to_z,
        wn_zeta_to_z,
        z_to_s,
    )
    from common.design.request import DesignRequest
    from common.design.stability_margins import Margins, margins


def __getattr__(name: str):
    """Import the submodule that defines ``name`` on first use (PEP 562)."""
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOME))
