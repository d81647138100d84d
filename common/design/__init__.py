"""Controller design on the seed's plant models: pole placement, root locus, margins.

Pure numpy/scipy (python-control is only used by the tests, as the reference).
Everything public is re-exported here: ``from common.design import design_controller``.
"""

from __future__ import annotations

from common.design.design import (
    DesignReport,
    DesignRequest,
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
from common.design.margins import Margins, margins
from common.design.placement import (
    FORMS,
    Placement,
    controller_params,
    place_poles,
    s_to_z,
    wn_zeta_to_z,
    z_to_s,
)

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
]
