"""Specified-insensitivity (SI) shapers: the shortest positive shaper with V <= V_tol
over a given frequency band (Singhose, Seering & Singer 1996).

Solved with SLSQP: minimise the last impulse time subject to V(ω_j, ζ) <= V_tol on
a grid over the band, amplitudes >= 0 summing to 1. The start is the shortest
member of the ZV / EI / 2-hump / 3-hump EI / ZV^n family whose band, after a time
scaling, covers the requested one (V(ω) of a time-scaled shaper is V at the
scaled frequency, so this start is feasible); if the optimiser's answer fails a
dense check, that feasible start is returned instead, so the result always
covers the band.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.optimize import minimize

from common.errors import ValidationError
from common.shapers.impulses import ImpulseSequence, convolve
from common.shapers.methods import DEFAULT_V_TOL, METHODS, ei, three_hump_ei, two_hump_ei, zv
from common.shapers.sensitivity import insensitive_band, residual_vibration

__all__ = ["SI_DEFAULT_HALF_WIDTH", "si"]

#: Band of an SI mode given by one frequency: that frequency ± 10 %.
SI_DEFAULT_HALF_WIDTH = 0.10

_GRID_POINTS = 160
_MARGIN = 2e-3  # the optimiser aims at V_tol (1 - margin) so the dense check passes
_CHECK_POINTS = 4001
_MAX_BAND_RATIO = 3.0
_MERGE_GAP = 1e-5  # gaps shorter than this fraction of the start's duration are closed


def _candidates(zeta: float, v_tol: float):
    """Feasible-start shapers designed at 1 Hz, shortest first (scaled later)."""
    f = 1.0
    yield zv(f, zeta)
    yield ei(f, zeta, v_tol)
    yield two_hump_ei(f, zeta, v_tol)
    if zeta <= METHODS["3hump-ei"].zeta_max:  # its solution is not continuous beyond
        yield three_hump_ei(f, zeta, v_tol)
    base = zv(f, zeta)
    seq = convolve(base, base, base, base)
    for _ in range(8):  # up to ZV^12: covers high/low = 3 at V_tol = 5 %
        seq = convolve(seq, base)
        yield seq


def _scaled_start(lo: float, hi: float, zeta: float, v_tol: float):
    """First candidates (time-scaled) whose V <= v_tol band covers [lo, hi] (Hz)."""
    found = []
    for seq in _candidates(zeta, v_tol):
        band = insensitive_band(seq, 1.0, zeta, v_tol)
        if band is None:
            continue
        b1, b2 = band
        if b2 / b1 < hi / lo:
            continue
        # V of seq scaled in time by s at f equals V of seq at f s: choose s so the
        # scaled band [b1/s, b2/s] sits in the middle (in log) of the allowed range.
        s = math.sqrt((b1 / lo) * (b2 / hi))
        found.append(seq.scaled_in_time(s))
        if len(found) == 2:
            break
    return found


def _optimise(start: ImpulseSequence, lo: float, hi: float, zeta: float, v_tol: float):
    n = start.n_impulses
    grid = np.linspace(lo, hi, _GRID_POINTS)
    w = 2 * np.pi * grid[:, None]
    wd = w * math.sqrt(1 - zeta * zeta)
    target = (v_tol * (1 - _MARGIN)) ** 2
    scale = start.duration_s  # keep the unknowns O(1)

    def split(x):
        a = x[:n]
        t = np.concatenate(([0.0], np.cumsum(x[n:]))) * scale
        return a, t

    def v2(x):
        a, t = split(x)
        decay = np.exp(zeta * w * (t - t[-1]))
        c = (a * decay * np.cos(wd * t)).sum(axis=1)
        s = (a * decay * np.sin(wd * t)).sum(axis=1)
        return c * c + s * s

    x0 = np.concatenate((start.amplitudes, np.diff(start.times_s) / scale))
    constraints = [
        {"type": "eq", "fun": lambda x: x[:n].sum() - 1.0},
        {"type": "ineq", "fun": lambda x: target - v2(x)},
    ]
    bounds = [(0.0, 1.0)] * n + [(0.0, 2.0)] * (n - 1)
    res = minimize(
        lambda x: x[n:].sum(),
        x0,
        jac=lambda x: np.concatenate((np.zeros(n), np.ones(n - 1))),
        method="SLSQP",
        bounds=bounds,
        constraints=constraints,
        options={"maxiter": 300, "ftol": 1e-12},
    )
    x = res.x.copy()
    x[n:][x[n:] < _MERGE_GAP] = 0.0  # impulses the optimiser pushed together become one
    a, t = split(x)
    a = np.clip(a, 0.0, None)
    return ImpulseSequence(t, a / a.sum())


def _covers(seq: ImpulseSequence, lo: float, hi: float, zeta: float, v_tol: float) -> bool:
    f = np.linspace(lo, hi, _CHECK_POINTS)
    return bool(np.all(residual_vibration(seq, f, zeta) <= v_tol * (1 + 1e-9)))


@lru_cache(maxsize=128)
def _si_cached(lo: float, hi: float, zeta: float, v_tol: float) -> ImpulseSequence:
    starts = _scaled_start(lo, hi, zeta, v_tol)
    if not starts:
        raise ValidationError(
            f"band_hz [{lo}, {hi}] is too wide for an SI shaper at v_tol {v_tol}",
            field="band_hz",
        )
    best = starts[0]
    for start in starts:
        cand = _optimise(start, lo, hi, zeta, v_tol)
        if _covers(cand, lo, hi, zeta, v_tol) and cand.duration_s < best.duration_s:
            best = cand
    return best


def si(
    band_hz: tuple[float, float], zeta: float = 0.0, v_tol: float | None = None
) -> ImpulseSequence:
    """Specified-insensitivity shaper: shortest positive shaper with V <= v_tol on a band.

    Parameters
    ----------
    band_hz : (float, float)
        ``(low, high)`` undamped natural frequencies [Hz], 0 < low < high,
        high / low <= 3.
    zeta : float
        Damping ratio assumed across the band [-], in [0, 0.3].
    v_tol : float, optional
        Tolerable vibration over the band [-] (default :data:`DEFAULT_V_TOL`).

    Returns
    -------
    ImpulseSequence
        Positive impulses, amplitudes summing to 1, V(f, ζ) <= v_tol for every
        f in the band (checked on a 4001-point grid).

    Raises
    ------
    ValidationError
        Bad band, ζ or v_tol (naming the field and the bound).
    """
    try:
        lo, hi = (float(band_hz[0]), float(band_hz[1]))
    except (TypeError, ValueError, IndexError) as err:
        raise ValidationError("band_hz must be [low, high] in Hz", field="band_hz") from err
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValidationError(f"band_hz [{lo}, {hi}] must satisfy 0 < low < high", field="band_hz")
    if hi / lo > _MAX_BAND_RATIO:
        raise ValidationError(
            f"band_hz [{lo}, {hi}]: high/low = {hi / lo:.3g} exceeds {_MAX_BAND_RATIO}",
            field="band_hz",
        )
    info = METHODS["si"]
    zeta = float(zeta)
    if not (math.isfinite(zeta) and 0.0 <= zeta <= info.zeta_max):
        raise ValidationError(
            f"zeta = {zeta!r} is out of range for si: must be in [0, {info.zeta_max}]",
            field="zeta",
        )
    v = DEFAULT_V_TOL if v_tol is None else float(v_tol)
    vlo, vhi = info.v_tol_range  # type: ignore[misc]
    if not (math.isfinite(v) and vlo <= v <= vhi):
        raise ValidationError(
            f"v_tol = {v!r} is out of range for si: must be in [{vlo}, {vhi}]", field="v_tol"
        )
    # Solve at a normalised centre so the cache serves any frequency scale.
    centre = math.sqrt(lo * hi)
    seq = _si_cached(lo / centre, hi / centre, zeta, v)
    return seq.scaled_in_time(1.0 / centre)
