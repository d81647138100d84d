"""PNG plots of the vibration report (matplotlib, Agg backend: no display needed).

Each function draws one figure to one file and returns its path. Series are
``(label, DataFrame)`` pairs of run samples (``t_s``, ``ref_raw_m``, ``ref_m``,
``base_m``, ``tip_m``); lengths in mm where they are small.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipelines.figures import pyplot as _pyplot
from pipelines.figures import save_figure as _save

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
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position [m]")
    ax.set_title("Desired and measured position")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def plot_tip_deflection(
    series: list[tuple[str, np.ndarray, np.ndarray, str, float]], path: str | Path
) -> Path:
    """Tip deflection past the final position [mm] versus time [s] (Figures 11 and 13).

    ``series``: ``(label, t_s, deflection_m, source, t_arrival_s)``, ``source`` naming
    where it came from (``"ground truth"`` or ``"accelerometer"``), ``t_arrival_s``
    when the reference arrived (the vertical axis is scaled to what follows it).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    span = 0.0
    for label, t, x, source, t_arrive in series:
        x = np.asarray(x)
        line = ax.plot(t, 1000 * x, label=f"{label} ({source})")[0]
        ax.axvline(t_arrive, color=line.get_color(), ls=":", lw=1)
        after = x[np.asarray(t) >= t_arrive]
        if after.size:
            span = max(span, float(np.max(np.abs(after))))
    if span > 0:
        ax.set_ylim(-1500 * span, 1500 * span)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tip position - final [mm]")
    ax.set_title("Tip deflection after the reference arrives (dotted): shaped vs unshaped")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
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
    ax.set_xlabel("tip mass m_t [kg]")
    ax.set_ylabel("vibration [% of unshaped]")
    ax.set_title("Vibration sensitivity to tip (load) mass")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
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
    ax.set_xlabel("mode frequency [Hz]")
    ax.set_ylabel("residual vibration V [%]")
    ax.set_title(f"Shaper sensitivity (duration {1000 * fsens['duration_s']:.0f} ms)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)
