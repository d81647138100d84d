"""Accelerometer calibration and tip position from acceleration (the seed's appendix).

The appendix's "Accelerometer Calibration Routine": the tip is released from a
known displacement x_0; at release the acceleration is ω_d² x_0 in magnitude, so
the calibration constant is K_a = x_0 ω_d² / V_0 [m/s² per V], V_0 the voltage at
release. Tip position then follows from x = K_a V / ω_d² (harmonic motion at
ω_d), after removing the trend (``detrend``), as in the "Vibration Sensitivity
Routine".

Sign: the appendix's accelerometer read positive at a positive initial
displacement (V ∝ -a). Ours (the simulator's, and a PCB piezo wired the usual
way) reads V ∝ +a, so x = -K_a V / ω_d². ``accel_sign`` selects the convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from common.errors import ValidationError
from pipelines.decrement import dominant_freq_hz
from pipelines.filters import DEFAULT_CUTOFF_HZ, lowpass, sample_rate_from_time

__all__ = ["AccelCalibration", "calibrate_accelerometer", "tip_position_from_accel"]


@dataclass(frozen=True)
class AccelCalibration:
    """K_a [m/s² per V] and the damped frequency [Hz] it was computed with."""

    k_a_m_s2_per_v: float
    damped_freq_hz: float
    v0_v: float
    x0_m: float

    def to_dict(self) -> dict:
        """JSON form."""
        return {
            "k_a_m_s2_per_v": self.k_a_m_s2_per_v,
            "damped_freq_hz": self.damped_freq_hz,
            "v0_v": self.v0_v,
            "x0_m": self.x0_m,
        }


def calibrate_accelerometer(
    t_s: np.ndarray,
    accel_v: np.ndarray,
    x0_m: float,
    *,
    damped_freq_hz: float | None = None,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
) -> AccelCalibration:
    """K_a = x_0 ω_d² / V_0 from a free response released at a known displacement.

    Parameters
    ----------
    t_s : array_like
        Sample times [s].
    accel_v : array_like
        Accelerometer voltage [V] of the free response.
    x0_m : float
        Initial tip displacement [m] (relative to the base), non-zero.
    damped_freq_hz : float, optional
        Damped frequency [Hz] (e.g. from the log decrement); default: the
        spectral peak (the appendix "eyeballed" the period from the plot).
    cutoff_hz : float or None
        Zero-phase low-pass [Hz] before reading V_0; None: raw.

    Returns
    -------
    AccelCalibration
        K_a [m/s² per V] (positive), f_d [Hz], V_0 [V] (bias removed).
    """
    if not x0_m or not math.isfinite(x0_m):
        raise ValidationError(f"x0_m = {x0_m} must be a non-zero finite displacement", field="x0_m")
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(accel_v, dtype=float)
    fs = sample_rate_from_time(t)
    vf = lowpass(v, fs, cutoff_hz) if cutoff_hz is not None else v
    vf = vf - np.median(vf[int(0.8 * vf.size) :])  # the bias, read where the motion has died
    fd = dominant_freq_hz(vf, fs) if damped_freq_hz is None else damped_freq_hz
    v0 = float(vf[int(np.argmax(np.abs(vf)))])
    if v0 == 0:
        raise ValidationError("accelerometer signal is flat: V0 = 0", field="accel_v")
    wd = 2 * math.pi * fd
    return AccelCalibration(abs(x0_m) * wd**2 / abs(v0), float(fd), abs(v0), float(x0_m))


def tip_position_from_accel(
    accel_v: np.ndarray,
    k_a_m_s2_per_v: float,
    damped_freq_hz: float,
    *,
    sample_rate_hz: float | None = None,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    accel_sign: int = 1,
    detrend: bool = True,
) -> np.ndarray:
    """Tip deflection [m] from acceleration, x = ∓K_a V / ω_d² (the appendix's routine).

    Parameters
    ----------
    accel_v : array_like
        Accelerometer voltage [V].
    k_a_m_s2_per_v : float
        Calibration constant K_a [m/s² per V].
    damped_freq_hz : float
        Frequency [Hz] of the vibration (the relation holds for motion at ω_d).
    sample_rate_hz : float, optional
        Needed when ``cutoff_hz`` is set.
    cutoff_hz : float or None
        Zero-phase low-pass [Hz] first (20 Hz as in the seed); None: none.
    accel_sign : {1, -1}
        1: V rises with acceleration (ours); -1: the appendix's convention.
    detrend : bool
        Remove a least-squares line first (``detrend`` in the appendix).

    Returns
    -------
    numpy.ndarray
        Tip deflection [m] about its mean position.
    """
    if accel_sign not in (1, -1):
        raise ValidationError(f"accel_sign = {accel_sign} must be 1 or -1", field="accel_sign")
    v = np.asarray(accel_v, dtype=float)
    if cutoff_hz is not None:
        if sample_rate_hz is None:
            raise ValidationError("sample_rate_hz is needed to filter", field="sample_rate_hz")
        v = lowpass(v, sample_rate_hz, cutoff_hz)
    if detrend:
        v = signal.detrend(v)
    wd = 2 * math.pi * damped_freq_hz
    return -accel_sign * k_a_m_s2_per_v * v / wd**2
