"""Performance of one point-to-point move: residual vibration, rise and settling time.

Definitions (the seed's, where it has one):

- residual vibration: the largest tip deflection past the final position after
  the (shaped) reference has arrived ("largest tip deflection relative to the
  final desired position just after the end of the ramp"; the appendix's
  ``max(yt(kc:end) - 1)`` with ``kc`` the first sample where the reference
  reaches its final value). From ground truth ``tip_m`` when the run has it
  (simulator), and from the accelerometer always (x = -K_a V / ω_d², filtered at
  20 Hz and detrended, as the appendix's "Vibration Sensitivity Routine").
- rise time: 10 % to 90 % of the step, on the measured base position.
- settling time: from the start of the move until the base (and, separately,
  the tip) stays within ±2 % of the step around the final position.
- peak following error: the largest |ref - base| (``err_m`` when recorded).
- overshoot: the largest base excursion past the final position.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import yaml

from common.errors import ValidationError
from pipelines.calibration import tip_position_from_accel
from pipelines.decrement import dominant_freq_hz
from pipelines.filters import DEFAULT_CUTOFF_HZ, lowpass, sample_rate_from_time

__all__ = ["DEFAULT_K_A_M_S2_PER_V", "accel_calibration_from_meta", "move_metrics"]

#: Accelerometer calibration when neither the run nor its plant file gives one
#: (common.schemas.AccelerometerParams' default, 1 V per g).
DEFAULT_K_A_M_S2_PER_V = 9.81

_ARRIVE_TOL = 1e-9  # reference "has arrived": within this fraction of the step
_KEYS = (
    "step_m",
    "final_m",
    "move_start_s",
    "ref_arrival_s",
    "residual_vibration_m",
    "residual_vibration_accel_m",
    "accel_damped_freq_hz",
    "rise_time_s",
    "settling_time_s",
    "tip_settling_time_s",
    "settling_band_m",
    "peak_following_error_m",
    "overshoot_m",
    "overshoot_pct",
)


def _column(df: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in df.columns:
        return None
    x = df[name].to_numpy(dtype=float)
    return x if np.all(np.isfinite(x)) else None


def accel_calibration_from_meta(meta: dict | None) -> float:
    """K_a [m/s² per V] from run metadata: ``accel_k_a_m_s2_per_v``, else the plant
    file's ``sim.accelerometer.calibration_m_s2_per_v``, else
    :data:`DEFAULT_K_A_M_S2_PER_V`."""
    meta = meta or {}
    if meta.get("accel_k_a_m_s2_per_v") not in (None, ""):
        return float(meta["accel_k_a_m_s2_per_v"])
    plant = meta.get("plant")
    if isinstance(plant, str) and plant.strip():
        try:
            plant = yaml.safe_load(plant)
        except yaml.YAMLError:
            plant = None
    if isinstance(plant, dict):
        accel = ((plant.get("sim") or {}).get("accelerometer")) or {}
        if "calibration_m_s2_per_v" in accel:
            return float(accel["calibration_m_s2_per_v"])
    return DEFAULT_K_A_M_S2_PER_V


def _crossing_time(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """First time [s] ``y`` reaches ``level`` going up (linear interpolation)."""
    above = np.nonzero(y >= level)[0]
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t[0])
    y0, y1 = y[i - 1], y[i]
    return float(t[i - 1] + (level - y0) / (y1 - y0) * (t[i] - t[i - 1]))


def _settling_time(t: np.ndarray, y: np.ndarray, band: float, t0: float) -> float | None:
    """Time [s] from ``t0`` until ``|y|`` stays within ``band``; None if it never does."""
    out = np.nonzero(np.abs(y) > band)[0]
    if out.size == 0:
        return 0.0
    last = int(out[-1])
    if last == y.size - 1:
        return None
    return float(t[last + 1] - t0)


def move_metrics(
    df: pd.DataFrame,
    meta: dict | None = None,
    *,
    band_frac: float = 0.02,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    k_a_m_s2_per_v: float | None = None,
    damped_freq_hz: float | None = None,
) -> dict:
    """Metrics of one point-to-point move (the host calls this after every move).

    Parameters
    ----------
    df : pandas.DataFrame
        Samples: ``t_s`` [s], ``ref_raw_m`` (profile) and/or ``ref_m`` (shaped) [m],
        ``base_m`` [m]; optional ``tip_m`` [m] (ground truth), ``accel_v`` [V],
        ``err_m`` [m]. Columns with NaN (ground truth on hardware) count as absent.
    meta : dict, optional
        Run metadata (``accel_k_a_m_s2_per_v``, ``plant`` YAML, ``damped_freq_hz``).
    band_frac : float
        Settling band as a fraction of the step (0.02: ±2 %).
    cutoff_hz : float
        Low-pass on the accelerometer [Hz] (20 Hz as in the seed).
    k_a_m_s2_per_v : float, optional
        Accelerometer calibration [m/s² per V]; default from ``meta``.
    damped_freq_hz : float, optional
        Vibration frequency [Hz] for x = -K_a V/ω_d²; default ``meta["damped_freq_hz"]``,
        else the spectral peak of the residual acceleration.

    Returns
    -------
    dict
        ``step_m``, ``final_m``, ``move_start_s`` (absolute), ``ref_arrival_s`` (from the
        move start), ``residual_vibration_m`` (None without ground truth),
        ``residual_vibration_accel_m`` (None without an accelerometer),
        ``rise_time_s``, ``settling_time_s``, ``tip_settling_time_s``,
        ``settling_band_m``, ``peak_following_error_m``, ``overshoot_m``,
        ``overshoot_pct``, ``accel_damped_freq_hz``. Times in s, lengths in m. Every
        key is always present; a move without a net step (a chirp, a hold) gets None
        for all but ``step_m``, ``final_m`` and ``peak_following_error_m``, and a run
        whose shaped reference had not arrived gets None residual vibrations; both
        add a ``note``.

    Raises
    ------
    ValidationError
        Missing or non-finite ``t_s``, ``base_m`` or reference columns.
    """
    meta = meta or {}
    t = _column(df, "t_s")
    base = _column(df, "base_m")
    ref_raw = _column(df, "ref_raw_m")
    ref = _column(df, "ref_m")
    ref_raw = ref if ref_raw is None else ref_raw
    ref = ref_raw if ref is None else ref
    if t is None or base is None or ref is None or ref_raw is None:
        raise ValidationError(
            "move metrics need finite columns t_s, base_m and ref_m or ref_raw_m", field="df"
        )
    start, final = float(ref_raw[0]), float(ref_raw[-1])
    step = final - start
    err = _column(df, "err_m")
    err = ref - base if err is None else err
    out = dict.fromkeys(_KEYS)
    out.update(step_m=step, final_m=final, peak_following_error_m=float(np.max(np.abs(err))))
    if not abs(step) > 0:
        out["note"] = "no net move (the profile ends where it started): no step metrics"
        return out
    sign = math.copysign(1.0, step)
    tol = _ARRIVE_TOL * abs(step)
    moved = np.nonzero(np.abs(ref_raw - start) > tol)[0]
    i_start = max(int(moved[0]) - 1, 0)
    t_start = float(t[i_start])
    not_arrived = np.nonzero(np.abs(ref - final) > tol)[0]
    i_arrive = int(not_arrived[-1]) + 1 if not_arrived.size else 0
    arrived = i_arrive < t.size - 1
    if not arrived:
        out["note"] = "the shaped reference had not arrived when the record ended"

    rel = sign * (base - start)  # progress in the direction of the move [m]
    t10 = _crossing_time(t, rel, 0.1 * abs(step))
    t90 = _crossing_time(t, rel, 0.9 * abs(step))
    band = band_frac * abs(step)

    tip = _column(df, "tip_m")
    residual = tip_settle = None
    if tip is not None and arrived:
        residual = max(0.0, float(np.max(sign * (tip[i_arrive:] - final))))
        tip_settle = _settling_time(t, tip - final, band, t_start)

    accel = _column(df, "accel_v")
    residual_accel = accel_fd = None
    if accel is not None and arrived and t.size - i_arrive > 16:
        fs = sample_rate_from_time(t)
        v = lowpass(accel, fs, cutoff_hz)[i_arrive:]
        k_a = k_a_m_s2_per_v if k_a_m_s2_per_v is not None else accel_calibration_from_meta(meta)
        fd = damped_freq_hz
        if fd is None and meta.get("damped_freq_hz") not in (None, ""):
            fd = float(meta["damped_freq_hz"])
        if fd is None:
            fd = dominant_freq_hz(v, fs)
        x = tip_position_from_accel(v, k_a, fd, cutoff_hz=None)
        residual_accel = max(0.0, float(np.max(sign * x)))
        accel_fd = float(fd)

    overshoot = max(0.0, float(np.max(sign * (base - final))))
    out.update({
        "step_m": step,
        "final_m": final,
        "move_start_s": t_start,
        "ref_arrival_s": float(t[i_arrive] - t_start) if arrived else None,
        "residual_vibration_m": residual,
        "residual_vibration_accel_m": residual_accel,
        "accel_damped_freq_hz": accel_fd,
        "rise_time_s": None if t10 is None or t90 is None else t90 - t10,
        "settling_time_s": _settling_time(t, base - final, band, t_start),
        "tip_settling_time_s": tip_settle,
        "settling_band_m": band,
        "peak_following_error_m": float(np.max(np.abs(err))),
        "overshoot_m": overshoot,
        "overshoot_pct": 100.0 * overshoot / abs(step),
    })  # fmt: skip
    return out
