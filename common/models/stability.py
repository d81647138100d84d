"""Closed-loop stability check of a controller file against a plant file."""

from __future__ import annotations

import math

import numpy as np

from common.controllers import DiscreteTF
from common.errors import UnstableError, ValidationError
from common.models.closed_loop import closed_loop
from common.models.linear import plant_discrete
from common.models.params import params_from_plant
from common.schemas import ControllerFile, PlantFile

__all__ = ["check_stability", "format_poles"]


def format_poles(poles: np.ndarray) -> str:
    """``"0.998+0.016j (|z| 0.998), ..."``: poles for a message."""
    parts = []
    for p in np.asarray(poles, dtype=complex):
        parts.append(f"{p.real:.6g}{p.imag:+.6g}j (|z| {abs(p):.6g})")
    return ", ".join(parts)


def check_stability(
    controller: ControllerFile,
    plant: PlantFile,
    sample_rate_hz: float | None = None,
) -> np.ndarray:
    """Closed-loop z-plane poles of ``controller`` with ``plant``'s linear model.

    Parameters
    ----------
    controller : ControllerFile
    plant : PlantFile
    sample_rate_hz : float, optional
        The loop rate the controller will run at [Hz]; must equal the
        controller's ``sample_rate_hz`` when given.

    Returns
    -------
    numpy.ndarray of complex
        All closed-loop poles, every one with |z| < 1.

    Raises
    ------
    UnstableError
        Some pole has |z| >= 1; the message and ``err.poles`` list them.
    ValidationError
        The sample rates do not fit, or a file's content cannot form a loop.
    """
    rate = controller.sample_rate_hz
    if sample_rate_hz is not None and not math.isclose(float(sample_rate_hz), rate, rel_tol=1e-9):
        raise ValidationError(
            f"controller {controller.name!r} has sample_rate_hz {rate:g}, but the loop runs "
            f"at {float(sample_rate_hz):g} Hz",
            field="sample_rate_hz",
        )
    tf = DiscreteTF.from_file(controller)
    cl = closed_loop(plant_discrete(params_from_plant(plant), rate), tf)
    poles = cl.poles()
    bad = poles[np.abs(poles) >= 1.0]
    if bad.size:
        raise UnstableError(
            f"controller {controller.name!r} with plant {plant.name!r} at {rate:g} Hz is "
            f"unstable: {bad.size} closed-loop pole(s) with |z| >= 1: {format_poles(bad)}; "
            f"all poles: {format_poles(poles)}",
            poles=poles.tolist(),
            field="num",
        )
    return poles
