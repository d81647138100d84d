"""PNG plots of a controller design: z-plane root locus, loop Bode with margins, responses.

The root locus is the seed's Figure 5: the unit circle, open-loop poles 'x',
zeros 'o' and the chosen closed-loop poles '+', with a second panel zoomed on
z = 1 where the slow poles of a 1 kHz loop live. Matplotlib with the Agg backend.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.controllers import DiscreteTF
from common.design import DesignReport, Margins, RootLocus, loop_response, predict_move
from common.models import PlantParams, StateSpaceModel, simulate_closed_loop
from pipelines.mpl_backend import pyplot as _pyplot
from pipelines.mpl_backend import save_figure as _save

__all__ = [
    "plot_bode",
    "plot_controller_locus",
    "plot_responses",
    "plot_root_locus",
    "write_design_plots",
]


def _locus_panel(ax, locus: RootLocus, chosen: np.ndarray, limits=None) -> None:
    th = np.linspace(0, 2 * math.pi, 721)
    ax.plot(np.cos(th), np.sin(th), color="0.6", lw=0.8, ls="--")
    for j in range(locus.poles_z.shape[1]):
        ax.plot(locus.poles_z[:, j].real, locus.poles_z[:, j].imag, color="C0", lw=1.2)
    ax.plot(locus.open_loop_poles_z.real, locus.open_loop_poles_z.imag, "x", color="k", ms=9, mew=2)
    ax.plot(
        locus.open_loop_zeros_z.real,
        locus.open_loop_zeros_z.imag,
        "o",
        mfc="none",
        mec="k",
        ms=8,
        mew=1.5,
    )
    ax.plot(chosen.real, chosen.imag, "+", color="r", ms=14, mew=2.5)
    ax.axhline(0, color="0.8", lw=0.5)
    ax.axvline(0, color="0.8", lw=0.5)
    if limits is not None:
        (x0, x1), (y0, y1) = limits
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    else:
        ax.set_xlim(-1.1, 1.1)
        ax.set_ylim(-1.1, 1.1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("Re z")
    ax.set_ylabel("Im z")
    ax.grid(True, alpha=0.3)


def plot_root_locus(
    locus: RootLocus, chosen_z: np.ndarray, path: str | Path, *, gain: float | None = None
) -> Path:
    """z-plane root locus with the unit circle, 'x' poles, 'o' zeros, '+' chosen poles.

    Parameters
    ----------
    locus : RootLocus
    chosen_z : array_like of complex
        The closed-loop poles of the chosen gain (marked '+').
    path : path
        PNG to write.
    gain : float, optional
        The chosen gain, for the title.
    """
    return _save(_root_locus_figure(locus, chosen_z, gain), path)


def _root_locus_figure(locus: RootLocus, chosen_z: np.ndarray, gain: float | None):
    plt = _pyplot()
    chosen = np.asarray(chosen_z, dtype=complex)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    _locus_panel(axes[0], locus, chosen)
    slow = chosen[np.abs(chosen - 1.0) < 0.2]
    span = max(0.01, 1.6 * float(np.max(np.abs(slow - 1.0)))) if slow.size else 0.05
    _locus_panel(axes[1], locus, chosen, ((1 - span, 1 + 0.4 * span), (-0.7 * span, 0.7 * span)))
    num = np.trim_zeros(np.array(locus.shape.num), "f")
    title = "root locus, z-plane"
    if gain is not None:
        title += f": K = {gain:.6g}, C₀(z) zeros {np.round(np.roots(num), 5).tolist()}"
    axes[0].set_title(title, fontsize=9)
    axes[1].set_title("zoom near z = 1 ('+': closed-loop poles)", fontsize=9)
    return fig


def plot_controller_locus(
    params: PlantParams, controller: DiscreteTF, path: str | Path
) -> tuple[Path, RootLocus, np.ndarray]:
    """Root locus of a given controller's shape with its own closed-loop poles marked.

    Table 1's mass–damper with eq. (2) reproduces the seed's Figure 5.

    Returns
    -------
    (Path, RootLocus, numpy.ndarray)
        The PNG, the locus data and the closed-loop poles at the controller's gain.
    """
    from common.design import root_locus
    from common.models import plant_discrete

    plant_d = plant_discrete(params, controller.sample_rate_hz)
    locus = root_locus(plant_d, controller)
    gain = float(np.trim_zeros(np.array(controller.num), "f")[0])
    chosen = locus.poles_at(gain)
    return plot_root_locus(locus, chosen, path, gain=gain), locus, chosen


def plot_bode(
    plant_d: StateSpaceModel, controller: DiscreteTF, margins: Margins, path: str | Path
) -> Path:
    """Bode plot of L(e^{jωT}) = C G up to the Nyquist frequency, margins marked."""
    plt = _pyplot()
    nyquist = math.pi / plant_d.dt_s  # type: ignore[operator]
    w = np.geomspace(0.1, 0.999 * nyquist, 4000)  # at Nyquist itself the phase is ±180°
    resp = loop_response(plant_d, controller, w)
    mag_db = 20 * np.log10(np.abs(resp))
    phase = np.degrees(np.unwrap(np.angle(resp)))
    if phase[0] > 0:  # start on the branch between −360° and 0°
        phase -= 360.0
    hz = w / (2 * math.pi)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax1.semilogx(hz, mag_db, "C0")
    ax1.axhline(0, color="k", lw=0.8)
    ax2.semilogx(hz, phase, "C0")
    ax2.axhline(-180, color="k", lw=0.8)
    if math.isfinite(margins.gain_crossover_rad_s):
        f = margins.gain_crossover_rad_s / (2 * math.pi)
        ax1.axvline(f, color="C2", ls=":")
        ax2.axvline(f, color="C2", ls=":")
        ax2.annotate(
            f"PM {margins.phase_margin_deg:.1f}° at {f:.3g} Hz",
            (f, -180 + margins.phase_margin_deg),
            color="C2",
            fontsize=9,
        )
    if math.isfinite(margins.phase_crossover_rad_s):
        f = margins.phase_crossover_rad_s / (2 * math.pi)
        ax1.axvline(f, color="C3", ls=":")
        ax1.annotate(
            f"GM {margins.gain_margin_db:.1f} dB at {f:.3g} Hz",
            (f, -margins.gain_margin_db),
            color="C3",
            fontsize=9,
        )
    ax1.set_ylabel("|L| [dB]")
    ax2.set_ylabel("∠L [deg]")
    ax2.set_xlabel("frequency [Hz]")
    ax1.set_title("loop gain C(z) G(z) on the unit circle", fontsize=9)
    for a in (ax1, ax2):
        a.grid(True, which="both", alpha=0.3)
    return _save(fig, path)


def plot_responses(
    params: PlantParams,
    controller: DiscreteTF,
    path: str | Path,
    *,
    move_m: float = 1.0,
    velocity_m_s: float = 1.0,
    output_limit_v: float = 10.0,
    duration_s: float = 3.0,
) -> Path:
    """Closed-loop unit-step (left) and ramp-move (right) responses: positions and voltage."""
    plt = _pyplot()
    rate = controller.sample_rate_hz
    n = round(duration_s * rate)
    step = simulate_closed_loop(params, controller, np.ones(n))
    ramp = predict_move(params, controller, move_m, velocity_m_s)
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex="col")
    for col, (resp, ref, title) in enumerate(
        (
            (step, np.ones(n), "unit step"),
            (ramp, ramp.ref_m, f"ramp {move_m:g} m at {velocity_m_s:g} m/s"),
        )
    ):
        ax = axes[0, col]
        ax.plot(resp.t_s, ref, "k:", label="reference")
        ax.plot(resp.t_s, resp.base_m, "r", label="base")
        if not np.array_equal(resp.tip_m, resp.base_m):
            ax.plot(resp.t_s, resp.tip_m, "b--", label="tip")
        ax.set_ylabel("position [m]")
        ax.set_title(f"closed loop, {title}", fontsize=9)
        ax.legend(fontsize=8)
        ax = axes[1, col]
        ax.plot(resp.t_s, resp.u_v, "m")
        for s in (-1, 1):
            ax.axhline(s * output_limit_v, color="k", ls="--", lw=0.8)
        ax.set_ylabel("u [V] (linear, unsaturated)")
        ax.set_xlabel("time [s]")
        for a in axes[:, col]:
            a.grid(True, alpha=0.3)
    return _save(fig, path)


def write_design_plots(report: DesignReport, out_dir: str | Path) -> dict[str, str]:
    """Root locus, Bode and responses of a design into ``out_dir``; ``{name: path}``."""
    from common.design import root_locus
    from common.models import plant_discrete

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plant_d = plant_discrete(report.params, report.request.sample_rate_hz)
    ctrl = report.controller
    gain = float(np.trim_zeros(np.array(ctrl.num), "f")[0])
    locus = root_locus(plant_d, ctrl)
    paths = {
        "root_locus": plot_root_locus(
            locus, np.array(report.placement.closed_loop_z), out / "root_locus.png", gain=gain
        ),
        "bode": plot_bode(plant_d, ctrl, report.margins, out / "bode.png"),
        "responses": plot_responses(
            report.params,
            ctrl,
            out / "responses.png",
            move_m=report.request.move_m,
            velocity_m_s=report.request.velocity_m_s,
            output_limit_v=report.controller_file.output_limit_v,
        ),
    }
    return {k: str(v) for k, v in paths.items()}
