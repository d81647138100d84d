"""Pole placement of PD, lead and PID controllers on the ZOH-discretised plant.

The closed-loop poles are the roots of D_c(z) + N_c(z) G(z) = 0, where G is the
plant from voltage to base position and C = N_c/D_c. Every form below has free
coefficients that enter N_c and D_c *linearly*, so each requested pole z_d gives
linear equations in them: one real equation for a real pole, two (real and
imaginary part) for a complex pair, given by either member. With as many
equations as free coefficients the requested poles are placed exactly (a
square linear solve); the remaining closed-loop poles fall where they fall and
are reported. G(z_d) comes from the state space (see :mod:`common.design.loop`).

Forms (T = 1/sample_rate_hz):

``pd``
    C(z) = K (z − a)/z, the seed's eq. (2); unknowns K, K a. One pair.
``lead``
    C(z) = K (z − a)/(z − b); unknowns K, K a, b with a pair and a real pole, or
    K, K a with b fixed (``lead_pole_z``) and a pair only.
``pid``
    C(z) = (n₂ z² + n₁ z + n₀)/(z (z − 1)), i.e. :func:`common.controllers.pid`
    with τ = 0 (kp, ki, kd recovered); unknowns n₂, n₁, n₀: a pair and a real pole.
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from common.checks import positive
from common.controllers import DiscreteTF
from common.design.loop import plant_response
from common.errors import ValidationError
from common.models import StateSpaceModel

__all__ = [
    "FORMS",
    "Placement",
    "controller_params",
    "place_poles",
    "s_to_z",
    "wn_zeta_to_z",
    "z_to_s",
]


@dataclass(frozen=True)
class _Form:
    """How one controller form is placed.

    Attributes
    ----------
    conditions : int
        Real equations (pole conditions) with every coefficient free.
    what : str
        The poles it places, for the error message.
    fixed_pole : bool
        Whether a fixed compensator pole b (``lead_pole_z``) may replace one
        unknown, leaving ``conditions - 1`` equations (one pair).
    columns : callable
        ``(z, G(z), b) -> (cols, fixed)``: the coefficient of each unknown in
        D_c(z) + N_c(z) G(z), and its fixed part, at the requested poles ``z``;
        ``b`` is the fixed pole or ``None``.
    controller : callable
        ``(theta, b, sample_rate_hz) -> DiscreteTF`` from the solved unknowns.
    """

    conditions: int
    what: str
    fixed_pole: bool
    columns: Callable[[np.ndarray, np.ndarray, float | None], tuple[list, np.ndarray]]
    controller: Callable[[np.ndarray, float | None, float], DiscreteTF]


def _lead_columns(pts: np.ndarray, g: np.ndarray, b: float | None) -> tuple[list, np.ndarray]:
    if b is not None:
        return [pts * g, -g], pts - b
    return [pts * g, -g, np.ones_like(pts)], pts


def _lead_controller(theta: np.ndarray, b: float | None, rate: float) -> DiscreteTF:
    pole = b if b is not None else -theta[2]
    return DiscreteTF((theta[0], -theta[1]), (1.0, -pole), rate)


_FORMS: dict[str, _Form] = {
    # C = K (z − a)/z; unknowns K, K a
    "pd": _Form(
        conditions=2,
        what="one complex pair",
        fixed_pole=False,
        columns=lambda pts, g, _b: ([pts * g, -g], pts),
        controller=lambda theta, _b, rate: DiscreteTF((theta[0], -theta[1]), (1.0, 0.0), rate),
    ),
    # C = K (z − a)/(z − b); unknowns K, K a, b (or K, K a with b fixed)
    "lead": _Form(
        conditions=3,
        what="one complex pair (with lead_pole_z) or a pair and a real pole",
        fixed_pole=True,
        columns=_lead_columns,
        controller=_lead_controller,
    ),
    # N_c = n2 z² + n1 z + n0, D_c = z (z − 1)
    "pid": _Form(
        conditions=3,
        what="one complex pair and one real pole",
        fixed_pole=False,
        columns=lambda pts, g, _b: ([pts**2 * g, pts * g, g], pts * (pts - 1.0)),
        controller=lambda theta, _b, rate: DiscreteTF(tuple(theta), (1.0, -1.0, 0.0), rate),
    ),
}

#: Controller forms and how many real equations (pole conditions) each needs.
FORMS = {name: spec.conditions for name, spec in _FORMS.items()}

_POLE_TOL = 1e-6


def s_to_z(s: complex, sample_rate_hz: float) -> complex:
    """z = e^{sT} of an s-plane pole [1/s]."""
    return cmath.exp(complex(s) / float(sample_rate_hz))


def z_to_s(z: complex, sample_rate_hz: float) -> complex:
    """s = ln(z)/T [1/s] of a z-plane pole (principal branch)."""
    return cmath.log(complex(z)) * float(sample_rate_hz)


def wn_zeta_to_z(freq_hz: float, zeta: float, sample_rate_hz: float) -> complex:
    """Upper z-plane member of the pair with natural frequency ``freq_hz`` and damping ``zeta``.

    s = −ζ ω_n + j ω_n √(1 − ζ²) with ω_n = 2π f_n; z = e^{sT}. Needs 0 < ζ < 1.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency f_n [Hz], below the Nyquist frequency.
    zeta : float
        Damping ratio, 0 < ζ < 1.
    sample_rate_hz : float
        Loop rate [Hz].
    """
    f = positive("freq_hz", freq_hz)
    z = float(zeta)
    if not (math.isfinite(z) and 0 < z < 1):
        raise ValidationError(f"zeta {zeta} must be in (0, 1) for a complex pair", field="zeta")
    wn = 2 * math.pi * f
    wd = wn * math.sqrt(1 - z * z)
    if wd >= math.pi * sample_rate_hz:
        raise ValidationError(
            f"freq_hz {f:g} (damped {wd / (2 * math.pi):g} Hz) must be below the Nyquist "
            f"frequency {sample_rate_hz / 2:g} Hz",
            field="freq_hz",
        )
    return s_to_z(complex(-z * wn, wd), sample_rate_hz)


def _equations(poles_z: Sequence[complex]) -> list[complex]:
    """One entry per distinct pole: pairs once (upper member), reals once."""
    out: list[complex] = []
    for p in poles_z:
        p = complex(p)
        if not (math.isfinite(p.real) and math.isfinite(p.imag)):
            raise ValidationError(f"pole {p} must be finite", field="poles")
        q = complex(p.real, abs(p.imag)) if abs(p.imag) > 1e-12 else complex(p.real, 0.0)
        if any(abs(q - r) < 1e-12 for r in out):
            raise ValidationError(
                f"pole {p} is given twice (a pair needs only one member)", field="poles"
            )
        out.append(q)
    return out


def _count(poles: Sequence[complex]) -> int:
    return sum(2 if p.imag != 0.0 else 1 for p in poles)


@dataclass(frozen=True)
class Placement:
    """A controller whose closed loop has the requested poles.

    Attributes
    ----------
    controller : DiscreteTF
    form : str
        ``pd``, ``lead`` or ``pid``.
    requested_z : tuple of complex
        The requested poles (one member per pair), z-plane.
    closed_loop_z : tuple of complex
        All closed-loop poles, z-plane.
    """

    controller: DiscreteTF
    form: str
    requested_z: tuple[complex, ...]
    closed_loop_z: tuple[complex, ...]


def place_poles(
    plant_d: StateSpaceModel,
    poles_z: Sequence[complex],
    form: str = "pd",
    *,
    lead_pole_z: float | None = None,
) -> Placement:
    """Controller of ``form`` placing ``poles_z`` among the closed-loop poles.

    Parameters
    ----------
    plant_d : StateSpaceModel
        ZOH-discrete plant at the loop rate (first output: base position [m]).
    poles_z : sequence of complex
        Requested z-plane poles; a complex pair by one member. ``pd``: one pair;
        ``lead``: one pair (then ``lead_pole_z`` is required) or a pair and a
        real pole; ``pid``: a pair and a real pole.
    form : {"pd", "lead", "pid"}
    lead_pole_z : float, optional
        Fixed z-plane pole b of the lead (|b| < 1), when only a pair is given.

    Returns
    -------
    Placement

    Raises
    ------
    ValidationError
        Wrong number of poles for the form (``field="poles"``), a requested pole
        on a plant pole, or a singular placement problem.
    """
    if form not in FORMS:
        raise ValidationError(f"form {form!r} is not one of {', '.join(FORMS)}", field="form")
    if not plant_d.is_discrete:
        raise ValidationError("the plant model must be discrete", field="plant")
    rate = 1.0 / plant_d.dt_s  # type: ignore[operator]
    eqs = _equations(poles_z)
    n_eq = _count(eqs)
    spec = _FORMS[form]
    need = spec.conditions
    fixed_b = None
    if spec.fixed_pole and n_eq == need - 1:
        if lead_pole_z is None:
            raise ValidationError(
                "form 'lead' with one pole pair needs lead_pole_z (the compensator's pole)",
                field="lead_pole_z",
            )
        fixed_b = float(lead_pole_z)
        if not (math.isfinite(fixed_b) and abs(fixed_b) < 1):
            raise ValidationError(
                f"lead_pole_z {lead_pole_z} must be inside the unit circle", field="lead_pole_z"
            )
        need -= 1
    if n_eq != need:
        raise ValidationError(
            f"form {form!r} places {spec.what}; got {n_eq} real condition(s) from poles "
            f"{[complex(p) for p in poles_z]}",
            field="poles",
        )
    plant_poles = plant_d.poles()
    for p in eqs:
        if np.min(np.abs(plant_poles - p)) < 1e-12:
            raise ValidationError(f"requested pole {p} is a plant pole", field="poles")
    pts = np.array(eqs, dtype=complex)
    g = plant_response(plant_d, pts)
    # rows: coefficient of each unknown in D_c(z) + N_c(z) G(z); rhs: −(fixed part)
    cols, fixed = spec.columns(pts, g, fixed_b)
    rows, rhs = [], []
    for i, p in enumerate(pts):
        coef = [c[i] for c in cols]
        rows.append([c.real for c in coef])
        rhs.append(-fixed[i].real)
        if p.imag != 0.0:
            rows.append([c.imag for c in coef])
            rhs.append(-fixed[i].imag)
    mat = np.array(rows)
    if np.linalg.cond(mat) > 1e14:
        raise ValidationError(
            f"the poles {list(eqs)} cannot be placed with form {form!r} (singular problem)",
            field="poles",
        )
    theta = np.linalg.solve(mat, np.array(rhs))
    ctrl = spec.controller(theta, fixed_b, rate)
    from common.models import closed_loop

    cl_poles = closed_loop(plant_d, ctrl).poles()
    for p in eqs:
        err = float(np.min(np.abs(cl_poles - p)))
        if err > _POLE_TOL * max(1.0, abs(p)):
            raise ValidationError(
                f"placement missed pole {p} by {err:.3g} (ill-conditioned request)", field="poles"
            )
    return Placement(ctrl, form, tuple(eqs), tuple(complex(p) for p in cl_poles))


def controller_params(controller: DiscreteTF, form: str) -> dict[str, float]:
    """The designed coefficients in engineering terms.

    ``pd``: ``gain_v_m`` K, ``zero`` a, ``kp_v_m`` = K(1 − a), ``kd_v_s_m`` = K a T
    (:func:`common.controllers.pd`). ``lead``: K, a, ``pole`` b, ``dc_gain_v_m``.
    ``pid``: ``kp_v_m``, ``ki_v_m_s``, ``kd_v_s_m`` of :func:`common.controllers.pid`
    with τ = 0.
    """
    t = controller.dt_s
    num = controller.num
    if form in ("pd", "lead"):
        k = num[-2]
        a = -num[-1] / k if k else math.nan
        b = -controller.den[1]
        out = {"gain_v_m": k, "zero": a}
        if form == "pd":
            out.update({"kp_v_m": k * (1 - a), "kd_v_s_m": k * a * t})
        else:
            out.update({"pole": b, "dc_gain_v_m": controller.dc_gain()})
        return {key: float(v) for key, v in out.items()}
    n2, n1, n0 = num[-3], num[-2], num[-1]
    return {
        "kp_v_m": float(-n1 - 2 * n0),
        "ki_v_m_s": float((n2 + n1 + n0) / t),
        "kd_v_s_m": float(n0 * t),
    }
