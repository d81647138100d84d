"""``lsctl tune --controller design``: a feedback controller chosen for the verification moves.

The step test gives the stage's rigid-body model (eq. (1): M, b, K_m). A PD (or
lead) is placed on it with :func:`common.design.design_controller` for a
closed-loop pair of damping ratio ``zeta`` at each frequency of a grid; each
candidate's verification moves (every tip load, the requested distance,
velocity and profile) are predicted on that model with
:mod:`pipelines.move_feasibility`. The choice is the candidate whose moves stay
inside the limits with the margins and whose rigid-body mode is the highest,
up to ``max_freq_hz``: the stiffer the loop, the closer the base follows the
(shaped) reference and the less the rigid-body mode is excited. When none is
feasible at the requested velocity, the one with the lowest predicted peak
speed is taken and the moves are slowed by tune's feasibility check.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import UnstableError, ValidationError
from pipelines.move_feasibility import (
    LoopController,
    MoveLimits,
    MoveMargins,
    MovePeaks,
    StageModel,
    check_peaks,
    move_reference,
    predict_move,
)

__all__ = ["DESIGN_FORMS", "ControllerChoice", "design_for_moves"]

DESIGN_FORMS = ("pd", "lead")
#: Closed-loop frequencies tried [Hz].
FREQ_GRID_HZ = tuple(float(f) for f in np.round(np.arange(0.6, 4.01, 0.2), 2))


@dataclass(frozen=True)
class ControllerChoice:
    """The chosen controller and what was predicted for it.

    Attributes
    ----------
    controller : dict
        The controller document (deployable).
    summary : dict
        :meth:`common.design.DesignReport.summary` (poles, margins, peak voltage).
    freq_hz, zeta : float
        The placed pair [Hz], [-].
    predicted : list of MovePeaks
        The verification moves' peaks per load on the step test's model.
    feasible : bool
        Whether they are inside the limits with the margins at the requested velocity.
    why : str
    """

    controller: dict[str, Any]
    summary: dict[str, Any]
    freq_hz: float
    zeta: float
    predicted: list[MovePeaks]
    feasible: bool
    why: str

    def as_dict(self) -> dict[str, Any]:
        """JSON for tune's report."""
        return {
            "name": self.controller["name"],
            "form": self.summary.get("form"),
            "freq_hz": self.freq_hz,
            "zeta": self.zeta,
            "num": self.controller["num"],
            "den": self.controller["den"],
            "closed_loop": self.summary.get("closed_loop"),
            "margins": self.summary.get("margins"),
            "predicted": [p.as_dict() for p in self.predicted],
            "peak_command_v": max(p.peak_command_v for p in self.predicted),
            "peak_speed_m_s": max(p.peak_speed_m_s for p in self.predicted),
            "feasible": self.feasible,
            "why": self.why,
        }


def design_for_moves(
    mass_damper: dict[str, float],
    step_tip_mass_kg: float,
    loads_kg: Sequence[float],
    *,
    distance_m: float,
    velocity_m_s: float,
    profile: str,
    limits: MoveLimits,
    margins: MoveMargins | None = None,
    form: str = "pd",
    zeta: float = 0.7,
    max_freq_hz: float = 4.0,
    sample_rate_hz: float = 1000.0,
    output_limit_v: float = 10.0,
    name: str = "tuned-pd",
) -> ControllerChoice:
    """Choose a controller for the verification moves on the step test's model.

    Parameters
    ----------
    mass_damper : dict
        The step test's ``m`` [kg], ``b`` [N·s/m], ``k_m`` [N/V].
    step_tip_mass_kg : float
        The tip mass during the step test [kg] (included in ``m``).
    loads_kg : sequence of float
        Verification tip masses [kg].
    distance_m, velocity_m_s, profile
        The verification move.
    limits, margins
        What the predicted moves must stay inside.
    form : {"pd", "lead"}
    zeta : float
        Damping ratio of the placed pair.
    max_freq_hz : float
        Highest closed-loop frequency tried [Hz].

    Raises
    ------
    ValidationError
        ``form`` unknown, or no candidate could be placed.
    """
    from common.design import DesignRequest, design_controller
    from common.schemas import PlantFile

    if form not in DESIGN_FORMS:
        raise ValidationError(
            f"form {form!r} is not one of {', '.join(DESIGN_FORMS)}", field="form"
        )
    margins = MoveMargins() if margins is None else margins
    plant = PlantFile(
        name="step-test",
        model="mass-damper",
        params={k: float(mass_damper[k]) for k in ("m", "b", "k_m")},
    )
    model = StageModel.from_mass_damper(mass_damper, step_tip_mass_kg)
    ref = move_reference(
        0.0, distance_m, profile=profile, velocity_m_s=velocity_m_s, sample_rate_hz=sample_rate_hz
    )
    tried: list[tuple[float, Any, list[MovePeaks], bool]] = []
    for f_hz in FREQ_GRID_HZ:
        if f_hz > max_freq_hz:
            break
        req = DesignRequest(
            form=form,
            freq_hz=f_hz,
            zeta=zeta,
            sample_rate_hz=sample_rate_hz,
            move_m=distance_m,
            velocity_m_s=velocity_m_s,
            profile=profile,
            output_limit_v=output_limit_v,
            name=name,
        )
        try:
            report = design_controller(req, plant)
        except (UnstableError, ValidationError):
            continue
        doc = report.controller_file.model_dump(mode="json", exclude_none=True)
        ctrl = LoopController.from_document(doc)
        peaks = [predict_move([model], m, ctrl, ref)[0] for m in loads_kg]
        tried.append((f_hz, report, peaks, not check_peaks(peaks, limits, margins)))
    if not tried:
        raise ValidationError(
            f"no {form} could be placed on the step test's model {plant.params}", field="form"
        )
    feasible = [t for t in tried if t[3]]
    if feasible:
        f_hz, report, peaks, ok = feasible[-1]
        why = (
            f"{form} placing f_n {f_hz:g} Hz, zeta {zeta:g} on the step test's model: the "
            f"stiffest of {len(tried)} candidates up to {max_freq_hz:g} Hz whose verification "
            f"moves at {velocity_m_s:g} m/s are predicted inside the limits at every load"
        )
    else:
        f_hz, report, peaks, ok = min(tried, key=lambda t: max(p.peak_speed_m_s for p in t[2]))
        why = (
            f"{form} placing f_n {f_hz:g} Hz, zeta {zeta:g}: no candidate keeps the moves at "
            f"{velocity_m_s:g} m/s inside the limits; this one has the lowest predicted peak "
            "speed (the moves are slowed to a feasible velocity)"
        )
    doc = report.controller_file.model_dump(mode="json", exclude_none=True)
    return ControllerChoice(doc, report.summary(), f_hz, zeta, peaks, ok, why)
