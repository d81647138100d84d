"""PNG plots of the vibration report (matplotlib, Agg backend: no display needed).

Each function draws one figure to one file and returns its path. Series are
``(label, DataFrame)`` pairs of run samples (``t_s``, ``ref_raw_m``, ``ref_m``,
``base_m``, ``tip_m``); lengths in mm where they are small.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipelines.mpl_backend import label_axes as _label
from pipelines.mpl_backend import pyplot as _pyplot
from pipelines.mpl_backend import save_figure as _save

__all__ = [
    "plot_frequency_sensitivity",
    "plot_positions",
    "plot_tip_deflection",
    "plot_tip_mass_sensitivity",
]

Series = list[tuple[str, pd.DataFrame]]


def _finite(df: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in df.columns:
        return None
    x = df[name].to_numpy(dtype=float)
    return x if np.all(np.isfinite(x)) else None


def plot_positions(series: Series, path: str | Path) -> Path:
    """Reference (profile and shaped) and measured base position [m] versus time [s]
    (the seed's Figures 10 and 12)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, df in series:
        t = df["t_s"].to_numpy(dtype=float)
        line = ax.plot(t, df["base_m"], label=f"{label}: base (measured)")[0]
        ref = _finite(df, "ref_m")
        if ref is not None:
            ax.plot(t, ref, ls="--", color=line.get_color(), label=f"{label}: reference")
    raw = _finite(series[0][1], "ref_raw_m")
    if raw is not None:
        ax.plot(series[0][1]["t_s"], raw, color="k", lw=0.8, ls=":", label="desired (profile)")
    _label(ax, "time [s]", "position [m]", "Desired and measured position")
    return _save(fig, path)


#: Time shown before the references' arrival on the tip-deflection plot [s].
DEFLECTION_LEAD_S = 1.0


def plot_tip_deflection(
    series: list[tuple[str, np.ndarray, np.ndarray, str]], path: str | Path
) -> Path:
    """Tip deflection past the final position [mm] of shaped and unshaped runs on one
    axis (the seed's Figures 11 and 13 overlaid).

    ``series``: ``(label, t_s, deflection_m, source)`` with ``t_s`` the time from the
    run's own reference arrival [s] (0: where the residual vibration is measured) and
    ``deflection_m`` in the direction of the move [m]
    (:func:`pipelines.report.aligned_deflection`); ``source`` says where it came from
    (``"ground truth"`` or ``"accelerometer"``). The vertical axis is scaled to what
    follows the arrival; the plot starts :data:`DEFLECTION_LEAD_S` before it.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    span, t_end = 0.0, 0.0
    for label, t, x, source in series:
        t, x = np.asarray(t, dtype=float), np.asarray(x, dtype=float)
        ax.plot(t, 1000 * x, label=f"{label} ({source})")
        after = x[t >= 0]
        if after.size:
            span = max(span, float(np.max(np.abs(after))))
        t_end = max(t_end, float(t[-1]) if t.size else 0.0)
    if span > 0:
        ax.set_ylim(-1500 * span, 1500 * span)
    ax.set_xlim(-DEFLECTION_LEAD_S, max(t_end, 0.1))
    ax.axvline(0.0, color="k", ls=":", lw=1, label="reference arrived")
    ax.axhline(0.0, color="k", lw=0.8)
    _label(
        ax,
        "time from the reference's arrival [s]",
        "tip past the final position [mm]",
        "Tip deflection: shaped vs unshaped (same direction, aligned at arrival)",
    )
    return _save(fig, path)


def plot_tip_mass_sensitivity(
    sens: dict, path: str | Path, measured: list[tuple[float, float]] | None = None
) -> Path:
    """Vibration [% of unshaped] versus tip mass [kg] (the seed's Figure 15).

    ``sens`` as :func:`pipelines.sensitivity.tip_mass_sensitivity` returns;
    ``measured``: optional ``(tip_mass_kg, vibration_pct)`` points from runs.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(sens["tip_mass_kg"], sens["vibration_pct"], "r", lw=2, label="model")
    if measured:
        m, v = zip(*measured, strict=True)
        ax.plot(m, v, "bx", ms=10, mew=3, label="run")
    ax.axvline(sens["nominal_tip_mass_kg"], color="k", ls=":", lw=1)
    _label(
        ax,
        "tip mass m_t [kg]",
        "vibration [% of unshaped]",
        "Vibration sensitivity to tip (load) mass",
    )
    return _save(fig, path)


def plot_frequency_sensitivity(fsens: dict, path: str | Path) -> Path:
    """The shaper's residual vibration V [%] versus mode frequency [Hz], per ζ, with its
    design modes marked (``fsens`` from :func:`pipelines.sensitivity.frequency_sensitivity`)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for curve in fsens["curves"]:
        ax.plot(fsens["freq_hz"], curve["v_pct"], label=f"ζ = {curve['zeta']:.3g}")
    for mode in fsens["modes"]:
        ax.axvline(mode["freq_hz"], color="k", ls=":", lw=1)
    ax.axhline(5.0, color="r", ls="--", lw=1, label="5 %")
    _label(
        ax,
        "mode frequency [Hz]",
        "residual vibration V [%]",
        f"Shaper sensitivity (duration {1000 * fsens['duration_s']:.0f} ms)",
    )
    return _save(fig, path)
