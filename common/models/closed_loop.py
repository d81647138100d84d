"""Closed loop of a discrete plant with a controller on base position, and its fast simulation.

The loop is the appendix's ``feedback(Cz*Gz, 1, 1, 1)``: unity negative feedback of
the first plant output (base position y_b) around C(z) in series with G(z). The
input is the reference [m]; the outputs are the plant's (``base_m``, and
``tip_m`` for the flexible model) followed by the controller output ``u_v``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.models.linear import StateSpaceModel, plant_discrete
from common.models.modal import ModalAnalysis, modes
from common.models.params import PlantParams, params_from_plant
from common.schemas import ControllerFile, PlantFile

__all__ = [
    "ClosedLoopResponse",
    "check_same_rate",
    "closed_loop",
    "closed_loop_modes",
    "closed_loop_tfs",
    "simulate_closed_loop",
]


def check_same_rate(model: StateSpaceModel, controller: DiscreteTF) -> None:
    """Raise ValidationError unless ``model`` is discrete at the controller's rate [Hz]."""
    if not model.is_discrete:
        raise ValidationError("plant model must be discrete; discretize it first", field="plant")
    plant_rate = 1.0 / model.dt_s  # type: ignore[operator]
    if not math.isclose(plant_rate, controller.sample_rate_hz, rel_tol=1e-9):
        raise ValidationError(
            f"controller sample_rate_hz {controller.sample_rate_hz:g} does not match the "
            f"plant model's sample rate {plant_rate:g} Hz",
            field="sample_rate_hz",
        )


def closed_loop(plant_d: StateSpaceModel, controller: DiscreteTF) -> StateSpaceModel:
    """Closed loop r → [plant outputs..., u_v] with e = r − y_b and u = C(z) e.

    Parameters
    ----------
    plant_d : StateSpaceModel
        ZOH-discrete plant whose first output is base position [m].
    controller : DiscreteTF
        At the plant's sample rate.

    Returns
    -------
    StateSpaceModel
        Order = plant order + controller order (5 for Table 2 with the seed's PD);
        states [plant states..., controller states...]; input ``ref_m``.

    Raises
    ------
    ValidationError
        Sample rates differ, or the loop is algebraically singular (1 + D_c D_p = 0).
    """
    check_same_rate(plant_d, controller)
    A, B, C, D = plant_d.A, plant_d.B, plant_d.C, plant_d.D
    Ac, Bc, Cc, Dc = controller.as_ss()
    n, nc = A.shape[0], Ac.shape[0]
    cb = C[0:1, :]  # base-position row
    db = float(D[0, 0])
    dc = float(Dc[0, 0])
    g = 1.0 + dc * db
    if g == 0.0:
        raise ValidationError("closed loop is algebraically singular (1 + D_c D_p = 0)")
    # u = (Cc xc + Dc r − Dc cb x) / g
    u_x = -dc * cb / g
    u_xc = Cc / g
    u_r = dc / g
    # e = r − cb x − db u
    e_x = -cb - db * u_x
    e_xc = -db * u_xc
    e_r = 1.0 - db * u_r
    Acl = np.block([[A + B @ u_x, B @ u_xc], [Bc @ e_x, Ac + Bc @ e_xc]])
    Bcl = np.vstack([B * u_r, Bc * e_r])
    Ccl = np.vstack([np.hstack([C + D @ u_x, D @ u_xc]), np.hstack([u_x, u_xc])])
    Dcl = np.vstack([D * u_r, [[u_r]]])
    Acl = Acl.reshape(n + nc, n + nc)
    return StateSpaceModel(
        Acl,
        Bcl.reshape(n + nc, 1),
        Ccl,
        Dcl.reshape(-1, 1),
        plant_d.dt_s,
        states=plant_d.states + tuple(f"controller_{i}" for i in range(nc)),
        inputs=("ref_m",),
        outputs=(*plant_d.outputs, "u_v"),
    )


def closed_loop_modes(
    params: PlantParams | PlantFile, controller: DiscreteTF | ControllerFile
) -> ModalAnalysis:
    """Modes of the plant closed with ``controller`` at the controller's sample rate.

    The appendix's ``eig(d2c(feedback(Cz*Gz,1,1,1)))``: for Table 2 with eq. (2), two
    oscillatory modes (1.72 Hz ζ 0.205 and 2.60 Hz ζ 0.124) and a real pole near z = 0.
    """
    if isinstance(params, PlantFile):
        params = params_from_plant(params)
    if isinstance(controller, ControllerFile):
        controller = DiscreteTF.from_file(controller)
    return modes(closed_loop(plant_discrete(params, controller.sample_rate_hz), controller))


def closed_loop_tfs(
    model: StateSpaceModel, outputs: int | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One (num, den) pair per output of a single-input model (``lfilter`` coefficients).

    Same algebra as ``scipy.signal.ss2tf`` (num_i = det(zI − A + B C_i) + (D_i − 1)
    det(zI − A)) with the common denominator computed once.

    Parameters
    ----------
    model : StateSpaceModel
        Single input.
    outputs : int, optional
        Only the first ``outputs`` outputs (default all).
    """
    A, B = model.A, model.B
    if B.shape[1] != 1:
        raise ValidationError(f"model has {B.shape[1]} inputs; one is needed", field="model")
    count = model.C.shape[0] if outputs is None else outputs
    den = np.real(np.poly(A))
    out = []
    for i in range(count):
        ci = model.C[i : i + 1]
        di = float(model.D[i, 0])
        num = np.real(np.poly(A - B @ ci)) + (di - 1.0) * den
        out.append((num, den))
    return out


@dataclass(frozen=True, eq=False)
class ClosedLoopResponse:
    """Linear closed-loop response to a reference, one sample per tick.

    Attributes
    ----------
    t_s : numpy.ndarray
        Sample times [s], from 0.
    base_m, tip_m : numpy.ndarray
        Base and tip positions [m] (``tip_m`` equals ``base_m`` for the rigid
        mass–damper model, which has no tip).
    u_v : numpy.ndarray
        Controller output [V] (linear model: not saturated).
    """

    t_s: np.ndarray
    base_m: np.ndarray
    tip_m: np.ndarray
    u_v: np.ndarray


def simulate_closed_loop(
    params: PlantParams | PlantFile,
    controller: DiscreteTF | ControllerFile,
    ref_m: np.ndarray,
    sample_rate_hz: float | None = None,
) -> ClosedLoopResponse:
    """Linear closed-loop response to a sampled reference, from rest (MATLAB ``lsim``).

    Vectorised: the closed loop is turned into one transfer function per output
    and run through ``scipy.signal.lfilter``; a 3.5 s run at 1 kHz costs well
    under a millisecond plus the model build, so it can sit inside an optimiser.

    Parameters
    ----------
    params : FlexibleParams, MassDamperParams or PlantFile
    controller : DiscreteTF or ControllerFile
    ref_m : array_like
        Reference position [m], one sample per tick (e.g. ``Profile.sample``).
    sample_rate_hz : float, optional
        Loop rate [Hz]; default the controller's.

    Returns
    -------
    ClosedLoopResponse
    """
    if isinstance(params, PlantFile):
        params = params_from_plant(params)
    if isinstance(controller, ControllerFile):
        controller = DiscreteTF.from_file(controller)
    rate = controller.sample_rate_hz if sample_rate_hz is None else float(sample_rate_hz)
    ref = np.asarray(ref_m, dtype=float).ravel()
    cl = closed_loop(plant_discrete(params, rate), controller)
    n_plant_outputs = cl.C.shape[0] - 1
    from scipy.signal import lfilter  # here: the loop process never simulates (~1 s CPU)

    ys = [lfilter(num, den, ref) for num, den in closed_loop_tfs(cl, n_plant_outputs)]
    base = ys[0]
    tip = ys[1] if n_plant_outputs > 1 else base
    # u from the controller's own coefficients: better conditioned than its closed-loop TF
    u = lfilter(controller.num, controller.den, ref - base)
    return ClosedLoopResponse(np.arange(ref.size) / rate, base, tip, u)
