"""One call for a free-response run: filter, log decrement with regimes, per-regime fits.

What ``lsctl analyze decrement`` prints and what shaper design reads from a run.
The signal is the accelerometer (``accel_v``) unless asked otherwise, else the
ground-truth tip position (``tip_m``); the base position, when recorded, splits
the two decay regimes (base moving / stopped).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from common.errors import ValidationError
from pipelines.decrement import log_decrement
from pipelines.design_shaper import MeasuredMode
from pipelines.filters import DEFAULT_CUTOFF_HZ, lowpass, sample_rate_from_time
from pipelines.fit import fit_regimes

__all__ = [
    "DESIGN_REGIMES",
    "FREE_RESPONSE_COLUMNS",
    "analyze_free_response",
    "check_design_regime",
    "design_regime",
    "measured_mode",
    "modes_from_run",
]

#: Columns a free response may be read from, in order of preference.
FREE_RESPONSE_COLUMNS = ("accel_v", "tip_m")

#: Which decay regime of a free response shaper design reads (:func:`design_regime`).
DESIGN_REGIMES = ("first", "primary")


def _finite(df: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in df.columns:
        return None
    x = df[name].to_numpy(dtype=float)
    return x if np.all(np.isfinite(x)) and np.ptp(x) > 0 else None


def analyze_free_response(
    df: pd.DataFrame,
    *,
    column: str | None = None,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    t_start_s: float | None = None,
) -> dict:
    """Log decrement and damped-sinusoid fits of a free response, as one JSON-ready dict.

    Parameters
    ----------
    df : pandas.DataFrame
        Samples with ``t_s`` [s] and ``accel_v`` [V] or ``tip_m`` [m]; ``base_m`` [m]
        optional (splits the regimes where the base stops).
    column : {"accel_v", "tip_m"}, optional
        Signal to analyse; default the first of :data:`FREE_RESPONSE_COLUMNS` present.
    cutoff_hz : float or None
        Zero-phase low-pass [Hz] (20 Hz as in the seed); None: none.
    t_start_s : float, optional
        Start of the free response [s]; default: where the reference (``ref_m``,
        else ``ref_raw_m``) last changes, if it moves at all (the residual
        vibration after a move), else the largest excursion.

    Returns
    -------
    dict
        docs/cli.md#decrement: ``{"damped_freq_hz", "zeta", "log_decrement",
        "cycles": [...]}`` (of the primary regime, the one with the most cycles)
        plus ``"regimes"`` (each with its ``"fit"``), ``"fit"`` (the primary
        regime's fit, or None), ``"primary_regime"``, ``"column"``, ``"detected_by"``.

    Raises
    ------
    ValidationError
        No usable column, or too few cycles.
    """
    if column is not None and column not in FREE_RESPONSE_COLUMNS:
        raise ValidationError(
            f"column {column!r} is not one of {', '.join(FREE_RESPONSE_COLUMNS)}", field="column"
        )
    candidates = (column,) if column else FREE_RESPONSE_COLUMNS
    name = next((c for c in candidates if _finite(df, c) is not None), None)
    if name is None or "t_s" not in df.columns:
        raise ValidationError(
            f"run has no usable free-response column ({', '.join(candidates)}) with t_s",
            field="column",
        )
    t = df["t_s"].to_numpy(dtype=float)
    x = _finite(df, name)
    if t_start_s is None:
        # a run whose reference moves (a move, a chirp) is free only once it stops
        for ref_name in ("ref_m", "ref_raw_m"):
            ref = _finite(df, ref_name)
            if ref is not None:
                changed = np.nonzero(np.abs(np.diff(ref)) > 1e-12 * max(1.0, np.ptp(ref)))[0]
                t_start_s = float(t[changed[-1] + 1])
                break
    base = _finite(df, "base_m")
    dec = log_decrement(t, x, cutoff_hz=cutoff_hz, base_m=base, t_start_s=t_start_s)
    if dec.detected_by == "none" and base is not None:
        # the base never settled within the record, or barely moved: try the envelope
        alt = log_decrement(t, x, cutoff_hz=cutoff_hz, t_start_s=t_start_s)
        dec = alt if alt.detected_by != "none" else dec
    xf = lowpass(x, sample_rate_from_time(t), cutoff_hz) if cutoff_hz is not None else x
    fits = fit_regimes(t, xf, dec, filtered_cutoff_hz=cutoff_hz)
    out = dec.to_dict()
    for regime, fit in zip(out["regimes"], fits, strict=True):
        regime["fit"] = fit.to_dict() if fit is not None else None
    out["fit"] = out["regimes"][dec.primary_regime]["fit"]
    out["column"] = name
    return out


def check_design_regime(which: str) -> None:
    """Raise :class:`ValidationError` unless ``which`` is one of :data:`DESIGN_REGIMES`."""
    if which not in DESIGN_REGIMES:
        raise ValidationError(
            f"regime {which!r} is not one of {', '.join(DESIGN_REGIMES)}", field="regime"
        )


def design_regime(result: dict, which: str = "first") -> dict:
    """The decay regime of a free response a shaper is designed for.

    With track friction a free response decays in two regimes (the seed's
    Figure 8): faster while the base still moves and the track damps the tip,
    then only the spring's own damping once stiction holds the base.

    Parameters
    ----------
    result : dict
        :func:`analyze_free_response`'s result.
    which : {"first", "primary"}
        ``first``: the regime the response starts in. That is the regime a move's
        residual vibration starts in, while the base settles under the controller,
        and its largest deflection (the vibration metric) falls in it; measure it
        with a displacement of the order of a move's residual. ``primary``: the
        one with the most cycles (usually the base held by stiction). With one
        regime both are it.

    Returns
    -------
    dict
        The regime: ``name``, ``damped_freq_hz`` [Hz], ``zeta`` [-], ``fit``, ...

    Raises
    ------
    ValidationError
        ``which`` is neither, or the regime has no finite f_d and ζ.
    """
    check_design_regime(which)
    regimes = result.get("regimes") or []
    if not regimes:
        raise ValidationError("the free response has no decay regime", field="regime")
    chosen = regimes[0] if which == "first" else regimes[result.get("primary_regime", 0)]
    f_hz, zeta = chosen.get("damped_freq_hz"), chosen.get("zeta")
    if f_hz is None or zeta is None or not (math.isfinite(f_hz) and math.isfinite(zeta)):
        raise ValidationError(
            f"the free response's {chosen.get('name', which)} regime gave no frequency and damping",
            field="damped_freq_hz",
        )
    return chosen


def measured_mode(
    result: dict, source: str = "", min_freq_tol: float = 0.02, regime: str = "first"
) -> MeasuredMode:
    """The mode shaper design takes from :func:`analyze_free_response`'s result.

    f_d and ζ of the :func:`design_regime` ``regime``; the frequency uncertainty
    is three times its fit's 1-σ, or the spread of the cycle periods, at least
    ``min_freq_tol``.
    """
    chosen = design_regime(result, regime)
    fd, zeta = float(chosen["damped_freq_hz"]), float(chosen["zeta"])
    tol = min_freq_tol
    fit = chosen.get("fit")
    if fit and fit.get("damped_freq_hz_std"):
        tol = max(tol, 3 * fit["damped_freq_hz_std"] / fd)
    return MeasuredMode(fd, max(zeta, 0.0), float(min(tol, 0.4)), source)


def modes_from_run(
    df: pd.DataFrame,
    source: str = "",
    *,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    regime: str = "first",
) -> list[MeasuredMode]:
    """The modes a run identifies, for shaper design.

    A free response gives one mode (:func:`measured_mode` of its ``regime``); a run without one (a
    chirp) gives the resonance peaks of its frequency response from the reference
    to the tip (:func:`pipelines.freqresp.pick_modes`, ±5 % uncertainty: a peak
    of a closed-loop response is only near the mode).

    Raises
    ------
    ValidationError
        Neither a free response nor a usable frequency response.
    """
    check_design_regime(regime)
    try:
        return [
            measured_mode(analyze_free_response(df, cutoff_hz=cutoff_hz), source, regime=regime)
        ]
    except ValidationError as free_err:
        from pipelines.freqresp import frequency_response, pick_modes

        try:
            fr = frequency_response(df, outputs=("accel_v", "tip_m", "base_m"))
        except ValidationError:
            raise free_err from None
        modes = [
            MeasuredMode(m["damped_freq_hz"], m["zeta"], 0.05, source)
            for m in pick_modes(fr)
            if math.isfinite(m["damped_freq_hz"]) and math.isfinite(m["zeta"])
        ]
        if not modes:
            raise ValidationError(
                f"{source or 'run'}: no free response and no resonance peak in its "
                f"frequency response ({free_err.message})",
                field="run",
            ) from free_err
        return modes
