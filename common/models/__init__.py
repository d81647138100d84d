"""Linear plant models of the seed (eqs. 1 and 3), closed loops, modes, stability, stepper.

Everything public is re-exported here: ``from common.models import FlexibleParams, ...``.
"""

from __future__ import annotations

from common.models.closed_loop import (
    ClosedLoopResponse,
    closed_loop,
    closed_loop_modes,
    closed_loop_tfs,
    simulate_closed_loop,
)
from common.models.convert import from_control, to_control_ss, to_control_tf
from common.models.linear import StateSpaceModel, continuous_ss, discretize, plant_discrete
from common.models.modal import ModalAnalysis, Mode, modes, modes_from_poles, s_plane_poles
from common.models.params import FlexibleParams, MassDamperParams, PlantParams, params_from_plant
from common.models.stability import check_stability, format_poles
from common.models.stepper import PlantStepper

__all__ = [
    "ClosedLoopResponse",
    "FlexibleParams",
    "MassDamperParams",
    "ModalAnalysis",
    "Mode",
    "PlantParams",
    "PlantStepper",
    "StateSpaceModel",
    "check_stability",
    "closed_loop",
    "closed_loop_modes",
    "closed_loop_tfs",
    "continuous_ss",
    "discretize",
    "format_poles",
    "from_control",
    "modes",
    "modes_from_poles",
    "params_from_plant",
    "plant_discrete",
    "s_plane_poles",
    "simulate_closed_loop",
    "to_control_ss",
    "to_control_tf",
]
