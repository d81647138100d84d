"""Frequency response of a chirp (swept-sine) run: H1 estimate, coherence, Bode plot, modes.

H1(f) = P_xy(f) / P_xx(f) (Welch-averaged cross and auto spectra,
``scipy.signal.csd`` / ``welch``, Hann windows, 50 % overlap): unbiased by noise
on the output, which is where a stage's noise is (encoder quantisation, the
accelerometer). The coherence γ² = |P_xy|² / (P_xx P_yy) says where the estimate
can be trusted (γ² → 1: output linearly explained by the input). A single
sweep excites each frequency in one Welch segment only, so there γ² overstates
the quality where the output's signal-to-noise ratio is poor; repeat the sweep
within the run to make γ² an honest measure.

Inputs: the reference (``ref_m``, what the loop tracks), the raw profile
(``ref_raw_m``) or the command (``u_v``); outputs: base position (``base_m``),
tip acceleration (``accel_v``) or ground-truth tip position (``tip_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import signal

from common.errors import ValidationError
from pipelines.filters import sample_rate_from_time

__all__ = ["FrequencyResponse", "frequency_response", "pick_modes", "plot_bode"]

_INPUTS = ("ref_m", "ref_raw_m", "u_v")
_OUTPUTS = ("base_m", "accel_v", "tip_m", "u_v")


@dataclass(frozen=True, eq=False)
class FrequencyResponse:
    """H1 estimates from one input to several outputs on a common frequency grid.

    Attributes
    ----------
    freq_hz : numpy.ndarray
        Frequencies [Hz] (0 excluded).
    input : str
        The input column.
    h : dict of str to numpy.ndarray
        Complex response per output (output unit per input unit, e.g. m/m, V/m).
    coherence : dict of str to numpy.ndarray
        γ² per output, in [0, 1].
    sample_rate_hz, segment_s : float
        Sample rate [Hz] and Welch segment length [s] (resolution 1/segment_s).
    """

    freq_hz: np.ndarray
    input: str
    h: dict[str, np.ndarray]
    coherence: dict[str, np.ndarray]
    sample_rate_hz: float
    segment_s: float

    def magnitude_db(self, output: str) -> np.ndarray:
        """20 log10 |H| [dB]."""
        return 20 * np.log10(np.abs(self.h[output]))

    def phase_deg(self, output: str) -> np.ndarray:
        """Unwrapped phase [deg]."""
        return np.degrees(np.unwrap(np.angle(self.h[output])))

    def to_dict(self, f_max_hz: float | None = None) -> dict:
        """JSON form: ``{"input", "freq_hz", "outputs": {name: {"magnitude_db",
        "phase_deg", "coherence"}}, "segment_s"}`` up to ``f_max_hz``."""
        keep = self.freq_hz <= (f_max_hz if f_max_hz is not None else np.inf)
        return {
            "input": self.input,
            "segment_s": self.segment_s,
            "freq_hz": self.freq_hz[keep].tolist(),
            "outputs": {
                name: {
                    "magnitude_db": self.magnitude_db(name)[keep].tolist(),
                    "phase_deg": self.phase_deg(name)[keep].tolist(),
                    "coherence": self.coherence[name][keep].tolist(),
                }
                for name in self.h
            },
        }


def frequency_response(
    df: pd.DataFrame,
    *,
    input: str = "ref_m",
    outputs: tuple[str, ...] = ("base_m", "accel_v"),
    segment_s: float | None = None,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
) -> FrequencyResponse:
    """H1 frequency response and coherence of a recorded (chirp) run.

    Parameters
    ----------
    df : pandas.DataFrame
        Samples with ``t_s`` [s], the input and output columns (SI / volts).
    input : {"ref_m", "ref_raw_m", "u_v"}
        Input column.
    outputs : tuple of str
        Output columns among ``base_m``, ``accel_v``, ``tip_m``, ``u_v``; columns
        absent or not finite (ground truth on hardware) are skipped.
    segment_s : float, optional
        Welch segment length [s]; default: the record / 2.5, at most 32 s (four
        half-overlapping segments). A single sweep excites each frequency in one
        segment only, so long segments (fine resolution, little sweep-rate bias)
        beat many averages.
    t_start_s, t_end_s : float, optional
        Window of the record to use [s].

    Returns
    -------
    FrequencyResponse

    Raises
    ------
    ValidationError
        Unknown or missing input, no usable output, record too short.
    """
    if input not in _INPUTS:
        raise ValidationError(f"input {input!r} is not one of {', '.join(_INPUTS)}", field="input")
    for name in outputs:
        if name not in _OUTPUTS:
            raise ValidationError(
                f"output {name!r} is not one of {', '.join(_OUTPUTS)}", field="outputs"
            )
    if "t_s" not in df.columns or input not in df.columns:
        raise ValidationError(f"run has no column t_s or {input!r}", field="input")
    t = df["t_s"].to_numpy(dtype=float)
    sel = np.ones(t.size, dtype=bool)
    if t_start_s is not None:
        sel &= t >= t_start_s
    if t_end_s is not None:
        sel &= t <= t_end_s
    fs = sample_rate_from_time(t[sel])
    x = df[input].to_numpy(dtype=float)[sel]
    if not np.all(np.isfinite(x)) or np.ptp(x) == 0:
        raise ValidationError(f"input {input!r} is constant or not finite", field="input")
    duration_s = x.size / fs
    seg = min(duration_s / 2.5, 32.0) if segment_s is None else segment_s
    nperseg = round(seg * fs)
    if nperseg < 64 or nperseg > x.size:
        raise ValidationError(
            f"segment of {seg} s does not fit a {duration_s:.3g} s record", field="segment_s"
        )
    kw = {"fs": fs, "nperseg": nperseg, "window": "hann", "detrend": "linear"}
    freq, pxx = signal.welch(x, **kw)
    h: dict[str, np.ndarray] = {}
    coh: dict[str, np.ndarray] = {}
    for name in outputs:
        if name not in df.columns or name == input:
            continue
        y = df[name].to_numpy(dtype=float)[sel]
        if not np.all(np.isfinite(y)):
            continue
        _, pxy = signal.csd(x, y, **kw)
        _, pyy = signal.welch(y, **kw)
        with np.errstate(divide="ignore", invalid="ignore"):
            h[name] = (pxy / pxx)[1:]
            coh[name] = np.nan_to_num(np.abs(pxy) ** 2 / (pxx * pyy))[1:]
    if not h:
        raise ValidationError(f"none of the outputs {list(outputs)} is in the run", field="outputs")
    return FrequencyResponse(freq[1:], input, h, coh, fs, nperseg / fs)


def pick_modes(
    fr: FrequencyResponse,
    output: str | None = None,
    *,
    min_coherence: float = 0.8,
    band_hz: tuple[float, float] = (0.3, 20.0),
    min_prominence_db: float = 3.0,
) -> list[dict]:
    """Modes from the resonance peaks of |H| (ascending frequency).

    A peak counts when it stands ``min_prominence_db`` above its surroundings,
    lies in ``band_hz`` and has coherence ≥ ``min_coherence``. ζ comes from the
    half-power (-3 dB) bandwidth, ζ ≈ (f₂ - f₁) / (2 f_n) (NaN where one edge is
    missing); the phase at the peak is reported too.

    Parameters
    ----------
    fr : FrequencyResponse
    output : str, optional
        Default: ``accel_v``, else ``tip_m``, else the first output.

    Returns
    -------
    list of dict
        ``{"freq_hz", "damped_freq_hz", "zeta", "magnitude_db", "phase_deg",
        "coherence"}`` per mode.
    """
    if output is None:
        output = next((o for o in ("accel_v", "tip_m") if o in fr.h), next(iter(fr.h)))
    if output not in fr.h:
        raise ValidationError(f"output {output!r} not in {list(fr.h)}", field="output")
    f = fr.freq_hz
    mag = fr.magnitude_db(output)
    phase = np.degrees(np.angle(fr.h[output]))  # wrapped: unwrapping noise bins adds 360s
    coh = fr.coherence[output]
    peaks, _ = signal.find_peaks(mag, prominence=min_prominence_db)
    modes = []
    for k in peaks:
        if not (band_hz[0] <= f[k] <= band_hz[1]) or coh[k] < min_coherence:
            continue
        fk = _refine_peak(f, mag, k)
        half = mag[k] - 3.0
        lo = k
        while lo > 0 and mag[lo] > half:
            lo -= 1
        hi = k
        while hi < f.size - 1 and mag[hi] > half:
            hi += 1
        if mag[lo] <= half and mag[hi] <= half and lo < k < hi:
            f1 = np.interp(half, [mag[lo], mag[lo + 1]], [f[lo], f[lo + 1]])
            f2 = np.interp(half, [mag[hi], mag[hi - 1]], [f[hi], f[hi - 1]])
            zeta = float((f2 - f1) / (2 * fk))
        else:
            zeta = float("nan")
        fd = fk * math.sqrt(1 - zeta**2) if math.isfinite(zeta) and zeta < 1 else float("nan")
        modes.append(
            {
                "freq_hz": float(fk),
                "damped_freq_hz": float(fd),
                "zeta": zeta,
                "magnitude_db": float(mag[k]),
                "phase_deg": float(phase[k]),
                "coherence": float(coh[k]),
            }
        )
    return modes


def _refine_peak(f: np.ndarray, mag: np.ndarray, k: int) -> float:
    if 0 < k < f.size - 1:
        a, b, c = mag[k - 1], mag[k], mag[k + 1]
        denom = a - 2 * b + c
        if denom != 0:
            return float(f[k] + 0.5 * (a - c) / denom * (f[1] - f[0]))
    return float(f[k])


def plot_bode(
    fr: FrequencyResponse,
    path: str | Path,
    *,
    f_max_hz: float = 20.0,
    min_coherence: float | None = None,
    modes: list[dict] | None = None,
) -> Path:
    """Bode plot (magnitude, phase, coherence) of every output to a PNG file.

    Parameters
    ----------
    fr : FrequencyResponse
    path : str or Path
        PNG file to write.
    f_max_hz : float
        Upper end of the frequency axis [Hz].
    min_coherence : float, optional
        Draw this coherence threshold on the coherence panel.
    modes : list of dict, optional
        Modes (``freq_hz``) to mark with vertical lines.

    Returns
    -------
    Path
        The file written.
    """
    from pipelines.mpl_backend import pyplot, save_figure

    plt = pyplot()
    keep = (fr.freq_hz > 0) & (fr.freq_hz <= f_max_hz)
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for name in fr.h:
        f = fr.freq_hz[keep]
        axes[0].semilogx(f, fr.magnitude_db(name)[keep], label=f"{name} / {fr.input}")
        axes[1].semilogx(f, fr.phase_deg(name)[keep], label=name)
        axes[2].semilogx(f, fr.coherence[name][keep], label=name)
    for mode in modes or []:
        for ax in axes:
            ax.axvline(mode["freq_hz"], color="k", ls=":", lw=1)
    if min_coherence is not None:
        axes[2].axhline(min_coherence, color="r", ls="--", lw=1)
    axes[0].set_ylabel("magnitude [dB]")
    axes[1].set_ylabel("phase [deg]")
    axes[2].set_ylabel("coherence γ²")
    axes[2].set_ylim(0, 1.05)
    axes[2].set_xlabel("frequency [Hz]")
    axes[0].legend(loc="best", fontsize=8)
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title(f"Frequency response (H1, {fr.segment_s:.3g} s segments)")
    return save_figure(fig, path)
