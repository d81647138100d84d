"""Controller design as the seed did it, from a request to a deployable controller file.

:func:`design_controller` takes a :class:`DesignRequest` (the dominant closed-loop
pair as ``freq_hz`` + ``zeta`` or as explicit ``poles``) and a plant file, places
the poles (:mod:`common.design.placement`) on the ZOH-discretised plant, checks
the closed loop is stable, and reports its poles and modes, the loop's margins
(:mod:`common.design.stability_margins`) and the peak voltage of a move simulated on the
linear closed loop, against the amplifier's saturation. The CLI
(``lsctl design controller``) and the REST API (``POST /controllers/design``)
both call it; :meth:`DesignReport.summary` is their JSON.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.controllers import DiscreteTF
from common.design.placement import (
    Placement,
    controller_params,
    place_poles,
    s_to_z,
    wn_zeta_to_z,
    z_to_s,
)
from common.design.request import DesignRequest, PoleSpec
from common.design.stability_margins import Margins, margins
from common.errors import UnstableError, ValidationError
from common.models import (
    ModalAnalysis,
    PlantParams,
    modes_from_poles,
    params_from_plant,
    plant_discrete,
    simulate_closed_loop,
)
from common.models.stability import format_poles
from common.profiles import make_profile
from common.schemas import ControllerFile, LimitsFile, MoveRequest, PlantFile

__all__ = [
    "DesignReport",
    "DesignRequest",
    "MovePrediction",
    "design_controller",
    "parse_pole",
    "predict_move",
]

#: A real closed-loop pole this many times faster than the pair's ζω_n (PID default).
PID_REAL_POLE_RATIO = 5.0
#: The lead's own pole this many times above the pair's f_n (lead default).
LEAD_POLE_RATIO = 10.0
#: Time the move's end position is held in the peak-voltage simulation [s].
SETTLE_S = 2.0


def parse_pole(spec: PoleSpec, field: str = "poles") -> complex:
    """A pole from ``"a+bj"``, a number or ``[re, im]``.

    Raises
    ------
    ValidationError
        Not a finite complex number (``field`` names where it was).
    """
    try:
        if isinstance(spec, str):
            value = complex(spec.strip().replace(" ", "").replace("i", "j"))
        elif isinstance(spec, tuple | list):
            re, im = spec
            value = complex(float(re), float(im))
        else:
            value = complex(float(spec))
    except (TypeError, ValueError):
        raise ValidationError(
            f"{field}: {spec!r} is not a complex number (write e.g. 0.9945+0.0172j)",
            field=field,
        ) from None
    if not (math.isfinite(value.real) and math.isfinite(value.imag)):
        raise ValidationError(f"{field}: {spec!r} must be finite", field=field)
    return value


@dataclass(frozen=True, eq=False)
class MovePrediction:
    """A move simulated on the linear closed loop (no saturation, no friction).

    Attributes
    ----------
    t_s, ref_m, base_m, tip_m, u_v : numpy.ndarray
        Time [s], reference, base and tip position [m], controller output [V].
    peak_u_v : float
        max |u| [V]; above the output limit the amplifier would saturate.
    peak_u_time_s : float
        When it occurs [s].
    """

    t_s: np.ndarray
    ref_m: np.ndarray
    base_m: np.ndarray
    tip_m: np.ndarray
    u_v: np.ndarray
    peak_u_v: float
    peak_u_time_s: float


def predict_move(
    params: PlantParams,
    controller: DiscreteTF,
    distance_m: float = 1.0,
    velocity_m_s: float = 1.0,
    profile: str = "ramp",
    settle_s: float = SETTLE_S,
) -> MovePrediction:
    """Simulate a move of ``distance_m`` [m] at ``velocity_m_s`` [m/s] from rest at 0.

    The profile is :func:`common.profiles.make_profile` of the move (checked against
    the default limits), then held for ``settle_s`` [s].
    """
    request = MoveRequest(position_m=distance_m, profile=profile, velocity_m_s=velocity_m_s)
    prof = make_profile(
        request, 0.0, LimitsFile(name="design", travel_min_m=-1e3, travel_max_m=1e3)
    )
    rate = controller.sample_rate_hz
    ref = prof.sample(rate)
    ref = np.concatenate([ref, np.full(round(settle_s * rate), prof.final_m)])
    resp = simulate_closed_loop(params, controller, ref)
    k = int(np.argmax(np.abs(resp.u_v)))
    return MovePrediction(
        resp.t_s,
        ref,
        resp.base_m,
        resp.tip_m,
        resp.u_v,
        float(abs(resp.u_v[k])),
        float(resp.t_s[k]),
    )


def _pairs(poles) -> list[list[float]]:
    return [[float(complex(p).real), float(complex(p).imag)] for p in poles]


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True, eq=False)
class DesignReport:
    """Everything a design produced.

    Attributes
    ----------
    request : DesignRequest
    plant : PlantFile
    params : FlexibleParams or MassDamperParams
    placement : Placement
        The controller and all closed-loop poles.
    controller_file : ControllerFile
        Ready for ``lsctl deploy``.
    analysis : ModalAnalysis
        Modes of the closed loop.
    dominant_z : complex
        The placed pair (upper member) or, for explicit poles, the first pair.
    margins : Margins
    move : MovePrediction
    """

    request: DesignRequest
    plant: PlantFile
    params: PlantParams
    placement: Placement
    controller_file: ControllerFile
    analysis: ModalAnalysis
    dominant_z: complex
    margins: Margins
    move: MovePrediction

    @property
    def controller(self) -> DiscreteTF:
        """The designed transfer function."""
        return self.placement.controller

    def summary(self) -> dict:
        """The JSON summary (CLI ``--json`` and the API): SI units in the key names."""
        req = self.request
        rate = req.sample_rate_hz
        dom = modes_from_poles(np.array([self.dominant_z]), 1.0 / rate).modes
        cl = np.array(self.placement.closed_loop_z)
        limit = self.controller_file.output_limit_v
        requested = {
            "poles_z": _pairs(self.placement.requested_z),
            "poles_s": _pairs(z_to_s(p, rate) for p in self.placement.requested_z),
        }
        if req.freq_hz is not None:
            requested.update({"freq_hz": req.freq_hz, "zeta": req.zeta})
        out = {
            "form": req.form,
            "sample_rate_hz": rate,
            "plant": {
                "name": self.plant.name,
                "model": self.plant.model,
                "params": self.params.as_dict(),
            },
            "requested": requested,
            "controller": {
                "name": self.controller_file.name,
                "num": list(self.controller_file.num),
                "den": list(self.controller_file.den),
                "params": controller_params(self.controller, req.form),
                "output_limit_v": limit,
            },
            "closed_loop": {
                "poles_z": _pairs(cl),
                "max_pole_radius": float(np.max(np.abs(cl))),
                "stable": bool(np.all(np.abs(cl) < 1.0)),
                "modes": [m.as_dict() for m in self.analysis.modes],
                "real_poles_s": [_num(x) for x in self.analysis.real_poles_s],
                "dominant": dom[0].as_dict() if dom else None,
            },
            "margins": self.margins.as_dict(),
            "move": {
                "profile": req.profile,
                "distance_m": req.move_m,
                "velocity_m_s": req.velocity_m_s,
                "peak_u_v": self.move.peak_u_v,
                "peak_u_time_s": self.move.peak_u_time_s,
                "output_limit_v": limit,
                "saturates": bool(self.move.peak_u_v > limit),
                "peak_error_m": float(np.max(np.abs(self.move.ref_m - self.move.base_m))),
                "peak_tip_deflection_m": float(np.max(np.abs(self.move.tip_m - self.move.base_m))),
            },
        }
        return out


def _requested_poles(req: DesignRequest) -> tuple[list[complex], float | None, complex]:
    """z-plane poles to place, the lead's fixed pole (or None), and the dominant pair."""
    rate = req.sample_rate_hz
    if req.poles is not None:
        poles = [parse_pole(p, f"poles.{i}") for i, p in enumerate(req.poles)]
        if req.plane == "s":
            poles = [s_to_z(p, rate) for p in poles]
        pairs = [p for p in poles if abs(p.imag) > 1e-12]
        if not pairs:
            raise ValidationError("poles: at least one complex pair is needed", field="poles")
        dominant = complex(pairs[0].real, abs(pairs[0].imag))
        extra: list[complex] = []
        fn_hz = abs(z_to_s(dominant, rate)) / (2 * math.pi)
        zeta = -z_to_s(dominant, rate).real / abs(z_to_s(dominant, rate))
    else:
        assert req.freq_hz is not None and req.zeta is not None
        dominant = wn_zeta_to_z(req.freq_hz, req.zeta, rate)
        poles = [dominant]
        extra = []
        fn_hz, zeta = req.freq_hz, req.zeta
    lead_b = None
    n_cond = sum(2 if abs(p.imag) > 1e-12 else 1 for p in poles)
    if req.form == "lead" and n_cond == 2:
        pole_hz = req.lead_pole_hz if req.lead_pole_hz is not None else LEAD_POLE_RATIO * fn_hz
        lead_b = math.exp(-2 * math.pi * pole_hz / rate)
    if req.form == "pid" and n_cond == 2:
        hz = (
            req.real_pole_hz
            if req.real_pole_hz is not None
            else PID_REAL_POLE_RATIO * max(zeta, 0.0) * fn_hz
        )
        extra.append(complex(math.exp(-2 * math.pi * hz / rate), 0.0))
    return poles + extra, lead_b, dominant


def design_controller(req: DesignRequest, plant: PlantFile) -> DesignReport:
    """Design the controller ``req`` asks for on ``plant``'s linear model.

    Parameters
    ----------
    req : DesignRequest
    plant : PlantFile
        ``mass-damper`` (Table 1) or ``flexible-two-mass`` (Table 2).

    Returns
    -------
    DesignReport

    Raises
    ------
    ValidationError
        The request does not fit the form (naming ``poles``, ``freq_hz``, ...).
    UnstableError
        The requested poles are placed but another closed-loop pole has |z| >= 1.
    """
    params = params_from_plant(plant)
    rate = req.sample_rate_hz
    plant_d = plant_discrete(params, rate)
    poles, lead_b, dominant = _requested_poles(req)
    placement = place_poles(plant_d, poles, req.form, lead_pole_z=lead_b)
    cl = np.array(placement.closed_loop_z)
    if np.any(np.abs(cl) >= 1.0):
        raise UnstableError(
            f"the {req.form} controller placing {format_poles(np.array(placement.requested_z))} "
            f"leaves the closed loop unstable: {format_poles(cl[np.abs(cl) >= 1.0])}",
            poles=cl.tolist(),
            field="poles",
        )
    ctrl = placement.controller
    name = req.name or f"{req.form}-{plant.name}"[:63]
    if req.freq_hz is not None:
        described = f"f_n {req.freq_hz:g} Hz, zeta {req.zeta:g}"
    else:
        described = f"{req.plane}-plane poles {', '.join(str(p) for p in req.poles or [])}"
    doc = ctrl.to_file(
        name,
        output_limit_v=req.output_limit_v,
        description=f"lsctl design: {req.form} on plant {plant.name}, {described}",
    )
    move = predict_move(params, ctrl, req.move_m, req.velocity_m_s, req.profile)
    return DesignReport(
        req,
        plant,
        params,
        placement,
        doc,
        modes_from_poles(cl, 1.0 / rate),
        dominant,
        margins(plant_d, ctrl),
        move,
    )
