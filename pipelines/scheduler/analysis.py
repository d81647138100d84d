"""The analysis of one run for the scheduler: report, measured mode, runs-table row."""

from __future__ import annotations

import json
import math
from pathlib import Path

from common.errors import ValidationError

__all__ = ["ROW_FILE", "analyze_run"]

ROW_FILE = "row.json"


def _meta_float(meta: dict, key: str) -> float | None:
    try:
        value = float(meta.get(key, ""))
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _free_response_mode(df, metrics: dict | None) -> dict:
    """f_d [Hz] and ζ of the run's free response (after the reference arrives).

    ``damped_freq_hz``/``zeta`` are the log decrement's (the primary estimate of
    :func:`pipelines.free_response.analyze_free_response`), ``fit_*`` the
    damped-sinusoid fit's of the same regime; after a ramp the tip carries both
    closed-loop modes, and the two estimators can differ by several percent.
    """
    from pipelines.free_response import analyze_free_response

    t_start = None
    if metrics and metrics.get("move_start_s") is not None and metrics.get("ref_arrival_s"):
        t_start = float(metrics["move_start_s"]) + float(metrics["ref_arrival_s"])
    try:
        res = analyze_free_response(df, t_start_s=t_start)
    except ValidationError as err:
        return {"mode_source": f"no free response: {err.message}"}
    fit = res.get("fit") or {}
    return {
        "damped_freq_hz": res.get("damped_freq_hz"),
        "zeta": res.get("zeta"),
        "fit_damped_freq_hz": fit.get("damped_freq_hz"),
        "fit_zeta": fit.get("zeta"),
        "mode_source": f"log decrement of {res['column']}",
    }


def analyze_run(run_path: str, work_dir: str, report_options: dict | None = None) -> dict:
    """Analyse one run into ``work_dir``: report, measured mode, and the table row.

    The report is :func:`pipelines.report.write_report` (``report.html``,
    ``report.json``, PNGs); the mode is the log decrement of the free response
    after the reference arrives (accelerometer, else ground-truth tip). A run
    that cannot be loaded gives ``status = "failed"`` with the reason; a report
    that cannot be built (e.g. a free-response run without a move) is noted in
    ``reason`` while the mode still counts. ``row.json`` is written last.

    Parameters
    ----------
    run_path : str
        The run file (``<run_id>.mcap``; CSV/Parquet work too).
    work_dir : str
        Empty directory to write into.
    report_options : dict, optional
        Keyword arguments for ``write_report`` (e.g. ``n_mass_points``).

    Returns
    -------
    dict
        The row (keys of :data:`pipelines.runs_table.COLUMNS`).
    """
    from pipelines.io import load_run
    from pipelines.report import write_report

    path = Path(run_path)
    out = Path(work_dir)
    out.mkdir(parents=True, exist_ok=True)
    row: dict = {"run_id": path.stem, "status": "failed", "reason": None}
    try:
        df, meta, _events = load_run(path)
    except Exception as err:  # any unreadable file becomes a failed row, not a crash
        row["reason"] = f"cannot load run: {type(err).__name__}: {err}"
        (out / ROW_FILE).write_text(json.dumps(row))
        return row
    row.update(
        stage_id=meta.get("stage_id") or None,
        tag=meta.get("tag") or None,
        tip_mass_kg=_meta_float(meta, "tip_mass_kg"),
        n_samples=len(df),
        duration_s=float(df["t_s"].iloc[-1] - df["t_s"].iloc[0]) if len(df) > 1 else 0.0,
    )
    metrics = None
    notes = []
    try:
        summary = write_report(path, None, out, **(report_options or {}))
        metrics = summary["run"]["metrics"]
    except Exception as err:
        notes.append(f"no report: {type(err).__name__}: {err}")
    mode = _free_response_mode(df, metrics)
    row.update(mode)
    fd = mode.get("damped_freq_hz")
    source = mode["mode_source"]
    if metrics:
        row.update(
            residual_vibration_m=metrics.get("residual_vibration_m"),
            residual_vibration_accel_m=metrics.get("residual_vibration_accel_m"),
            settling_time_s=metrics.get("settling_time_s"),
        )
    if metrics is None and fd is None:
        row["reason"] = "; ".join([*notes, source])
    else:
        row["status"] = "ok"
        row["reason"] = "; ".join(notes) or None
    (out / ROW_FILE).write_text(json.dumps(row, allow_nan=True))
    return row
