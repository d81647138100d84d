"""Residual vibration V(ω, ζ) of an impulse sequence, and its insensitivity width.

The percentage residual vibration of Singer & Seering / Singhose: the amplitude of
the vibration a shaped impulse leaves in an (ω, ζ) mode, divided by that of an
unshaped unit impulse::

    V(ω, ζ) = exp(-ζ ω t_N) sqrt(C² + S²)
    C = Σ A_i exp(ζ ω t_i) cos(ω_d t_i),  S = Σ A_i exp(ζ ω t_i) sin(ω_d t_i)

with ω the undamped natural frequency and ω_d = ω sqrt(1 - ζ²).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from common.errors import ValidationError
from common.shapers.impulses import ImpulseSequence

__all__ = ["insensitive_band", "insensitivity", "residual_vibration", "sensitivity_curve"]

# Grid on which the band edges are bracketed before brentq refines them
# (normalised frequency ω/ω_design), and the relative slack that keeps a hump
# sitting exactly at V_tol (EI family) from splitting the band.
_GRID_STEP = 5e-4
_GRID_MAX = 6.0
_HUMP_SLACK = 1e-9


def _check_zeta(zeta: float) -> float:
    zeta = float(zeta)
    if not (math.isfinite(zeta) and 0.0 <= zeta < 1.0):
        raise ValidationError(f"zeta = {zeta!r} must be in [0, 1)", field="zeta")
    return zeta


def residual_vibration(seq: ImpulseSequence, freq_hz, zeta: float = 0.0) -> np.ndarray:
    """Percentage residual vibration V(ω, ζ) of ``seq`` (a fraction: 1 = unshaped).

    Parameters
    ----------
    seq : ImpulseSequence
        The shaper.
    freq_hz : float or array_like
        Undamped natural frequency (or frequencies) of the mode [Hz], >= 0.
    zeta : float
        Damping ratio of the mode [-], in [0, 1).

    Returns
    -------
    numpy.ndarray
        V for each frequency [-] (same shape as ``freq_hz``; a 0-d array for a scalar).
    """
    zeta = _check_zeta(zeta)
    f = np.asarray(freq_hz, dtype=float)
    if np.any(~np.isfinite(f)) or np.any(f < 0):
        raise ValidationError("freq_hz must be finite and >= 0 Hz", field="freq_hz")
    w = 2.0 * np.pi * f[..., None]
    t = seq.times_s
    # exp(ζω(t_i - t_N)) <= 1: the factored form cannot overflow.
    decay = np.exp(zeta * w * (t - t[-1]))
    phase = w * math.sqrt(1.0 - zeta * zeta) * t
    c = np.sum(seq.amplitudes * decay * np.cos(phase), axis=-1)
    s = np.sum(seq.amplitudes * decay * np.sin(phase), axis=-1)
    return np.hypot(c, s)


def sensitivity_curve(seq: ImpulseSequence, freqs_hz, zeta: float = 0.0) -> np.ndarray:
    """V over a frequency grid (the sensitivity curve a host plots).

    Parameters
    ----------
    seq : ImpulseSequence
        The shaper.
    freqs_hz : array_like of float
        Undamped natural frequencies [Hz].
    zeta : float
        Damping ratio assumed at every frequency [-].

    Returns
    -------
    numpy.ndarray
        V(f, ζ) [-], one value per frequency (1-d).
    """
    return np.atleast_1d(residual_vibration(seq, np.asarray(freqs_hz, dtype=float), zeta))


def insensitive_band(
    seq: ImpulseSequence, design_freq_hz: float, zeta: float = 0.0, v_tol: float = 0.05
) -> tuple[float, float] | None:
    """The connected frequency band around ``design_freq_hz`` where V <= ``v_tol``.

    Parameters
    ----------
    seq : ImpulseSequence
        The shaper.
    design_freq_hz : float
        Undamped natural frequency the band must contain [Hz], > 0.
    zeta : float
        Damping ratio [-].
    v_tol : float
        Tolerable residual vibration [-], in (0, 1).

    Returns
    -------
    tuple of float or None
        ``(low_hz, high_hz)``, or None when V > ``v_tol`` at the design frequency.
    """
    design_freq_hz = float(design_freq_hz)
    if not (math.isfinite(design_freq_hz) and design_freq_hz > 0):
        raise ValidationError(
            f"design_freq_hz = {design_freq_hz!r} must be > 0 Hz", field="design_freq_hz"
        )
    if not 0.0 < v_tol < 1.0:
        raise ValidationError(f"v_tol = {v_tol!r} must be in (0, 1)", field="v_tol")
    zeta = _check_zeta(zeta)
    limit = v_tol * (1.0 + _HUMP_SLACK)

    def excess(r: float) -> float:
        return float(residual_vibration(seq, r * design_freq_hz, zeta)) - limit

    if excess(1.0) > 0:
        return None
    up = 1.0 + _GRID_STEP * np.arange(1, int((_GRID_MAX - 1.0) / _GRID_STEP) + 1)
    down = 1.0 - _GRID_STEP * np.arange(1, int(1.0 / _GRID_STEP))
    edges = []
    for grid in (down, up):
        v = residual_vibration(seq, grid * design_freq_hz, zeta)
        bad = np.flatnonzero(v > limit)
        if bad.size == 0:  # never left the band on the grid: report the grid end
            edges.append(float(grid[-1]))
            continue
        k = int(bad[0])
        inside = 1.0 if k == 0 else float(grid[k - 1])
        edges.append(brentq(excess, inside, float(grid[k]), xtol=1e-12))
    low, high = sorted(edges)
    return low * design_freq_hz, high * design_freq_hz


def insensitivity(
    seq: ImpulseSequence, design_freq_hz: float, zeta: float = 0.0, v_tol: float = 0.05
) -> float:
    """Insensitivity: width of the V <= ``v_tol`` band over the design frequency [-].

    The normalised width ``(f_high - f_low) / f_design`` of the connected band
    around the design frequency, as the CRAWLAB toolbox and Singhose report it
    (e.g. 0.06 for ZV, 0.399 for EI at V_tol = 5 %, ζ = 0).

    Parameters
    ----------
    seq : ImpulseSequence
        The shaper.
    design_freq_hz : float
        Undamped natural frequency it was designed for [Hz].
    zeta : float
        Damping ratio [-].
    v_tol : float
        Tolerable residual vibration [-] (0.05 = 5 %).

    Returns
    -------
    float
        The normalised width [-]; 0 when V > ``v_tol`` at the design frequency.
    """
    band = insensitive_band(seq, design_freq_hz, zeta, v_tol)
    if band is None:
        return 0.0
    return (band[1] - band[0]) / float(design_freq_hz)
