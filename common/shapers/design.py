"""From modes (a :class:`~common.schemas.ShaperFile`) to one impulse sequence.

Each mode is designed with its method from :data:`~common.shapers.methods.METHODS`;
several modes are convolved (the seed's ZV ⊗ ZVD, eq. 8). :func:`validate_shaper`
is what a target runs before it accepts a shaper: everything it must refuse
raises :class:`~common.errors.ValidationError` naming the field.
"""

from __future__ import annotations

import math

import numpy as np

from common.errors import ValidationError
from common.schemas import ModeSpec, ShaperFile
from common.shapers.impulses import ImpulseSequence, convolve
from common.shapers.methods import (
    CUSTOM_SUM_TOL,
    DEFAULT_V_TOL,
    METHODS,
    custom,
)
from common.shapers.sensitivity import insensitivity, residual_vibration
from common.shapers.si import SI_DEFAULT_HALF_WIDTH, si

__all__ = [
    "CUSTOM_SUM_TOL",
    "MAX_DURATION_S",
    "design_mode",
    "design_shaper",
    "mode_band_hz",
    "mode_freq_hz",
    "shaper_summary",
    "validate_shaper",
]

#: Longest shaper a target accepts [s] (a delay line of this many seconds).
MAX_DURATION_S = 30.0


def mode_freq_hz(mode: ModeSpec) -> float | None:
    """Undamped natural frequency a mode targets [Hz]; None for custom impulses without one.

    ``si`` modes report the centre of their band.
    """
    if mode.method == "custom" and mode.freq_hz is None and mode.damped_freq_hz is None:
        return None
    return mode.natural_freq_hz


def mode_band_hz(mode: ModeSpec) -> tuple[float, float]:
    """The band an ``si`` mode covers [Hz]: ``band_hz``, else its frequency ± 10 %."""
    if mode.band_hz is not None:
        return float(mode.band_hz[0]), float(mode.band_hz[1])
    f = mode.natural_freq_hz
    return f * (1 - SI_DEFAULT_HALF_WIDTH), f * (1 + SI_DEFAULT_HALF_WIDTH)


def _custom(mode: ModeSpec) -> ImpulseSequence:
    if mode.v_tol is not None:
        raise ValidationError("v_tol does not apply to method 'custom'", field="v_tol")
    impulses = mode.impulses or []
    return custom([i.time_s for i in impulses], [i.amplitude for i in impulses])


def design_mode(mode: ModeSpec, field: str = "mode") -> ImpulseSequence:
    """Impulses for one mode.

    Parameters
    ----------
    mode : ModeSpec
        Method, frequency (``freq_hz`` or ``damped_freq_hz`` [Hz]), ``zeta`` [-],
        and ``v_tol`` / ``band_hz`` / ``impulses`` where the method takes them.
    field : str
        Prefix for error fields (``"modes.0"``).

    Returns
    -------
    ImpulseSequence
        Times from 0 [s], amplitudes summing to 1.

    Raises
    ------
    ValidationError
        An input out of its method's range (the field and bound named).
    """
    try:
        if mode.method == "custom":
            return _custom(mode)
        if mode.method == "si":
            return si(mode_band_hz(mode), mode.zeta, mode.v_tol)
        # the method checks its inputs against its row of METHODS
        return METHODS[mode.method].design(mode.natural_freq_hz, mode.zeta, mode.v_tol)  # type: ignore[misc]
    except ValidationError as err:
        sub = f"{field}.{err.field}" if err.field else field
        raise ValidationError(f"{sub}: {err.message}", field=sub) from err


def design_shaper(shaper: ShaperFile) -> ImpulseSequence:
    """The shaper of a file: its modes designed and convolved (in file order).

    Parameters
    ----------
    shaper : ShaperFile
        The validated file.

    Returns
    -------
    ImpulseSequence
        The multi-mode impulse sequence [s].
    """
    return convolve(*(design_mode(m, f"modes.{i}") for i, m in enumerate(shaper.modes)))


def validate_shaper(shaper: ShaperFile, sample_rate_hz: float | None = None) -> ImpulseSequence:
    """Design and check a shaper the way a target does before accepting it.

    Refused: any mode out of its method's range, a custom shaper whose amplitudes
    do not sum to 1 within :data:`CUSTOM_SUM_TOL` or that does not start at 0, a
    shaper longer than :data:`MAX_DURATION_S`, residual vibration of the
    convolved shaper at a designed mode above that mode's bound (1e-6, or
    ``v_tol`` for the EI family), and, given the loop rate, a mode at or above
    its Nyquist frequency.

    Parameters
    ----------
    shaper : ShaperFile
        The file to deploy.
    sample_rate_hz : float, optional
        Loop rate the shaper will run at [Hz].

    Returns
    -------
    ImpulseSequence
        The designed sequence (what the target will run).

    Raises
    ------
    ValidationError
        The first problem found, naming its field.
    """
    if not isinstance(shaper, ShaperFile):
        raise ValidationError(f"expected a ShaperFile, got {type(shaper).__name__}", field="kind")
    seq = design_shaper(shaper)
    if not math.isclose(seq.amplitude_sum, 1.0, abs_tol=CUSTOM_SUM_TOL):
        raise ValidationError(
            f"shaper amplitudes sum to {seq.amplitude_sum!r}, not 1", field="modes"
        )
    if seq.duration_s > MAX_DURATION_S:
        raise ValidationError(
            f"shaper duration {seq.duration_s:.3f} s exceeds {MAX_DURATION_S} s",
            field="modes",
        )
    nyquist_hz = None if sample_rate_hz is None else 0.5 * float(sample_rate_hz)
    for i, mode in enumerate(shaper.modes):
        f = mode_freq_hz(mode)
        if nyquist_hz is not None and f is not None:
            top = mode_band_hz(mode)[1] if mode.method == "si" else f
            if top >= nyquist_hz:
                raise ValidationError(
                    f"modes.{i}: frequency {top:g} Hz is at or above the Nyquist "
                    f"frequency {nyquist_hz:g} Hz of a {sample_rate_hz:g} Hz loop",
                    field=f"modes.{i}.freq_hz",
                )
        if mode.method in ("custom", "si"):
            continue
        takes_v_tol = METHODS[mode.method].takes_v_tol
        bound = (mode.v_tol or DEFAULT_V_TOL) * (1 + 1e-6) if takes_v_tol else 1e-6
        v = float(residual_vibration(seq, f, mode.zeta))
        if v > bound:  # another mode's (negative) shaper amplifies this frequency
            raise ValidationError(
                f"the convolved shaper leaves residual vibration {v:.3g} at modes.{i}, "
                f"above {bound:.3g}",
                field=f"modes.{i}",
            )
    return seq


def shaper_summary(shaper: ShaperFile, n_points: int = 301) -> dict:
    """JSON-ready description: impulses, per-mode V and insensitivity, and sensitivity curves.

    Parameters
    ----------
    shaper : ShaperFile
        The shaper.
    n_points : int
        Points of each sensitivity curve, from 0 to 2.5 x the highest mode frequency.

    Returns
    -------
    dict
        ``{"impulses", "duration_s", "modes": [{"method", "freq_hz", "damped_freq_hz",
        "zeta", "v_at_mode", "insensitivity_5pct"}], "sensitivity": {"freq_hz": [...],
        "curves": [{"zeta", "v": [...]}]}}``.
    """
    seq = design_shaper(shaper)
    out = seq.to_dict()
    modes = []
    for mode in shaper.modes:
        f = mode_freq_hz(mode)
        row = {"method": mode.method, "freq_hz": f, "damped_freq_hz": None, "zeta": mode.zeta}
        row.update({"v_at_mode": None, "insensitivity_5pct": None})
        if f is not None:
            row["damped_freq_hz"] = mode.damped_from_natural(f, mode.zeta)
            row["v_at_mode"] = float(residual_vibration(seq, f, mode.zeta))
            row["insensitivity_5pct"] = insensitivity(seq, f, mode.zeta, 0.05)
        modes.append(row)
    out["modes"] = modes
    known = [m["freq_hz"] for m in modes if m["freq_hz"] is not None]
    # Without a mode frequency (custom impulses only): up to 5 / duration.
    f_max = 2.5 * max(known) if known else 5.0 / max(seq.duration_s, 1e-3)
    freqs = np.linspace(0.0, f_max, int(n_points))
    zetas = sorted({m["zeta"] for m in modes})
    out["sensitivity"] = {
        "freq_hz": freqs.tolist(),
        "curves": [{"zeta": z, "v": residual_vibration(seq, freqs, z).tolist()} for z in zetas],
    }
    return out
