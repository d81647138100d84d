"""Move profiles of the desired position: ramp, trapezoid, S-curve, hold, chirp, and
the open-loop voltage step.

Each profile is a small object with ``start_m``, ``final_m``, ``duration_s``, a cheap
``position_at(t_s)`` (called every tick), ``velocity_at`` / ``acceleration_at`` and a
vectorised ``sample(sample_rate_hz)``. Before ``t = 0`` a profile is at
``start_m``, after ``duration_s`` at ``final_m``. The dwell after a move
(``MoveRequest.dwell_s``) is the target's business, not the profile's.

:func:`make_profile` builds one from a :class:`~common.schemas.MoveRequest` and
checks it against a :class:`~common.schemas.LimitsFile`: the final position against
the travel limits, the peak velocity against ``velocity_max_m_s`` (the encoder
card's 1.25 m/s) and, for the profiles that plan an acceleration (trapezoid,
S-curve), the peak acceleration against ``accel_max_m_s2``. The seed's ramp has an
instantaneous velocity step (an unbounded acceleration at its two corners) and the
chirp is an identification signal, so neither is held to ``accel_max_m_s2``.
:class:`OpenLoopStep` is no position profile: the loop drives the amplifier at a
fixed voltage with the controller out of the loop (the seed's preliminary system
ID), up to a position bound checked against the travel limits and a voltage
checked against ``output_limit_v``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from bisect import bisect_right

import numpy as np

from common.checks import finite as _finite
from common.checks import positive as _positive
from common.errors import LimitError, ValidationError
from common.schemas import ChirpParams, LimitsFile, MoveRequest, StepParams

__all__ = [
    "DEFAULT_ACCEL_M_S2",
    "DEFAULT_JERK_M_S3",
    "DEFAULT_VELOCITY_M_S",
    "Chirp",
    "Hold",
    "OpenLoopStep",
    "Profile",
    "Ramp",
    "SCurve",
    "Trapezoid",
    "make_profile",
]

#: Ramp velocity of the seed (0 → 1 m in 1 s) [m/s]; also the default of the others.
DEFAULT_VELOCITY_M_S = 1.0
#: Default acceleration of trapezoid and S-curve [m/s²] (capped by the limits file).
DEFAULT_ACCEL_M_S2 = 10.0
#: Default jerk of the S-curve [m/s³].
DEFAULT_JERK_M_S3 = 200.0


class Profile(ABC):
    """A desired-position trajectory from ``start_m`` (t = 0) to ``final_m`` (t = duration_s)."""

    name: str = ""
    start_m: float
    final_m: float
    duration_s: float

    @abstractmethod
    def position_at(self, t_s: float) -> float:
        """Desired position [m] at time ``t_s`` [s] from the start of the move."""

    @abstractmethod
    def velocity_at(self, t_s: float) -> float:
        """Desired velocity [m/s] at ``t_s`` [s]."""

    @abstractmethod
    def acceleration_at(self, t_s: float) -> float:
        """Desired acceleration [m/s²] at ``t_s`` [s] (0 at a ramp's corners)."""

    @property
    @abstractmethod
    def peak_velocity_m_s(self) -> float:
        """Largest |velocity| [m/s]."""

    @property
    @abstractmethod
    def peak_accel_m_s2(self) -> float:
        """Largest |acceleration| [m/s²] (``inf`` for a ramp's velocity step)."""

    def times(self, sample_rate_hz: float) -> np.ndarray:
        """Sample times k/fs [s] from 0 up to the first sample at or after ``duration_s``."""
        rate = _positive("sample_rate_hz", sample_rate_hz)
        n = math.ceil(self.duration_s * rate - 1e-9) + 1
        return np.arange(max(n, 1)) / rate

    def sample(self, sample_rate_hz: float) -> np.ndarray:
        """Positions [m] at :meth:`times` (the seed's 0 → 1 m ramp: 1001 samples at 1 kHz)."""
        return self._positions(self.times(sample_rate_hz))

    def _positions(self, t_s: np.ndarray) -> np.ndarray:
        return np.array([self.position_at(float(t)) for t in t_s])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(start_m={self.start_m:g}, final_m={self.final_m:g}, "
            f"duration_s={self.duration_s:g})"
        )


class _Piecewise(Profile):
    """Piecewise-constant jerk: each segment starts with (t, p, v, a) and has jerk j."""

    def _build(self, start_m: float, final_m: float, v0: float, pieces: list) -> None:
        """``pieces``: (duration_s, accel_at_start, jerk) in the move's direction (+)."""
        sign = 1.0 if final_m >= start_m else -1.0
        t, p, v = 0.0, start_m, sign * v0
        ts, ps, vs, as_, js = [], [], [], [], []
        for dur, a0, j in pieces:
            if dur <= 0.0:
                continue
            a, jj = sign * a0, sign * j
            ts.append(t)
            ps.append(p)
            vs.append(v)
            as_.append(a)
            js.append(jj)
            p += dur * (v + dur * (a / 2.0 + dur * jj / 6.0))
            v += dur * (a + dur * jj / 2.0)
            t += dur
        self.start_m = start_m
        self.final_m = final_m
        self.duration_s = t
        self._t = ts
        self._p = ps
        self._v = vs
        self._a = as_
        self._j = js

    def _segment(self, t_s: float) -> int:
        return bisect_right(self._t, t_s) - 1

    def position_at(self, t_s: float) -> float:
        if t_s >= self.duration_s:  # first: a zero-length move is at its end from t = 0
            return self.final_m
        if t_s <= 0.0:
            return self.start_m
        i = bisect_right(self._t, t_s) - 1
        tau = t_s - self._t[i]
        return self._p[i] + tau * (self._v[i] + tau * (self._a[i] / 2.0 + tau * self._j[i] / 6.0))

    def velocity_at(self, t_s: float) -> float:
        if t_s < 0.0 or t_s >= self.duration_s or not self._t:
            return 0.0
        i = self._segment(t_s)
        tau = t_s - self._t[i]
        return self._v[i] + tau * (self._a[i] + tau * self._j[i] / 2.0)

    def acceleration_at(self, t_s: float) -> float:
        if t_s < 0.0 or t_s >= self.duration_s or not self._t:
            return 0.0
        i = self._segment(t_s)
        return self._a[i] + (t_s - self._t[i]) * self._j[i]

    def _positions(self, t_s: np.ndarray) -> np.ndarray:
        if not self._t:
            return np.where(t_s < 0.0, self.start_m, self.final_m)
        i = np.clip(np.searchsorted(self._t, t_s, side="right") - 1, 0, len(self._t) - 1)
        tau = t_s - np.asarray(self._t)[i]
        p = np.asarray(self._p)[i]
        v = np.asarray(self._v)[i]
        a = np.asarray(self._a)[i]
        j = np.asarray(self._j)[i]
        out = p + tau * (v + tau * (a / 2.0 + tau * j / 6.0))
        out[t_s <= 0.0] = self.start_m
        out[t_s >= self.duration_s] = self.final_m
        return out


class Ramp(_Piecewise):
    """Constant-velocity ramp (the seed's move), with a velocity step at both ends.

    Parameters
    ----------
    start_m, final_m : float
        Positions [m].
    velocity_m_s : float
        Speed [m/s], > 0 (the seed: 1.0, 0 → 1 m in 1 s).
    """

    name = "ramp"

    def __init__(self, start_m: float, final_m: float, velocity_m_s: float = DEFAULT_VELOCITY_M_S):
        start_m, final_m = _finite("start_m", start_m), _finite("position_m", final_m)
        self.velocity_m_s = _positive("velocity_m_s", velocity_m_s)
        dist = abs(final_m - start_m)
        self._build(start_m, final_m, self.velocity_m_s, [(dist / self.velocity_m_s, 0.0, 0.0)])

    @property
    def peak_velocity_m_s(self) -> float:
        return self.velocity_m_s if self.duration_s > 0 else 0.0

    @property
    def peak_accel_m_s2(self) -> float:
        return math.inf if self.duration_s > 0 else 0.0


class Trapezoid(_Piecewise):
    """Velocity- and acceleration-limited move (triangular when v is not reached).

    Parameters
    ----------
    start_m, final_m : float
        Positions [m].
    velocity_m_s : float
        Cruise speed limit [m/s], > 0.
    accel_m_s2 : float
        Acceleration and deceleration [m/s²], > 0.
    """

    name = "trapezoid"

    def __init__(
        self,
        start_m: float,
        final_m: float,
        velocity_m_s: float = DEFAULT_VELOCITY_M_S,
        accel_m_s2: float = DEFAULT_ACCEL_M_S2,
    ):
        start_m, final_m = _finite("start_m", start_m), _finite("position_m", final_m)
        v = self.velocity_m_s = _positive("velocity_m_s", velocity_m_s)
        a = self.accel_m_s2 = _positive("accel_m_s2", accel_m_s2)
        d = abs(final_m - start_m)
        if v * v / a <= d:
            t_a, t_c, v_peak = v / a, (d - v * v / a) / v, v
        else:
            t_a = math.sqrt(d / a)
            t_c, v_peak = 0.0, a * t_a
        self._v_peak = v_peak if d > 0 else 0.0
        self._build(start_m, final_m, 0.0, [(t_a, a, 0.0), (t_c, 0.0, 0.0), (t_a, -a, 0.0)])

    @property
    def peak_velocity_m_s(self) -> float:
        return self._v_peak

    @property
    def peak_accel_m_s2(self) -> float:
        return self.accel_m_s2 if self.duration_s > 0 else 0.0


class SCurve(_Piecewise):
    """Jerk-limited 7-segment move: jerk ±j, then constant acceleration, cruise, mirror.

    Segments (jerk): +j, 0, −j, 0 (cruise), −j, 0, +j; the constant-acceleration and
    cruise segments vanish when the move is too short to reach ``accel_m_s2`` or
    ``velocity_m_s``. Velocity and acceleration are continuous.

    Parameters
    ----------
    start_m, final_m : float
        Positions [m].
    velocity_m_s, accel_m_s2, jerk_m_s3 : float
        Limits [m/s], [m/s²], [m/s³], each > 0.
    """

    name = "scurve"

    def __init__(
        self,
        start_m: float,
        final_m: float,
        velocity_m_s: float = DEFAULT_VELOCITY_M_S,
        accel_m_s2: float = DEFAULT_ACCEL_M_S2,
        jerk_m_s3: float = DEFAULT_JERK_M_S3,
    ):
        start_m, final_m = _finite("start_m", start_m), _finite("position_m", final_m)
        v = self.velocity_m_s = _positive("velocity_m_s", velocity_m_s)
        a = self.accel_m_s2 = _positive("accel_m_s2", accel_m_s2)
        j = self.jerk_m_s3 = _positive("jerk_m_s3", jerk_m_s3)
        d = abs(final_m - start_m)
        t_j, t_a = self._accel_phase(v, a, j)
        if v * (2.0 * t_j + t_a) <= d:
            v_peak = v
            t_v = (d - v * (2.0 * t_j + t_a)) / v
        else:  # the cruise speed is not reached: find the peak speed that covers d
            t_v = 0.0
            v_peak = (-a * a / j + math.sqrt((a * a / j) ** 2 + 4.0 * a * d)) / 2.0
            if v_peak < a * a / j:  # nor the acceleration limit
                v_peak = (d * d * j / 4.0) ** (1.0 / 3.0)
            t_j, t_a = self._accel_phase(v_peak, a, j)
        a_peak = j * t_j
        self._v_peak = v_peak if d > 0 else 0.0
        self._a_peak = a_peak if d > 0 else 0.0
        self._build(
            start_m,
            final_m,
            0.0,
            [
                (t_j, 0.0, j),
                (t_a, a_peak, 0.0),
                (t_j, a_peak, -j),
                (t_v, 0.0, 0.0),
                (t_j, 0.0, -j),
                (t_a, -a_peak, 0.0),
                (t_j, -a_peak, j),
            ]
            if d > 0
            else [],
        )

    @staticmethod
    def _accel_phase(v: float, a: float, j: float) -> tuple[float, float]:
        """(jerk time, constant-acceleration time) [s] to go from rest to ``v``."""
        if v * j >= a * a:
            return a / j, v / a - a / j
        return math.sqrt(v / j), 0.0

    @property
    def peak_velocity_m_s(self) -> float:
        return self._v_peak

    @property
    def peak_accel_m_s2(self) -> float:
        return self._a_peak


class Hold(_Piecewise):
    """Stay at ``start_m`` (free-response and dwell recordings).

    Parameters
    ----------
    start_m : float
        Position [m].
    duration_s : float
        Length [s], >= 0 (0: the move is only its dwell).
    """

    name = "hold"

    def __init__(self, start_m: float, duration_s: float = 0.0):
        start_m = _finite("start_m", start_m)
        duration_s = _finite("duration_s", duration_s)
        if duration_s < 0:
            raise ValidationError(f"duration_s {duration_s} must be >= 0", field="duration_s")
        self._build(start_m, start_m, 0.0, [(duration_s, 0.0, 0.0)])

    @property
    def peak_velocity_m_s(self) -> float:
        return 0.0

    @property
    def peak_accel_m_s2(self) -> float:
        return 0.0


class Chirp(Profile):
    """Linear swept sine about ``start_m``, faded in and out (identification move).

    x(t) = start + A w(t) sin φ(t), φ(t) = 2π (f0 t + (f1 − f0) t² / (2T)), where
    w is a raised-cosine taper over the first and last ``taper_fraction`` of T, so
    the chirp starts and ends at ``start_m`` at rest (no velocity step).

    Parameters
    ----------
    start_m : float
        Centre position [m].
    params : ChirpParams
        ``f0_hz``, ``f1_hz``, ``amplitude_m``, ``duration_s``.
    taper_fraction : float
        Fraction of the duration faded at each end, in (0, 0.5].
    """

    name = "chirp"

    def __init__(self, start_m: float, params: ChirpParams, taper_fraction: float = 0.1):
        self.start_m = self.final_m = _finite("start_m", start_m)
        self.params = params
        if not 0.0 < taper_fraction <= 0.5:
            raise ValidationError(
                f"taper_fraction {taper_fraction} must be in (0, 0.5]", field="taper_fraction"
            )
        self.duration_s = params.duration_s
        self._taper_s = taper_fraction * params.duration_s
        self._k = (params.f1_hz - params.f0_hz) / params.duration_s  # sweep rate [Hz/s]
        self._peaks: tuple[float, float] | None = None

    def _taper(self, t: float) -> tuple[float, float, float]:
        """w, dw/dt, d²w/dt² at t."""
        r = min(t, self.duration_s - t)  # distance into the nearer end
        if r >= self._taper_s:
            return 1.0, 0.0, 0.0
        c = math.pi / self._taper_s
        side = 1.0 if t <= self.duration_s - t else -1.0  # rising at the start, falling at the end
        return (
            0.5 * (1 - math.cos(c * r)),
            side * 0.5 * c * math.sin(c * r),
            0.5 * c * c * math.cos(c * r),
        )

    def _phase(self, t):
        """φ, dφ/dt, d²φ/dt² at t (float or array)."""
        f0 = self.params.f0_hz
        return (
            2 * math.pi * (f0 * t + 0.5 * self._k * t * t),
            2 * math.pi * (f0 + self._k * t),
            2 * math.pi * self._k,
        )

    def position_at(self, t_s: float) -> float:
        if t_s <= 0.0 or t_s >= self.duration_s:
            return self.start_m
        w = self._taper(t_s)[0]
        return self.start_m + self.params.amplitude_m * w * math.sin(self._phase(t_s)[0])

    def velocity_at(self, t_s: float) -> float:
        if t_s <= 0.0 or t_s >= self.duration_s:
            return 0.0
        w, dw, _ = self._taper(t_s)
        phi, dphi, _ = self._phase(t_s)
        return self.params.amplitude_m * (dw * math.sin(phi) + w * dphi * math.cos(phi))

    def acceleration_at(self, t_s: float) -> float:
        if t_s <= 0.0 or t_s >= self.duration_s:
            return 0.0
        w, dw, ddw = self._taper(t_s)
        phi, dphi, ddphi = self._phase(t_s)
        s, c = math.sin(phi), math.cos(phi)
        return self.params.amplitude_m * (
            ddw * s + 2 * dw * dphi * c + w * (ddphi * c - dphi * dphi * s)
        )

    def _taper_array(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = np.minimum(t, self.duration_s - t)
        inside = r < self._taper_s
        c = math.pi / self._taper_s
        side = np.where(t <= self.duration_s - t, 1.0, -1.0)
        w = np.where(inside, 0.5 * (1 - np.cos(c * r)), 1.0)
        dw = np.where(inside, side * 0.5 * c * np.sin(c * r), 0.0)
        ddw = np.where(inside, 0.5 * c * c * np.cos(c * r), 0.0)
        return w, dw, ddw

    def _positions(self, t_s: np.ndarray) -> np.ndarray:
        w = self._taper_array(t_s)[0]
        out = self.start_m + self.params.amplitude_m * w * np.sin(self._phase(t_s)[0])
        out[(t_s <= 0.0) | (t_s >= self.duration_s)] = self.start_m
        return out

    def _dense_peaks(self) -> tuple[float, float]:
        if self._peaks is None:
            f_max = max(self.params.f0_hz, self.params.f1_hz)
            n = int(min(4_000_000, max(4000, 50 * f_max * self.duration_s)))
            t = np.linspace(0.0, self.duration_s, n)
            w, dw, ddw = self._taper_array(t)
            phi, dphi, ddphi = self._phase(t)
            s, c = np.sin(phi), np.cos(phi)
            amp = self.params.amplitude_m
            v = amp * (dw * s + w * dphi * c)
            a = amp * (ddw * s + 2 * dw * dphi * c + w * (ddphi * c - dphi * dphi * s))
            self._peaks = (float(np.abs(v).max()), float(np.abs(a).max()))
        return self._peaks

    @property
    def peak_velocity_m_s(self) -> float:
        return self._dense_peaks()[0]

    @property
    def peak_accel_m_s2(self) -> float:
        return self._dense_peaks()[1]


class OpenLoopStep(Hold):
    """An open-loop voltage step: ``voltage_v`` until ``duration_s`` or ``bound_m``.

    The loop (``target.loop``) applies the voltage with the controller out of
    the loop and ends the step when ``duration_s`` has passed or the base has
    reached ``bound_m``; then it closes the loop where the base is. As a
    position profile it is a hold at ``start_m`` for ``duration_s`` (the reference
    of a step is the base itself while it lasts, so the following error is 0).

    Parameters
    ----------
    start_m : float
        Position at the start [m].
    params : StepParams
        ``voltage_v`` [V] (its sign is the direction) and ``duration_s`` [s].
    bound_m : float
        The step ends once the base reaches this position [m]; it must lie in the
        voltage's direction from ``start_m``.
    """

    name = "step"

    def __init__(self, start_m: float, params: StepParams, bound_m: float):
        super().__init__(start_m, params.duration_s)
        self.params = params
        self.voltage_v = _finite("step.voltage_v", params.voltage_v)
        self.bound_m = _finite("position_m", bound_m)
        #: +1 or −1: the way the voltage drives the base.
        self.direction = 1.0 if self.voltage_v > 0 else -1.0
        if self.voltage_v == 0.0:
            raise ValidationError("step.voltage_v must not be 0", field="step.voltage_v")
        if (self.bound_m - self.start_m) * self.direction <= 0.0:
            raise ValidationError(
                f"position_m {self.bound_m:g} is not in the direction step.voltage_v "
                f"{self.voltage_v:g} drives the base from {self.start_m:g} m",
                field="position_m",
            )

    def reached(self, base_m: float) -> bool:
        """Whether the base at ``base_m`` [m] has reached the bound."""
        return (base_m - self.bound_m) * self.direction >= 0.0


# --------------------------------------------------------------------------- from a request


def _check_travel(field: str, value: float, limits: LimitsFile, what: str = "") -> None:
    if value > limits.travel_max_m:
        raise LimitError(
            f"{what or field} {value:g} exceeds the limit travel_max_m {limits.travel_max_m:g}",
            field=field,
        )
    if value < limits.travel_min_m:
        raise LimitError(
            f"{what or field} {value:g} is below the limit travel_min_m {limits.travel_min_m:g}",
            field=field,
        )


def _check_max(field: str, value: float, limit_name: str, limit: float, what: str = "") -> None:
    if value > limit:
        raise LimitError(
            f"{what or field} {value:g} exceeds the limit {limit_name} {limit:g}", field=field
        )


_USES = {
    "velocity_m_s": ("ramp", "trapezoid", "scurve"),
    "accel_m_s2": ("trapezoid", "scurve"),
    "jerk_m_s3": ("scurve",),
    "chirp": ("chirp",),
    "step": ("step",),
}


def make_profile(request: MoveRequest, start_m: float, limits: LimitsFile) -> Profile:
    """The profile a move request asks for, checked against the limits.

    Parameters
    ----------
    request : MoveRequest
        ``profile``, ``position_m`` (ignored by ``hold`` and ``chirp``, which stay
        about the start; the bound of a ``step``), ``velocity_m_s`` (default 1.0, the seed's ramp),
        ``accel_m_s2`` (default 10), ``jerk_m_s3`` (default 200), ``chirp``, ``step``.
        Defaults are capped at the limits; given values are checked.
    start_m : float
        Current position [m].
    limits : LimitsFile

    Returns
    -------
    Profile

    Raises
    ------
    LimitError
        A position, velocity or acceleration breaks a limit; the message names the
        field, the value and the limit, e.g. ``"velocity_m_s 1.5 exceeds the limit
        velocity_max_m_s 1.25"``.
    ValidationError
        A field the chosen profile does not use was given (e.g. ``jerk_m_s3`` for
        a ramp).
    """
    kind = request.profile
    start_m = _finite("start_m", start_m)
    for field, users in _USES.items():
        if getattr(request, field) is not None and kind not in users:
            raise ValidationError(
                f"{field} applies to profile {' or '.join(users)}, not {kind}", field=field
            )
    v_max, a_max = limits.velocity_max_m_s, limits.accel_max_m_s2
    if kind == "hold":
        return Hold(start_m)
    if kind == "step":
        if request.step is None:
            raise ValidationError("profile step needs step: {voltage_v, duration_s}", field="step")
        if request.shaper is not None:
            raise ValidationError(
                "a shaper does not apply to profile step (the controller is out of the loop)",
                field="shaper",
            )
        _check_travel("position_m", request.position_m, limits)
        _check_max(
            "step.voltage_v", abs(request.step.voltage_v), "output_limit_v",
            limits.output_limit_v, what="|step.voltage_v|",
        )  # fmt: skip
        return OpenLoopStep(start_m, request.step, request.position_m)
    if kind == "chirp":
        chirp = Chirp(start_m, request.chirp or ChirpParams())
        amp = chirp.params.amplitude_m
        for value in (start_m + amp, start_m - amp):
            _check_travel(
                "chirp.amplitude_m", value, limits, what="chirp excursion start_m ± amplitude_m"
            )
        _check_max(
            "chirp",
            chirp.peak_velocity_m_s,
            "velocity_max_m_s",
            v_max,
            what="chirp peak velocity [m/s]",
        )
        return chirp
    _check_travel("position_m", request.position_m, limits)
    velocity = request.velocity_m_s or min(DEFAULT_VELOCITY_M_S, v_max)
    _check_max("velocity_m_s", velocity, "velocity_max_m_s", v_max)
    if kind == "ramp":
        return Ramp(start_m, request.position_m, velocity)
    accel = request.accel_m_s2 or min(DEFAULT_ACCEL_M_S2, a_max)
    _check_max("accel_m_s2", accel, "accel_max_m_s2", a_max)
    if kind == "trapezoid":
        return Trapezoid(start_m, request.position_m, velocity, accel)
    if kind == "scurve":
        jerk = request.jerk_m_s3 or DEFAULT_JERK_M_S3
        return SCurve(start_m, request.position_m, velocity, accel, jerk)
    raise ValidationError(f"profile {kind!r} is not supported", field="profile")
