"""Will a move trip? Its peaks predicted on a model of the stage, checked against the limits.

Before ``lsctl tune`` starts a move it predicts, on the models it has of the
stage, the move's peak base speed, peak following error, peak command (and how
long the amplifier saturates) and travel, and checks them with a margin against
the limits the target enforces (:class:`MoveLimits`). A move that fails is not
started: it is replaced by the fastest feasible one of the same distance and
profile (:func:`fastest_feasible_velocity`) or refused.

The simulation (:func:`simulate`) is the target's loop on a linear plant: read
the base position, u[k] = C(z)(r[k] − y[k]) clamped at the controller's
``output_limit_v`` (anti-windup as the target's ``ControllerStepper``), apply u
for one period (exact zero-order hold), with the amplifier's back-EMF line when
its no-load speed is known. The plant is either the step test's rigid
mass–damper (eq. (1): the base and the tip as one mass) or a flexible two-mass
model (eq. (3)). Unmodelled, and covered by the margins: track friction
(Coulomb, quadratic viscous; both only slow the base), the support mode, the
encoder's quantisation.

Pure functions; numba compiles the per-tick loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numba import njit
from scipy.linalg import expm

from common.checks import positive
from common.errors import ValidationError
from common.profiles import make_profile
from common.schemas import LimitsFile, MoveRequest, ShaperFile

__all__ = [
    "LoopController",
    "MoveLimits",
    "MoveMargins",
    "MovePeaks",
    "StageModel",
    "Violation",
    "check_peaks",
    "fastest_feasible_velocity",
    "move_reference",
    "predict_move",
    "predict_open_loop_step",
    "predict_pluck",
    "simulate",
]

#: Default recording after the reference arrived, for the prediction [s].
SETTLE_S = 1.5


@dataclass(frozen=True)
class StageModel:
    """A linear model of the stage for prediction.

    Parameters
    ----------
    base_kg : float
        Base mass [kg] (the rigid model: the moving mass less the tip).
    b_n_s_m : float
        Base–track viscous damping [N·s/m].
    k_m_n_v : float
        Amplifier/motor gain [N/V].
    k_t_n_m : float or None
        Spring rate base–tip [N/m]; None: rigid (tip and base one mass, eq. (1)).
    b_t_n_s_m : float
        Spring damping [N·s/m].
    no_load_speed_m_s : float or None
        The amplifier's back-EMF line (None: an ideal force source, which
        over-predicts speed and under-predicts following error at speed).
    source : str
        Where the model came from (for the report).
    """

    base_kg: float
    b_n_s_m: float
    k_m_n_v: float
    k_t_n_m: float | None = None
    b_t_n_s_m: float = 0.0
    no_load_speed_m_s: float | None = None
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("base_kg", "k_m_n_v"):
            positive(name, getattr(self, name))
        if not (math.isfinite(self.b_n_s_m) and self.b_n_s_m >= 0):
            raise ValidationError(f"b_n_s_m {self.b_n_s_m} must be >= 0", field="b_n_s_m")

    @property
    def rigid(self) -> bool:
        """Whether the tip moves with the base (no spring)."""
        return self.k_t_n_m is None

    @classmethod
    def from_mass_damper(
        cls, params: dict[str, float], tip_mass_kg: float, source: str = "the step test"
    ) -> StageModel:
        """The step test's ``{m, b, k_m}`` (measured with ``tip_mass_kg`` [kg] on the tip)."""
        base = float(params["m"]) - float(tip_mass_kg)
        if base <= 0:
            raise ValidationError(
                f"the mass-damper's m {params['m']:g} kg is not above the tip's {tip_mass_kg:g} kg",
                field="m",
            )
        return cls(base, float(params["b"]), float(params["k_m"]), source=source)

    @classmethod
    def from_flexible(cls, params: dict[str, float], source: str = "") -> StageModel:
        """A flexible model's ``{m_b, b_b, b_t, k_t, k_m}`` (eq. (3); ``m_t`` is per move)."""
        return cls(
            float(params["m_b"]),
            float(params["b_b"]),
            float(params["k_m"]),
            float(params["k_t"]),
            float(params.get("b_t", 0.0)),
            source=source,
        )

    def with_spring(self, k_t_n_m: float, b_t_n_s_m: float, source: str = "") -> StageModel:
        """The same base with a spring to the tip."""
        return replace(self, k_t_n_m=float(k_t_n_m), b_t_n_s_m=float(b_t_n_s_m), source=source)

    def as_dict(self) -> dict[str, Any]:
        """JSON (SI units in the keys)."""
        return asdict(self)


@dataclass(frozen=True)
class LoopController:
    """A discrete controller C(z) = num/den at ``sample_rate_hz``, clamped at ±output_limit_v."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    sample_rate_hz: float = 1000.0
    output_limit_v: float = 10.0
    anti_windup: bool = True

    @classmethod
    def from_document(cls, doc: dict[str, Any]) -> LoopController:
        """From a controller document (``kind: controller``, any form)."""
        from common.controllers import DiscreteTF
        from common.schemas import parse_document

        ctrl = parse_document(doc, expected_kind="controller")
        tf = DiscreteTF.from_file(ctrl)
        return cls(
            tuple(float(v) for v in tf.num),
            tuple(float(v) for v in tf.den),
            float(tf.sample_rate_hz),
            float(ctrl.output_limit_v),
            bool(ctrl.anti_windup),
        )


@dataclass(frozen=True)
class MoveLimits:
    """What trips the target, as the host knows it.

    ``speed_max_m_s`` is the smaller of the limits file's ``velocity_max_m_s``
    (trip ``velocity_limit``) and the encoder card's counter limit (trip
    ``encoder_overspeed``); ``speed_limit_name`` says which.
    """

    travel_min_m: float
    travel_max_m: float
    speed_max_m_s: float
    speed_limit_name: str
    following_error_max_m: float
    output_limit_v: float

    @classmethod
    def from_limits(cls, limits: LimitsFile, encoder_max_speed_m_s: float) -> MoveLimits:
        """From the deployed limits file and the encoder's speed limit [m/s]."""
        if encoder_max_speed_m_s < limits.velocity_max_m_s:
            speed, name = float(encoder_max_speed_m_s), "the encoder's max_speed_m_s"
        else:
            speed, name = float(limits.velocity_max_m_s), "velocity_max_m_s"
        return cls(
            float(limits.travel_min_m),
            float(limits.travel_max_m),
            speed,
            name,
            float(limits.following_error_max_m),
            float(limits.output_limit_v),
        )


@dataclass(frozen=True)
class MoveMargins:
    """How far inside the limits a prediction must stay.

    Parameters
    ----------
    speed_frac : float
        Peak speed at most (1 − speed_frac) × the speed limit (0.10: 1.125 m/s of 1.25).
    following_frac : float
        Peak following error at most (1 − following_frac) × following_error_max_m.
    travel_m : float
        Kept from each travel limit [m].
    """

    speed_frac: float = 0.10
    following_frac: float = 0.3
    travel_m: float = 0.02


@dataclass(frozen=True)
class MovePeaks:
    """A move's predicted extremes on one model.

    Attributes
    ----------
    peak_speed_m_s : float
        Largest |base speed| [m/s].
    peak_error_m : float
        Largest |reference − base| [m].
    peak_command_v : float
        Largest |controller output| before the clamp [V].
    saturated_s : float
        Time the output spent clamped [s].
    min_m, max_m : float
        Lowest and highest base position [m].
    model : str
        Which model (its ``source``).
    tip_mass_kg : float
    """

    peak_speed_m_s: float
    peak_error_m: float
    peak_command_v: float
    saturated_s: float
    min_m: float
    max_m: float
    model: str
    tip_mass_kg: float

    def as_dict(self) -> dict[str, Any]:
        """JSON (SI units in the keys)."""
        return asdict(self)


@dataclass(frozen=True)
class Violation:
    """One limit a prediction breaks (with the margin)."""

    limit: str
    predicted: float
    allowed: float
    limit_value: float
    unit: str
    model: str

    def message(self) -> str:
        """Human-readable: which limit, the predicted value, what is allowed."""
        return (
            f"predicted {self.limit} {self.predicted:.3f} {self.unit} on {self.model} "
            f"(allowed {self.allowed:.3f} {self.unit} with the margin; "
            f"limit {self.limit_value:g} {self.unit})"
        )


# --------------------------------------------------------------------------- simulation


def _continuous(model: StageModel, tip_mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """ẋ = A x + B F; rigid: x = [y, v]; flexible: x = [y_b, v_b, y_t, v_t]."""
    if model.rigid:
        m = model.base_kg + tip_mass_kg
        A = np.array([[0.0, 1.0], [0.0, -model.b_n_s_m / m]])
        B = np.array([[0.0], [1.0 / m]])
        return A, B
    m_b, m_t, b_b, k, c = (
        model.base_kg,
        float(tip_mass_kg),
        model.b_n_s_m,
        float(model.k_t_n_m),
        model.b_t_n_s_m,
    )
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / m_b, -(b_b + c) / m_b, k / m_b, c / m_b],
            [0.0, 0.0, 0.0, 1.0],
            [k / m_t, c / m_t, -k / m_t, -c / m_t],
        ]
    )
    B = np.array([[0.0], [1.0 / m_b], [0.0], [0.0]])
    return A, B


def _zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt_s)
    return np.ascontiguousarray(E[:n, :n]), np.ascontiguousarray(E[:n, n])


@njit(cache=True)
def _run(phi, gam, x0, num, den, ref, u_max, k_m, inv_v_nl, anti_windup, open_v, open_n, bound):
    """The closed loop, tick by tick (see :func:`simulate`); returns the arrays."""
    n = ref.size
    ns = x0.size
    x = x0.copy()
    base = np.empty(n)
    vel = np.empty(n)
    tip = np.empty(n)
    u_out = np.empty(n)
    u_raw = np.empty(n)
    nb = num.size
    na = den.size
    e_hist = np.zeros(nb)
    u_hist = np.zeros(na)
    hold = ref.copy()
    open_phase = open_n > 0
    xn = np.empty(ns)
    for k in range(n):
        y = x[0]
        base[k] = y
        vel[k] = x[1]
        tip[k] = x[2] if ns == 4 else y
        u = 0.0
        if open_phase:
            # open-loop step: the voltage until the duration or the bound, then hold there
            moved = y - x0[0]
            if k >= open_n or (bound > 0 and moved >= bound) or (bound < 0 and moved <= bound):
                open_phase = False
                for j in range(k, n):
                    hold[j] = y
            else:
                u = open_v
        if not open_phase:
            for j in range(nb - 1, 0, -1):
                e_hist[j] = e_hist[j - 1]
            e_hist[0] = hold[k] - y
            acc = 0.0
            for j in range(nb):
                acc += num[j] * e_hist[j]
            for j in range(1, na):
                acc -= den[j] * u_hist[j - 1]
            u = acc / den[0]
        u_raw[k] = u
        us = u
        if us > u_max:
            us = u_max
        elif us < -u_max:
            us = -u_max
        if na > 1:
            for j in range(na - 1, 0, -1):
                u_hist[j] = u_hist[j - 1]
            u_hist[0] = us if anti_windup else u
        u_out[k] = us
        # the back-EMF line: the driving force falls to 0 at the no-load speed
        force_v = us
        v = x[1]
        if inv_v_nl > 0.0 and us * v > 0.0:
            cap = u_max * (1.0 - abs(v) * inv_v_nl)
            if cap < 0.0:
                cap = 0.0
            if abs(us) > cap:
                force_v = cap if us > 0 else -cap
        f = k_m * force_v
        for i in range(ns):
            acc = gam[i] * f
            for j in range(ns):
                acc += phi[i, j] * x[j]
            xn[i] = acc
        for i in range(ns):
            x[i] = xn[i]
    return base, vel, tip, u_out, u_raw, hold


def simulate(
    model: StageModel,
    tip_mass_kg: float,
    controller: LoopController,
    ref_m: np.ndarray,
    *,
    tip_offset_m: float = 0.0,
    open_loop: tuple[float, float, float] | None = None,
) -> dict[str, np.ndarray]:
    """The target's loop on ``model`` with ``tip_mass_kg`` [kg] following ``ref_m``.

    Parameters
    ----------
    model : StageModel
    tip_mass_kg : float
    controller : LoopController
    ref_m : ndarray
        Reference [m], one sample per tick; the stage starts at rest at ``ref_m[0]``.
    tip_offset_m : float
        Initial tip displacement from the base [m] (a free response's pluck).
    open_loop : (voltage_v, duration_s, distance_m), optional
        An open-loop step first: ``voltage_v`` until ``duration_s`` or the base has
        moved ``distance_m`` (signed), then the loop holds where the base is.

    Returns
    -------
    dict of ndarray
        ``base_m``, ``speed_m_s`` (base), ``tip_m``, ``u_v`` (clamped),
        ``u_raw_v`` (before the clamp), ``ref_m`` (what the loop followed).
    """
    rate = controller.sample_rate_hz
    A, B = _continuous(model, tip_mass_kg)
    phi, gam = _zoh(A, B, 1.0 / rate)
    ref = np.ascontiguousarray(np.asarray(ref_m, dtype=float))
    x0 = np.zeros(A.shape[0])
    x0[0] = ref[0]
    if not model.rigid:
        x0[2] = ref[0] + tip_offset_m
    den = np.asarray(controller.den, dtype=float)
    num = np.zeros(den.size)
    num[den.size - len(controller.num) :] = controller.num  # right-aligned (powers of z)
    v_nl = model.no_load_speed_m_s
    open_v, open_n, bound = 0.0, 0, 0.0
    if open_loop is not None:
        open_v, duration_s, bound = (float(v) for v in open_loop)
        open_n = max(1, round(duration_s * rate))
    base, vel, tip, u, u_raw, hold = _run(
        phi,
        gam,
        x0,
        num,
        den,
        ref,
        float(controller.output_limit_v),
        float(model.k_m_n_v),
        1.0 / v_nl if v_nl else 0.0,
        bool(controller.anti_windup),
        open_v,
        open_n,
        bound,
    )
    return {
        "base_m": base,
        "speed_m_s": vel,
        "tip_m": tip,
        "u_v": u,
        "u_raw_v": u_raw,
        "ref_m": hold,
    }


def _peaks(
    sim: dict[str, np.ndarray],
    rate_hz: float,
    limit_v: float,
    model: StageModel,
    tip_mass_kg: float,
    closed_from: int = 0,
) -> MovePeaks:
    err = sim["ref_m"][closed_from:] - sim["base_m"][closed_from:]
    return MovePeaks(
        peak_speed_m_s=float(np.max(np.abs(sim["speed_m_s"]))),
        peak_error_m=float(np.max(np.abs(err))) if err.size else 0.0,
        peak_command_v=float(np.max(np.abs(sim["u_raw_v"]))),
        saturated_s=float(np.count_nonzero(np.abs(sim["u_raw_v"]) > limit_v) / rate_hz),
        min_m=float(np.min(sim["base_m"])),
        max_m=float(np.max(sim["base_m"])),
        model=model.source or ("rigid model" if model.rigid else "flexible model"),
        tip_mass_kg=float(tip_mass_kg),
    )


# --------------------------------------------------------------------------- moves


def move_reference(
    start_m: float,
    goal_m: float,
    *,
    profile: str = "ramp",
    velocity_m_s: float = 1.0,
    sample_rate_hz: float = 1000.0,
    shaper: ShaperFile | None = None,
    settle_s: float = SETTLE_S,
) -> np.ndarray:
    """The reference the target's loop follows for a move [m], one sample per tick.

    The profile is :func:`common.profiles.make_profile`'s (accel and jerk at their
    defaults), shaped by ``shaper``'s discretised impulses as the target does,
    then held for ``settle_s`` [s].
    """
    request = MoveRequest(position_m=goal_m, profile=profile, velocity_m_s=velocity_m_s)
    wide = LimitsFile(
        name="prediction",
        travel_min_m=-1e3,
        travel_max_m=1e3,
        velocity_max_m_s=1e3,
        accel_max_m_s2=1e3,
    )
    ref = make_profile(request, start_m, wide).sample(sample_rate_hz)
    if shaper is not None:
        from common.shapers.discrete import discretize_shaper

        fir = discretize_shaper(shaper, sample_rate_hz).to_fir()
        padded = np.concatenate([ref, np.full(fir.size, ref[-1])])
        ref = np.convolve(padded - start_m, fir)[: padded.size] + start_m
    return np.concatenate([ref, np.full(round(settle_s * sample_rate_hz), ref[-1])])


def predict_move(
    models: Sequence[StageModel],
    tip_mass_kg: float,
    controller: LoopController,
    ref_m: np.ndarray,
) -> list[MovePeaks]:
    """The move's peaks on each model (the caller checks the worst)."""
    return [
        _peaks(
            simulate(m, tip_mass_kg, controller, ref_m),
            controller.sample_rate_hz,
            controller.output_limit_v,
            m,
            tip_mass_kg,
        )
        for m in models
    ]


def predict_open_loop_step(
    model: StageModel,
    tip_mass_kg: float,
    controller: LoopController,
    *,
    start_m: float,
    voltage_v: float,
    duration_s: float,
    distance_m: float,
    hold_s: float = 1.0,
) -> MovePeaks:
    """The open-loop step: ``voltage_v`` until ``duration_s`` or ``distance_m`` (signed)
    travelled, then held where the base is for ``hold_s`` [s] (following error counted
    from the hold on, where the loop closes)."""
    rate = controller.sample_rate_hz
    n = round((duration_s + hold_s) * rate)
    ref = np.full(n, float(start_m))
    sim = simulate(
        model, tip_mass_kg, controller, ref, open_loop=(voltage_v, duration_s, distance_m)
    )
    closed = np.flatnonzero(sim["ref_m"] != start_m)
    first = int(closed[0]) if closed.size else round(duration_s * rate)
    peaks = _peaks(sim, rate, controller.output_limit_v, model, tip_mass_kg, closed_from=first)
    return replace(peaks, peak_command_v=max(peaks.peak_command_v, abs(voltage_v)))


def predict_pluck(
    model: StageModel,
    tip_mass_kg: float,
    controller: LoopController,
    *,
    at_m: float,
    pluck_m: float,
    duration_s: float,
) -> MovePeaks:
    """A free response: the tip displaced by ``pluck_m`` [m], the loop holding ``at_m``."""
    if model.rigid:
        raise ValidationError("a pluck needs a flexible model (k_t)", field="k_t_n_m")
    ref = np.full(round(duration_s * controller.sample_rate_hz), float(at_m))
    sim = simulate(model, tip_mass_kg, controller, ref, tip_offset_m=pluck_m)
    return _peaks(sim, controller.sample_rate_hz, controller.output_limit_v, model, tip_mass_kg)


# --------------------------------------------------------------------------- checks


def check_peaks(
    peaks: Sequence[MovePeaks], limits: MoveLimits, margins: MoveMargins = MoveMargins()
) -> list[Violation]:
    """The limits ``peaks`` break with ``margins`` (empty: feasible).

    Saturation is not a trip (the amplifier clamps), so it is reported by the
    peaks, not checked here.
    """
    out: list[Violation] = []
    for p in peaks:
        speed_ok = (1.0 - margins.speed_frac) * limits.speed_max_m_s
        if p.peak_speed_m_s > speed_ok:
            out.append(
                Violation(
                    f"peak base speed (limit: {limits.speed_limit_name})",
                    p.peak_speed_m_s,
                    speed_ok,
                    limits.speed_max_m_s,
                    "m/s",
                    p.model,
                )
            )
        err_ok = (1.0 - margins.following_frac) * limits.following_error_max_m
        if p.peak_error_m > err_ok:
            out.append(
                Violation(
                    "peak following error (limit: following_error_max_m)",
                    p.peak_error_m,
                    err_ok,
                    limits.following_error_max_m,
                    "m",
                    p.model,
                )
            )
        hi = limits.travel_max_m - margins.travel_m
        if p.max_m > hi:
            out.append(
                Violation(
                    "highest base position (limit: travel_max_m)",
                    p.max_m,
                    hi,
                    limits.travel_max_m,
                    "m",
                    p.model,
                )
            )
        lo = limits.travel_min_m + margins.travel_m
        if p.min_m < lo:
            # below the lower limit: report how far below as a positive excess
            out.append(
                Violation(
                    "lowest base position (limit: travel_min_m)",
                    p.min_m,
                    lo,
                    limits.travel_min_m,
                    "m",
                    p.model,
                )
            )
    return out


def fastest_feasible_velocity(
    feasible: Callable[[float], bool],
    velocity_max_m_s: float,
    *,
    velocity_min_m_s: float = 0.02,
    resolution_m_s: float = 0.005,
) -> float | None:
    """The fastest velocity in [velocity_min, velocity_max] [m/s] that ``feasible`` accepts.

    Bisection (the peaks grow with the speed of a move of fixed distance and
    profile); the answer is rounded down to ``resolution_m_s``. None when even
    ``velocity_min_m_s`` is not feasible.
    """
    if feasible(velocity_max_m_s):
        return float(velocity_max_m_s)
    if not feasible(velocity_min_m_s):
        return None
    lo, hi = float(velocity_min_m_s), float(velocity_max_m_s)
    while hi - lo > resolution_m_s:
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            lo = mid
        else:
            hi = mid
    snapped = math.floor(lo / resolution_m_s) * resolution_m_s
    return snapped if snapped >= velocity_min_m_s and feasible(snapped) else lo
