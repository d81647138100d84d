"""Zero-phase low-pass filtering of recorded signals (the seed's 20 Hz accelerometer filter).

The seed's appendix filtered the accelerometer with an 8th-order Butterworth
(``butter(8, X)``) applied causally (``filter(b, a, V)``), which delays the signal.
We apply the same design forwards and backwards in second-order sections
(``scipy.signal.sosfiltfilt``): no phase lag, so peaks keep their times, at the
price of squaring the magnitude response (the -3 dB point of the pair is at
~0.96 of the cut-off for order 8).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from common.errors import ValidationError

__all__ = ["DEFAULT_CUTOFF_HZ", "DEFAULT_ORDER", "lowpass", "sample_rate_from_time"]

#: Cut-off the seed used on the accelerometer ("filtered at 20Hz").
DEFAULT_CUTOFF_HZ = 20.0
#: Order of the seed's Butterworth design (``butter(8, X)``).
DEFAULT_ORDER = 8


def sample_rate_from_time(t_s: np.ndarray) -> float:
    """Sample rate [Hz] from a time vector [s] (median spacing, robust to a dropped sample).

    Raises
    ------
    ValidationError
        Fewer than two samples, or time not increasing.
    """
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        raise ValidationError(f"t_s has {t.size} samples; need at least 2", field="t_s")
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise ValidationError(f"t_s must increase; median step is {dt} s", field="t_s")
    return 1.0 / dt


def lowpass(
    x: np.ndarray,
    sample_rate_hz: float,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    order: int = DEFAULT_ORDER,
) -> np.ndarray:
    """Zero-phase Butterworth low-pass of a signal.

    Parameters
    ----------
    x : array_like
        Signal (any unit), uniformly sampled.
    sample_rate_hz : float
        Sample rate [Hz].
    cutoff_hz : float
        Cut-off frequency [Hz] of the single-pass design; must be below Nyquist.
    order : int
        Butterworth order of the single-pass design (8 as in the seed).

    Returns
    -------
    numpy.ndarray
        The filtered signal, same length and unit, no phase shift.

    Raises
    ------
    ValidationError
        Cut-off not in (0, Nyquist), or the signal is too short to pad.
    """
    xs = np.asarray(x, dtype=float)
    nyquist_hz = 0.5 * sample_rate_hz
    if not 0 < cutoff_hz < nyquist_hz:
        raise ValidationError(
            f"cutoff_hz = {cutoff_hz} must be in (0, {nyquist_hz}) (Nyquist at "
            f"{sample_rate_hz} Hz sampling)",
            field="cutoff_hz",
        )
    sos = signal.butter(order, cutoff_hz, btype="low", fs=sample_rate_hz, output="sos")
    pad = 3 * (2 * len(sos) + 1)
    if xs.size <= pad:
        raise ValidationError(
            f"signal has {xs.size} samples; the filter needs more than {pad}", field="x"
        )
    return signal.sosfiltfilt(sos, xs)
