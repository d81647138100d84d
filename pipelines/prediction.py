"""Prediction vs measurement: the model's response to a run's reference beside the run.

The seed's Figures 5 and 7: given a recorded run and the controller and plant it
used (from the run's metadata by default), simulate the linear model's closed
loop with the run's recorded reference ``ref_m`` and overlay the predicted base
position, command voltage and tip deflection (tip − base) on the measured ones,
with the error (RMS and max).

The simulation steps the ZOH-discrete plant and the controller sample by sample
in the order the target's loop uses (read y[k], u[k] = C(z)(r[k] − y[k]), apply
u[k] for one period), from rest at the run's first measured base position. By
default the sensor is ideal and the output is clamped at the controller's
``output_limit_v`` (the amplifier's saturation; a linear run never reaches it), so
it is the appendix's ``lsim(SYScl, yd, t)``. With ``encoder_resolution_m`` the
loop sees ``floor(y / res) · res`` as a quadrature counter does, which is how the
simulated stage measures, and its prediction of a linear sim run is exact to
rounding.

Measured tip deflection needs ground truth (``tip_m`` and ``base_true_m``, the
simulator's); on hardware it is absent and only the prediction is drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from common.controllers import ControllerStepper, DiscreteTF
from common.errors import ValidationError
from common.models import FlexibleParams, PlantParams, PlantStepper, params_from_plant
from common.schemas import ControllerFile, PlantFile, load_document
from pipelines.io import RunData, load_any

__all__ = ["Prediction", "plot_prediction", "predict_run", "simulate_run"]

_SIGNALS = ("base_m", "u_v", "deflection_m")


@dataclass(frozen=True, eq=False)
class Prediction:
    """Predicted and measured signals of one run, and their errors.

    Attributes
    ----------
    t_s, ref_m : numpy.ndarray
        Sample times [s] and the reference the run's loop used [m].
    measured, predicted : dict of str to numpy.ndarray
        ``base_m`` [m], ``u_v`` [V], ``deflection_m`` (tip − base) [m]; the measured
        deflection is absent when the run has no ground truth.
    errors : dict
        Per signal ``{"rms", "max"}`` of predicted − measured (SI units of the signal).
    plant_name, controller_name : str
    tip_mass_kg : float or None
        The tip mass the model used (flexible model).
    sources : dict of str
        Where the plant and controller came from (``run metadata`` or a file).
    encoder_resolution_m : float or None
        The quantisation the prediction modelled (None: ideal sensor).
    """

    t_s: np.ndarray
    ref_m: np.ndarray
    measured: dict[str, np.ndarray]
    predicted: dict[str, np.ndarray]
    errors: dict[str, dict[str, float]]
    plant_name: str
    controller_name: str
    tip_mass_kg: float | None
    sources: dict[str, str]
    encoder_resolution_m: float | None
    run_id: str = ""
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """JSON summary (``lsctl design predict --json``)."""
        return {
            "run_id": self.run_id,
            "plant": self.plant_name,
            "controller": self.controller_name,
            "sources": dict(self.sources),
            "tip_mass_kg": self.tip_mass_kg,
            "encoder_resolution_m": self.encoder_resolution_m,
            "samples": int(self.t_s.size),
            "errors": {k: dict(v) for k, v in self.errors.items()},
            "peak_u_v": {
                "measured": float(np.max(np.abs(self.measured["u_v"]))),
                "predicted": float(np.max(np.abs(self.predicted["u_v"]))),
            },
            "notes": list(self.notes),
        }


def simulate_run(
    params: PlantParams,
    controller: DiscreteTF,
    ref_m: np.ndarray,
    *,
    start_m: float = 0.0,
    output_limit_v: float = math.inf,
    encoder_resolution_m: float | None = None,
) -> dict[str, np.ndarray]:
    """Closed-loop response to ``ref_m`` stepped as the target's loop does.

    Parameters
    ----------
    params : FlexibleParams or MassDamperParams
    controller : DiscreteTF
        At the run's sample rate.
    ref_m : numpy.ndarray
        Reference [m], one sample per tick.
    start_m : float
        Base (and tip) position at rest before the first tick [m].
    output_limit_v : float
        Symmetric clamp of the controller output [V].
    encoder_resolution_m : float, optional
        Quantise the fed-back base position by ``floor(y/res)·res`` [m].

    Returns
    -------
    dict
        ``base_m`` (what the loop read) and ``base_true_m``, ``tip_m`` [m], ``u_v`` [V].
    """
    ref = np.asarray(ref_m, dtype=float).ravel()
    plant = PlantStepper(params, controller.sample_rate_hz)
    ctrl = ControllerStepper(controller, output_limit_v=output_limit_v)
    res = encoder_resolution_m
    if res is not None and not (math.isfinite(res) and res > 0):
        raise ValidationError(
            f"encoder_resolution_m {res} must be finite and > 0", field="encoder_resolution_m"
        )
    n = ref.size
    read = np.empty(n)
    true = np.empty(n)
    tip = np.empty(n)
    u = np.empty(n)
    # the linear plant's state is the deviation from rest at start_m
    for k in range(n):
        y = plant.base_m + start_m
        if res is not None:
            y = math.floor(y / res) * res
        read[k] = y
        true[k] = plant.base_m + start_m
        tip[k] = plant.tip_m + start_m
        u[k] = ctrl.step(ref[k] - y)
        plant.step(u[k])
    return {"base_m": read, "base_true_m": true, "tip_m": tip, "u_v": u}


def _err(pred: np.ndarray, meas: np.ndarray) -> dict[str, float]:
    d = pred - meas
    return {"rms": float(np.sqrt(np.mean(d * d))), "max": float(np.max(np.abs(d)))}


def _finite_column(df: pd.DataFrame, name: str) -> np.ndarray | None:
    if name not in df.columns:
        return None
    x = df[name].to_numpy(dtype=float)
    return x if x.size and np.all(np.isfinite(x)) else None


def _doc(text: str | None, kind: str, given: PlantFile | ControllerFile | None):
    if given is not None:
        return given, "given"
    if text:
        return load_document(text, kind), "run metadata"
    raise ValidationError(
        f"the run's metadata names no {kind}; give one (--{kind} FILE)", field=kind
    )


def predict_run(
    run: RunData | str | Path,
    *,
    plant: PlantFile | None = None,
    controller: ControllerFile | None = None,
    tip_mass_kg: float | None = None,
    encoder_resolution_m: float | None = None,
) -> Prediction:
    """Predict a recorded run with its plant model and controller.

    Parameters
    ----------
    run : RunData or path
        A loaded run, or an ``.mcap`` / ``.csv`` / ``.parquet`` file (needs the
        columns ``t_s``, ``ref_m``, ``base_m``, ``u_v``).
    plant, controller : PlantFile, ControllerFile, optional
        Override the run's metadata (required when the run has none, e.g. CSV).
    tip_mass_kg : float, optional
        Tip mass of the flexible model [kg]; default the run's ``tip_mass_kg``
        metadata, else the plant's ``sim.tip_mass_kg``, else ``params.m_t``.
    encoder_resolution_m : float, optional
        Model the encoder's quantisation in the loop (see the module docstring).

    Returns
    -------
    Prediction

    Raises
    ------
    ValidationError
        A required column is missing or not finite, no plant/controller is known,
        or the controller's sample rate differs from the run's.
    """
    data = run if isinstance(run, RunData) else load_any(run)
    df, meta = data.samples, data.metadata
    cols = {}
    for name in ("t_s", "ref_m", "base_m", "u_v"):
        col = _finite_column(df, name)
        if col is None:
            raise ValidationError(
                f"run {data.run_id}: column {name!r} is missing or not finite", field=name
            )
        cols[name] = col
    plant_doc, plant_src = _doc(meta.get("plant"), "plant", plant)
    ctrl_doc, ctrl_src = _doc(meta.get("controller"), "controller", controller)
    params = params_from_plant(plant_doc)  # type: ignore[arg-type]
    tf = DiscreteTF.from_file(ctrl_doc)  # type: ignore[arg-type]
    t = cols["t_s"]
    if t.size > 1:
        rate = 1.0 / float(np.median(np.diff(t)))
        if not math.isclose(rate, tf.sample_rate_hz, rel_tol=1e-3):
            raise ValidationError(
                f"run {data.run_id} is sampled at {rate:.6g} Hz but controller "
                f"{ctrl_doc.name!r} runs at {tf.sample_rate_hz:g} Hz",  # type: ignore[attr-defined]
                field="sample_rate_hz",
            )
    used_tip = None
    if isinstance(params, FlexibleParams):
        used_tip = tip_mass_kg
        if used_tip is None and meta.get("tip_mass_kg"):
            used_tip = float(meta["tip_mass_kg"])
        if used_tip is None and plant_doc.sim is not None:  # type: ignore[attr-defined]
            used_tip = plant_doc.sim.tip_mass_kg  # type: ignore[attr-defined]
        used_tip = params.m_t if used_tip is None else float(used_tip)
        params = params.with_tip_mass(used_tip)
    elif tip_mass_kg is not None:
        raise ValidationError("tip_mass_kg applies to model flexible-two-mass", field="tip_mass_kg")
    limit = float(ctrl_doc.output_limit_v)  # type: ignore[attr-defined]
    sim = simulate_run(
        params,
        tf,
        cols["ref_m"],
        start_m=float(cols["base_m"][0]),
        output_limit_v=limit,
        encoder_resolution_m=encoder_resolution_m,
    )
    measured = {"base_m": cols["base_m"], "u_v": cols["u_v"]}
    predicted = {
        "base_m": sim["base_true_m"] if encoder_resolution_m is None else sim["base_m"],
        "u_v": sim["u_v"],
        "deflection_m": sim["tip_m"] - sim["base_true_m"],
        "tip_m": sim["tip_m"],
    }
    notes = []
    tip_true = _finite_column(df, "tip_m")
    base_true = _finite_column(df, "base_true_m")
    if tip_true is not None and base_true is not None and isinstance(params, FlexibleParams):
        measured["deflection_m"] = tip_true - base_true
        measured["tip_m"] = tip_true
    else:
        notes.append("no measured tip deflection (the run has no tip ground truth)")
    errors = {k: _err(predicted[k], measured[k]) for k in _SIGNALS if k in measured}
    return Prediction(
        t - t[0],
        cols["ref_m"],
        measured,
        predicted,
        errors,
        plant_doc.name,  # type: ignore[attr-defined]
        ctrl_doc.name,  # type: ignore[attr-defined]
        used_tip,
        {"plant": plant_src, "controller": ctrl_src},
        encoder_resolution_m,
        data.run_id,
        notes,
    )


def _length(x_m: float) -> str:
    """A length for a title: µm when small, mm otherwise."""
    return f"{x_m * 1e6:.3g} µm" if abs(x_m) < 1e-3 else f"{x_m * 1e3:.3g} mm"


def plot_prediction(pred: Prediction, path: str | Path) -> Path:
    """Three stacked panels (position, voltage, tip deflection), measured vs predicted; PNG."""
    from pipelines.mpl_backend import pyplot, save_figure

    plt = pyplot()
    t = pred.t_s
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    ax = axes[0]
    ax.plot(t, pred.ref_m, "k:", lw=1, label="reference")
    ax.plot(t, pred.measured["base_m"], "r", lw=2, label="base (data)")
    ax.plot(t, pred.predicted["base_m"], "m--", lw=1.5, label="base (model)")
    ax.plot(t, pred.predicted["tip_m"], "b--", lw=1, label="tip (model)")
    e = pred.errors["base_m"]
    ax.set_ylabel("position [m]")
    ax.set_title(
        f"run {pred.run_id}: plant {pred.plant_name}, controller {pred.controller_name} "
        f"(base error rms {_length(e['rms'])}, max {_length(e['max'])})",
        fontsize=9,
    )
    ax.legend(loc="lower right", fontsize=8)
    ax = axes[1]
    ax.plot(t, pred.measured["u_v"], "r", lw=2, label="voltage (data)")
    ax.plot(t, pred.predicted["u_v"], "m--", lw=1.5, label="voltage (model)")
    e = pred.errors["u_v"]
    ax.set_ylabel("u [V]")
    ax.set_title(f"error rms {e['rms']:.3g} V, max {e['max']:.3g} V", fontsize=9)
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    if "deflection_m" in pred.measured:
        ax.plot(t, pred.measured["deflection_m"] * 1e3, "r", lw=2, label="tip − base (data)")
        e = pred.errors["deflection_m"]
        ax.set_title(f"error rms {_length(e['rms'])}, max {_length(e['max'])}", fontsize=9)
    ax.plot(t, pred.predicted["deflection_m"] * 1e3, "b--", lw=1.5, label="tip − base (model)")
    ax.set_ylabel("tip deflection [mm]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right", fontsize=8)
    for a in axes:
        a.grid(True, alpha=0.4)
    return save_figure(fig, path)
