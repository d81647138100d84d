"""Vibration report of a run, optionally against an unshaped baseline run.

Writes into ``out_dir``: PNG plots (positions, tip deflection shaped vs
unshaped on one axis, aligned at each reference's arrival and in the direction of
the move, vibration versus tip mass — the seed's Figure 15 on the model — and
the shaper's V versus mode frequency), ``report.html`` (one self-contained page,
images embedded as base64) and ``report.json`` (the numbers).

The model for the sensitivity study comes from the run's metadata (``plant``,
``controller``, ``shaper`` YAML, ``tip_mass_kg``) or from keyword overrides (a
CSV run has no metadata); the controller defaults to the seed's PD and the plant
to Table 2.
"""

from __future__ import annotations

import base64
import html
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.models import FlexibleParams, params_from_plant
from common.schemas import ControllerFile, PlantFile, ShaperFile, load_document
from common.strict_json import strict_json
from pipelines import plots
from pipelines.calibration import tip_position_from_accel
from pipelines.filters import lowpass, sample_rate_from_time
from pipelines.metrics import accel_calibration_from_meta, move_metrics
from pipelines.sensitivity import SEED_PD, frequency_sensitivity, tip_mass_sensitivity

__all__ = [
    "REPORT_FILES",
    "AlignedDeflection",
    "aligned_deflection",
    "build_report",
    "figure_html",
    "inline_figures_html",
    "write_report",
]

#: Files a report directory holds.
REPORT_FILES = (
    "report.html",
    "report.json",
    "positions.png",
    "tip_deflection.png",
    "tip_mass_sensitivity.png",
    "frequency_sensitivity.png",
)

_METRIC_ROWS = (
    ("residual_vibration_m", "Residual vibration (ground truth)", "mm", 1000.0),
    ("residual_vibration_accel_m", "Residual vibration (accelerometer)", "mm", 1000.0),
    ("rise_time_s", "Rise time 10–90 %", "s", 1.0),
    ("settling_time_s", "Settling time (base, ±2 %)", "s", 1.0),
    ("tip_settling_time_s", "Settling time (tip, ±2 %)", "s", 1.0),
    ("peak_following_error_m", "Peak following error", "mm", 1000.0),
    ("overshoot_m", "Overshoot (base)", "mm", 1000.0),
)


def _load(path: str | Path) -> tuple[pd.DataFrame, dict, str]:
    """(samples, metadata, run id) of an MCAP, CSV or Parquet run (``pipelines.io``)."""
    from pipelines.io import load_any

    run = load_any(path)
    return run.samples, dict(run.metadata), run.run_id


def _doc(meta: dict, key: str, kind: str, override):
    if override is not None:
        return override
    text = meta.get(key)
    if not text:
        return None
    try:
        return load_document(text, expected_kind=kind)
    except ValidationError as err:
        raise ValidationError(f"run metadata {key}: {err.message}", field=key) from err


def _model(meta: dict, plant: PlantFile | None, controller: ControllerFile | None, tip_mass_kg):
    plant_doc = _doc(meta, "plant", "plant", plant)
    params = params_from_plant(plant_doc) if plant_doc is not None else FlexibleParams()
    ctrl_doc = _doc(meta, "controller", "controller", controller)
    ctrl = (
        DiscreteTF(tuple(ctrl_doc.num), tuple(ctrl_doc.den), ctrl_doc.sample_rate_hz)
        if ctrl_doc is not None
        else SEED_PD
    )
    m_t = tip_mass_kg if tip_mass_kg is not None else meta.get("tip_mass_kg")
    if isinstance(params, FlexibleParams) and m_t not in (None, ""):
        params = params.with_tip_mass(float(m_t))
    return params, ctrl


@dataclass(frozen=True, eq=False)
class AlignedDeflection:
    """A run's tip deflection on the report's common axis.

    Attributes
    ----------
    t_s : numpy.ndarray
        Time from the arrival of the run's (shaped) reference [s]: 0 where the
        residual-vibration window of :func:`pipelines.metrics.move_metrics` starts.
    deflection_m : numpy.ndarray
        Tip position past the final position in the direction of the move [m]: a
        run moving the other way is flipped, so shaped and unshaped runs overlay.
    source : str
        ``"ground truth"`` or ``"accelerometer"``.
    direction : float
        +1 for a run moving up, -1 for one moving down (flipped).
    """

    t_s: np.ndarray
    deflection_m: np.ndarray
    source: str
    direction: float


def aligned_deflection(df: pd.DataFrame, metrics: dict, meta: dict) -> AlignedDeflection | None:
    """Tip deflection of a run aligned at its reference's arrival (time 0), in the
    direction of the move (the seed's Figures 11 and 13).

    Parameters
    ----------
    df : pandas.DataFrame
        The run's samples (``t_s``; ``tip_m`` or ``accel_v``).
    metrics : dict
        Its :func:`~pipelines.metrics.move_metrics` (``final_m``, ``step_m``,
        ``move_start_s``, ``ref_arrival_s``, ``accel_damped_freq_hz``).
    meta : dict
        Its metadata (accelerometer calibration).

    Returns
    -------
    AlignedDeflection or None
        None without ground truth and without a usable accelerometer, or when the
        reference had not arrived.
    """
    if metrics.get("ref_arrival_s") is None:
        return None
    t = df["t_s"].to_numpy(dtype=float)
    t_arrive = metrics["move_start_s"] + metrics["ref_arrival_s"]
    final = metrics["final_m"]
    sign = math.copysign(1.0, metrics["step_m"])
    tip = df["tip_m"].to_numpy(dtype=float) if "tip_m" in df.columns else None
    if tip is not None and np.all(np.isfinite(tip)):
        return AlignedDeflection(t - t_arrive, sign * (tip - final), "ground truth", sign)
    if "accel_v" in df.columns and metrics.get("accel_damped_freq_hz"):
        i0 = int(np.searchsorted(t, t_arrive))
        v = lowpass(df["accel_v"].to_numpy(dtype=float), sample_rate_from_time(t))[i0:]
        x = tip_position_from_accel(
            v, accel_calibration_from_meta(meta), metrics["accel_damped_freq_hz"], cutoff_hz=None
        )
        return AlignedDeflection(t[i0:] - t_arrive, sign * x, "accelerometer", sign)
    return None


def figure_html(path: str | Path, alt: str, caption: str = "") -> str:
    """A PNG as an inline ``<figure>`` (embedded base64: the page stays self-contained)."""
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    cap = f"<figcaption>{html.escape(caption, quote=False)}</figcaption>" if caption else ""
    return (
        f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">{cap}</figure>'
    )


def inline_figures_html(figures: Sequence[tuple[str | Path, str, str]]) -> str:
    """``figure_html`` of each ``(png_path, alt, caption)`` whose file exists, joined
    (an index page showing a report's figures inline, not only as links)."""
    return "\n".join(figure_html(p, alt, cap) for p, alt, cap in figures if Path(p).is_file())


def _reduction(run: float | None, base: float | None) -> float | None:
    if run is None or base is None or not base > 0:
        return None
    return 100.0 * (1.0 - run / base)


def build_report(
    run: tuple[pd.DataFrame, dict, str],
    baseline: tuple[pd.DataFrame, dict, str] | None = None,
    *,
    plant: PlantFile | None = None,
    controller: ControllerFile | None = None,
    shaper: ShaperFile | None = None,
    tip_mass_kg: float | None = None,
    n_mass_points: int = 50,
) -> dict:
    """The report's numbers (no files): metrics, reductions, sensitivities.

    Parameters
    ----------
    run, baseline : (DataFrame, metadata dict, run id)
        Samples, metadata and run id (``pipelines.io.load_any``: ``samples``,
        ``metadata``, ``run_id``); the baseline is the unshaped move.
    plant, controller, shaper : file models, optional
        Override (or supply, for CSV runs) the run's metadata.
    tip_mass_kg : float, optional
        Nominal tip mass [kg] of the model; default the run's, else the plant's.
    n_mass_points : int
        Points of the tip-mass sweep (0.1×–2.5× nominal).

    Returns
    -------
    dict
        The ``report.json`` content (without ``files``).
    """
    df, meta, run_id = run
    metrics = move_metrics(df, meta)
    if metrics["ref_arrival_s"] is None:
        raise ValidationError(
            f"run {run_id}: not a complete point-to-point move ({metrics['note']})",
            field="run",
        )
    out: dict = {
        "run": {"run_id": run_id, "metrics": metrics},
        "baseline": None,
        "reduction_pct": {"residual_vibration": None, "residual_vibration_accel": None},
    }
    shaper_doc = _doc(meta, "shaper", "shaper", shaper)
    out["run"]["shaper"] = shaper_doc.name if shaper_doc is not None else None
    if baseline is not None:
        bdf, bmeta, bid = baseline
        bmetrics = move_metrics(bdf, bmeta)
        out["baseline"] = {"run_id": bid, "metrics": bmetrics}
        out["reduction_pct"] = {
            "residual_vibration": _reduction(
                metrics["residual_vibration_m"], bmetrics["residual_vibration_m"]
            ),
            "residual_vibration_accel": _reduction(
                metrics["residual_vibration_accel_m"], bmetrics["residual_vibration_accel_m"]
            ),
        }
    params, ctrl = _model(meta, plant, controller, tip_mass_kg)
    out["model"] = {"plant": params.as_dict(), "controller": {"num": ctrl.num, "den": ctrl.den}}
    ref_raw = df["ref_raw_m"].to_numpy(dtype=float) if "ref_raw_m" in df.columns else None
    out["sensitivity"] = {"tip_mass": None, "frequency": None}
    if isinstance(params, FlexibleParams) and ref_raw is not None and np.all(np.isfinite(ref_raw)):
        fs = sample_rate_from_time(df["t_s"].to_numpy(dtype=float))
        if abs(fs - ctrl.sample_rate_hz) > 1e-6 * fs:
            raise ValidationError(
                f"run sampled at {fs:.6g} Hz but the controller runs at {ctrl.sample_rate_hz} Hz",
                field="controller",
            )
        out["sensitivity"]["tip_mass"] = tip_mass_sensitivity(
            params, ctrl, ref_raw, shaper_doc, n_points=n_mass_points
        )
    if shaper_doc is not None:
        out["sensitivity"]["frequency"] = frequency_sensitivity(shaper_doc)
    return out


def _loads(run_path, run, load_paths, summary: dict) -> list[dict]:
    """Measured vibration per tip load: the run itself and each extra shaped run."""
    base = summary["baseline"]["metrics"] if summary["baseline"] else None
    key = "residual_vibration_m"
    if base is not None and base[key] is None:
        key = "residual_vibration_accel_m"
    out = []
    for path, (df, meta, run_id) in [(run_path, run), *((p, _load(p)) for p in load_paths)]:
        m = summary["run"]["metrics"] if path == run_path else move_metrics(df, meta)
        mass = meta.get("tip_mass_kg")
        pct = None
        if base is not None and base.get(key) and m.get(key) is not None:
            pct = 100.0 * m[key] / base[key]
        out.append(
            {
                "run_id": run_id,
                "path": str(path),
                "tip_mass_kg": float(mass) if mass not in (None, "") else None,
                "residual_vibration_m": m.get(key),
                "vibration_pct": pct,
            }
        )
    return out


def _fmt(value, scale: float) -> str:
    return "—" if value is None else f"{value * scale:.4g}"


def _html(summary: dict, images: list[tuple[Path, str]]) -> str:
    run, base = summary["run"], summary["baseline"]
    rows = []
    for key, label, unit, scale in _METRIC_ROWS:
        cells = [html.escape(f"{label} [{unit}]"), _fmt(run["metrics"].get(key), scale)]
        if base is not None:
            cells.append(_fmt(base["metrics"].get(key), scale))
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = "<tr><th>metric</th><th>run</th>" + ("<th>baseline</th>" if base else "") + "</tr>"
    red = summary["reduction_pct"]
    red_lines = [
        f"<li>{label}: {_fmt(red[key], 1.0)} %</li>"
        for key, label in (
            ("residual_vibration", "from ground truth"),
            ("residual_vibration_accel", "from the accelerometer"),
        )
    ]
    sens = summary["sensitivity"]["tip_mass"]
    sens_line = ""
    if sens is not None:
        worst = max(sens["vibration_pct"])
        sens_line = (
            f"<p>Model: unshaped vibration at the nominal tip mass "
            f"{sens['nominal_tip_mass_kg']:.4g} kg is "
            f"{1000 * sens['baseline_vibration_m']:.4g} mm; "
            f"shaped, over {min(sens['tip_mass_kg']):.3g}–{max(sens['tip_mass_kg']):.3g} kg, "
            f"at most {worst:.3g} % of that.</p>"
        )
    loads = summary.get("loads") or []
    load_table = ""
    if len(loads) > 1:
        load_rows = "".join(
            f"<tr><td>{html.escape(str(x['run_id']))}</td><td>{_fmt(x['tip_mass_kg'], 1.0)}</td>"
            f"<td>{_fmt(x['residual_vibration_m'], 1000.0)}</td>"
            f"<td>{_fmt(x['vibration_pct'], 1.0)}</td></tr>"
            for x in loads
        )
        load_table = (
            "<h2>Tip loads</h2><table><tr><th>run</th><th>tip mass [kg]</th>"
            "<th>residual vibration [mm]</th><th>% of baseline</th></tr>"
            f"{load_rows}</table>"
        )
    title = f"Vibration report: {html.escape(str(run['run_id']))}"
    return "\n".join(
        [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{title}</title>",
            "<style>body{font-family:sans-serif;max-width:900px;margin:2em auto}"
            "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px 8px}"
            "img{max-width:100%}</style></head><body>",
            f"<h1>{title}</h1>",
            f"<p>Shaper: {html.escape(str(run.get('shaper')))}"
            + (f"; baseline run: {html.escape(str(base['run_id']))}" if base else "")
            + "</p>",
            f"<table>{head}{''.join(rows)}</table>",
            ("<h2>Vibration reduction</h2><ul>" + "".join(red_lines) + "</ul>") if base else "",
            sens_line,
            load_table,
            *(figure_html(p, alt) for p, alt in images),
            f"<p><small>lsctl report, {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}"
            "</small></p></body></html>",
        ]
    )


def write_report(
    run_path: str | Path,
    baseline_path: str | Path | None = None,
    out_dir: str | Path = "report",
    load_paths: Sequence[str | Path] = (),
    **overrides,
) -> dict:
    """Write the vibration report of a run (and an unshaped baseline) into ``out_dir``.

    Parameters
    ----------
    run_path : str or Path
        The (shaped) run: MCAP, CSV or Parquet.
    baseline_path : str or Path, optional
        The unshaped run to compare with.
    out_dir : str or Path
        Directory to write into (created).
    load_paths : sequence of str or Path
        More shaped runs at other tip loads (the seed's Figure 14): each becomes a
        measured point of the tip-mass plot, its vibration as % of the baseline's.
    **overrides
        ``plant``, ``controller``, ``shaper`` (file models), ``tip_mass_kg``,
        ``n_mass_points``: see :func:`build_report`.

    Returns
    -------
    dict
        The ``report.json`` content, with ``"loads"`` (``[{"run_id", "path",
        "tip_mass_kg", "residual_vibration_m", "vibration_pct"}]``: the run and
        each of ``load_paths``; ``vibration_pct`` needs the baseline), ``"files"``
        (paths written) and ``"elapsed_s"``.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = _load(run_path)
    baseline = _load(baseline_path) if baseline_path is not None else None
    summary = build_report(run, baseline, **overrides)
    summary["loads"] = _loads(run_path, run, load_paths, summary)
    summary["run"]["path"] = str(run_path)
    if baseline is not None:
        summary["baseline"]["path"] = str(baseline_path)

    labelled = [("run", run)] + ([("baseline", baseline)] if baseline is not None else [])
    images: list[tuple[Path, str]] = []
    images.append(
        (plots.plot_positions([(k, r[0]) for k, r in labelled], out / "positions.png"), "positions")
    )
    defl, summary["tip_deflection"] = [], []
    for (label, r), key in zip(labelled, ("run", "baseline"), strict=False):
        d = aligned_deflection(r[0], summary[key]["metrics"], r[1])
        if d is not None:
            defl.append((label, d.t_s, d.deflection_m, d.source))
            summary["tip_deflection"].append(
                {"label": label, "run_id": r[2], "source": d.source, "direction": d.direction}
            )
    if defl:
        images.append(
            (plots.plot_tip_deflection(defl, out / "tip_deflection.png"), "tip deflection")
        )
    sens = summary["sensitivity"]
    if sens["tip_mass"] is not None:
        measured = [
            (load["tip_mass_kg"], load["vibration_pct"])
            for load in summary["loads"]
            if load["tip_mass_kg"] is not None and load["vibration_pct"] is not None
        ]
        if not measured:
            red = summary["reduction_pct"]["residual_vibration"]
            if red is None:
                red = summary["reduction_pct"]["residual_vibration_accel"]
            if red is not None:
                measured = [(sens["tip_mass"]["nominal_tip_mass_kg"], 100.0 - red)]
        path = plots.plot_tip_mass_sensitivity(
            sens["tip_mass"], out / "tip_mass_sensitivity.png", measured
        )
        images.append((path, "vibration versus tip mass"))
    if sens["frequency"] is not None:
        path = plots.plot_frequency_sensitivity(
            sens["frequency"], out / "frequency_sensitivity.png"
        )
        images.append((path, "shaper sensitivity versus frequency"))

    html_path = out / "report.html"
    html_path.write_text(_html(summary, images), encoding="utf-8")
    json_path = out / "report.json"
    summary["files"] = {
        "html": str(html_path),
        "json": str(json_path),
        "png": [str(p) for p, _ in images],
    }
    summary["elapsed_s"] = time.perf_counter() - start
    json_path.write_text(json.dumps(strict_json(summary), indent=1, allow_nan=False), "utf-8")
    return summary
