"""The discrete loop L(z) = C(z) G(z) of a controller on base position: evaluation and zeros.

G(z) is the ZOH-discretised plant from amplifier voltage u [V] to base position
y_b [m] (its first output), C(z) the controller. Frequency responses are
evaluated from the state space, G(z) = C (zI − A)⁻¹ B, not from expanded
polynomials: at 1 kHz the plant's poles sit within 10⁻³ of z = 1, where an
expanded polynomial loses most of its digits.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import eigvals

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.models import StateSpaceModel
from common.models.closed_loop import check_same_rate

__all__ = ["base_channel", "controller_response", "loop_response", "plant_response", "plant_zeros"]


def base_channel(plant_d: StateSpaceModel) -> StateSpaceModel:
    """The single-output model u [V] → base position [m] of a discrete plant.

    Parameters
    ----------
    plant_d : StateSpaceModel
        Discrete, single input; its first output is base position.

    Raises
    ------
    ValidationError
        The model is continuous or has more than one input.
    """
    if not plant_d.is_discrete:
        raise ValidationError(
            "the plant model must be discrete; discretize it first", field="plant"
        )
    if plant_d.B.shape[1] != 1:
        raise ValidationError(
            f"plant has {plant_d.B.shape[1]} inputs; one is needed", field="plant"
        )
    return StateSpaceModel(
        plant_d.A,
        plant_d.B,
        plant_d.C[0:1, :],
        plant_d.D[0:1, :],
        plant_d.dt_s,
        states=plant_d.states,
        inputs=plant_d.inputs,
        outputs=plant_d.outputs[:1],
    )


def plant_response(plant_d: StateSpaceModel, z: np.ndarray) -> np.ndarray:
    """G(z) of the base channel at the complex points ``z`` [m/V].

    Parameters
    ----------
    plant_d : StateSpaceModel
        Discrete plant (first output: base position).
    z : array_like of complex
        Evaluation points; none may be a pole of the plant.
    """
    g = base_channel(plant_d)
    pts = np.atleast_1d(np.asarray(z, dtype=complex))
    n = g.order
    eye = np.eye(n)
    # batched solve of (zI − A) x = B, one system per point
    mats = pts[:, None, None] * eye[None, :, :] - g.A[None, :, :]
    rhs = np.broadcast_to(g.B.astype(complex), (pts.size, n, 1))
    x = np.linalg.solve(mats, rhs)[:, :, 0]
    return x @ g.C[0].astype(complex) + complex(g.D[0, 0])


def controller_response(controller: DiscreteTF, z: np.ndarray) -> np.ndarray:
    """C(z) at the complex points ``z`` [V/m].

    Horner on the given coefficients: they are the controller (a file's ``num`` and
    ``den``), so this is exact up to rounding, unlike a product over computed roots.
    """
    pts = np.atleast_1d(np.asarray(z, dtype=complex))
    return np.polyval(np.array(controller.num), pts) / np.polyval(np.array(controller.den), pts)


def loop_response(plant_d: StateSpaceModel, controller: DiscreteTF, freq_rad_s: np.ndarray):
    """L(e^{jωT}) = C G on the unit circle at angular frequencies ``freq_rad_s`` [rad/s].

    Returns
    -------
    numpy.ndarray of complex
        Loop gain [dimensionless: V/m · m/V].
    """
    check_same_rate(plant_d, controller)
    w = np.atleast_1d(np.asarray(freq_rad_s, dtype=float))
    z = np.exp(1j * w * plant_d.dt_s)
    return controller_response(controller, z) * plant_response(plant_d, z)


def plant_zeros(plant_d: StateSpaceModel) -> np.ndarray:
    """Finite invariant zeros of the base channel (z-plane), from the Rosenbrock pencil.

    For Table 1's mass–damper at 1 kHz this is the ZOH sampling zero near z = −1;
    the flexible model adds the pair of the tip resonating on a held base.
    """
    g = base_channel(plant_d)
    n = g.order
    top = np.hstack([g.A, g.B])
    bottom = np.hstack([g.C, g.D])
    pencil_a = np.vstack([top, bottom])
    pencil_b = np.zeros_like(pencil_a)
    pencil_b[:n, :n] = np.eye(n)
    vals = eigvals(pencil_a, pencil_b)
    finite = vals[np.isfinite(vals)]
    return np.sort_complex(finite[np.abs(finite) < 1e8].astype(complex))
