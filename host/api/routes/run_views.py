"""``GET /runs/{id}/series`` (a run's decimated samples) and ``POST /runs/{id}/report``.

The series is what the console overlays: reference, base, command and the tip
deflection past the final position (the quantity whose peak after the shaped
reference's arrival is the residual vibration, ``pipelines.metrics``), on a time
axis whose zero is that arrival, so two runs line up where their vibration starts.
The report is ``pipelines.report.write_report`` into the store's
``reports/<run_id>/``, made on demand when the scheduled analysis has not made one.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from fastapi import APIRouter, Query, Request
from pydantic import BaseModel, Field

from common import wire
from common.errors import LsctlError
from host.api.deps import AuthDep, RunsDep
from host.api.schemas import RunOut, error_responses

__all__ = ["RunMetaOut", "RunSeriesOut", "router", "run_meta", "run_series"]

router = APIRouter(prefix="/runs", tags=["runs"])
_ERRORS = error_responses(404, 422)
_AUTH_ERRORS = error_responses(401, 403) | _ERRORS

#: Columns of a series besides ``t_s`` (those the run has; null where a sample is NaN).
SERIES_COLUMNS = ("ref_m", "base_m", "u_v")


class RunSeriesOut(BaseModel):
    """A run's samples, decimated, with the time origin at the reference's arrival."""

    run_id: str
    stage_id: str
    n_samples: int = Field(description="samples in the run")
    stride: int = Field(description="every stride-th sample is returned")
    t0_s: float = Field(
        description="run time [s] of t_s = 0: the shaped reference's arrival, else the first sample"
    )
    aligned_at: str = Field(description='"ref_arrival" or "start" (no arrival: hold, chirp)')
    t_s: list[float] = Field(description="time from t0_s [s]")
    ref_m: list[float | None]
    base_m: list[float | None]
    u_v: list[float | None]
    tip_deflection_m: list[float | None] = Field(
        description="tip past the final position in the direction of the move [m] (ground "
        "truth tip_m; else from the accelerometer after the arrival; null where unknown)"
    )
    deflection_source: str | None = Field(description='"ground truth", "accelerometer" or null')
    metrics: dict[str, Any] | None
    move: dict[str, Any] | None = Field(description="the move request, from the run's metadata")
    shaper: str | None = Field(description="name of the shaper the move ran with (null: none)")
    tip_mass_kg: float | None = Field(description="tip mass of a simulated run [kg]")


class RunMetaOut(BaseModel):
    """What a run was, from its MCAP metadata: the runs table's columns."""

    run_id: str
    stage_id: str
    move: dict[str, Any] | None = Field(description="the move request")
    shaper: str | None = Field(description="the shaper the move ran with (null: unshaped)")
    controller: str | None
    plant: str | None
    tip_mass_kg: float | None = Field(description="tip mass [kg] (the move's, else the plant's)")
    sample_rate_hz: float | None
    duration_s: float | None = Field(description="recorded length [s] (samples / rate)")
    driver: str | None
    virtual_clock: bool | None


def _clean(values: np.ndarray) -> list[float | None]:
    return [float(v) if math.isfinite(v) else None for v in values.tolist()]


def _doc_name(text: str | None) -> str | None:
    if not text:
        return None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    return str(doc.get("name")) if isinstance(doc, dict) and doc.get("name") else None


def _tip_mass_kg(meta: dict[str, str]) -> float | None:
    value = meta.get("tip_mass_kg")
    if value not in (None, ""):
        return float(value)
    try:  # the plant's own tip mass (the target's default when the move named none)
        plant = yaml.safe_load(meta.get("plant") or "") or {}
        m_t = (plant.get("params") or {}).get("m_t")
        return float(m_t) if m_t is not None else None
    except (yaml.YAMLError, AttributeError, TypeError, ValueError):
        return None


def _deflection(df, t: np.ndarray, metrics: dict, meta: dict) -> tuple[np.ndarray, str | None]:
    """Tip past the final position [m] and its source (as ``pipelines.report`` plots it)."""
    out = np.full(t.size, np.nan)
    if metrics.get("final_m") is None or not metrics.get("step_m"):
        return out, None
    final = float(metrics["final_m"])
    sign = math.copysign(1.0, float(metrics["step_m"]))
    if "tip_m" in df.columns:
        tip = df["tip_m"].to_numpy(dtype=float)
        if np.all(np.isfinite(tip)):
            return sign * (tip - final), "ground truth"
    arrival = metrics.get("ref_arrival_s")
    if "accel_v" in df.columns and metrics.get("accel_damped_freq_hz") and arrival is not None:
        from pipelines.calibration import tip_position_from_accel
        from pipelines.filters import lowpass, sample_rate_from_time
        from pipelines.metrics import accel_calibration_from_meta

        i0 = int(np.searchsorted(t, metrics["move_start_s"] + arrival))
        if t.size - i0 > 16:
            v = lowpass(df["accel_v"].to_numpy(dtype=float), sample_rate_from_time(t))[i0:]
            k_a = accel_calibration_from_meta(meta)
            x = tip_position_from_accel(v, k_a, metrics["accel_damped_freq_hz"], cutoff_hz=None)
            out[i0:] = sign * x
            return out, "accelerometer"
    return out, None


def run_series(
    path: Path, metrics: dict[str, Any] | None, max_points: int = 2000
) -> dict[str, Any]:
    """The :class:`RunSeriesOut` fields of the run file at ``path``.

    Parameters
    ----------
    path : Path
        A stored MCAP run.
    metrics : dict or None
        The move's metrics as the store keeps them; computed here when None.
    max_points : int
        At most this many points are returned (every ``ceil(n / max_points)``-th sample).
    """
    from pipelines.io import load_any

    run = load_any(path)
    df, meta = run.samples, dict(run.metadata)
    t = df["t_s"].to_numpy(dtype=float)
    if metrics is None:
        from common.errors import ValidationError
        from pipelines.metrics import move_metrics

        try:
            metrics = move_metrics(df, meta)
        except ValidationError:
            metrics = None
    m = metrics or {}
    defl, source = _deflection(df, t, m, meta)
    if m.get("ref_arrival_s") is not None and m.get("move_start_s") is not None:
        t0, aligned = float(m["move_start_s"]) + float(m["ref_arrival_s"]), "ref_arrival"
    else:
        t0, aligned = (float(t[0]) if t.size else 0.0), "start"
    stride = max(1, math.ceil(t.size / max_points))
    pick = slice(None, None, stride)
    out: dict[str, Any] = {
        "run_id": run.run_id,
        "stage_id": meta.get("stage_id", ""),
        "n_samples": int(t.size),
        "stride": stride,
        "t0_s": t0,
        "aligned_at": aligned,
        "t_s": [round(float(v), 6) for v in (t[pick] - t0)],
        "tip_deflection_m": _clean(defl[pick]),
        "deflection_source": source,
        "metrics": metrics,
        "shaper": _doc_name(meta.get("shaper")),
        "tip_mass_kg": _tip_mass_kg(meta),
    }
    for name in SERIES_COLUMNS:
        column = df[name].to_numpy(dtype=float) if name in df.columns else np.full(t.size, np.nan)
        out[name] = _clean(column[pick])
    try:
        move = yaml.safe_load(meta.get("move") or "null")
    except yaml.YAMLError:
        move = None
    out["move"] = move if isinstance(move, dict) else None
    return out


def run_meta(path: Path, samples: int | None) -> dict[str, Any]:
    """The :class:`RunMetaOut` fields of the run file at ``path`` (its metadata only)."""
    from common import runformat as rf
    from pipelines import runfile_reader

    with open(path, "rb") as f:
        summary = runfile_reader.read_summary(f)
        meta = runfile_reader.read_metadata(f, summary).get(rf.RUN_METADATA_NAME, {})
    try:
        move = yaml.safe_load(meta.get("move") or "null")
    except yaml.YAMLError:
        move = None
    rate = float(meta["sample_rate_hz"]) if meta.get("sample_rate_hz") else None
    vclock = meta.get("virtual_clock")
    return {
        "run_id": meta.get("run_id", path.stem),
        "stage_id": meta.get("stage_id", ""),
        "move": move if isinstance(move, dict) else None,
        "shaper": _doc_name(meta.get("shaper")),
        "controller": _doc_name(meta.get("controller")),
        "plant": _doc_name(meta.get("plant")),
        "tip_mass_kg": _tip_mass_kg(meta),
        "sample_rate_hz": rate,
        "duration_s": samples / rate if samples and rate else None,
        "driver": meta.get("driver") or None,
        "virtual_clock": None if vclock in (None, "") else vclock == "true",
    }


@router.get("/{run_id}/meta", response_model=RunMetaOut, responses=_ERRORS)
async def get_run_meta(run_id: str, request: Request, runs: RunsDep) -> RunMetaOut:
    """Move, shaper, controller, plant, tip mass and length of a stored run (kept in
    memory after the first request: a stored run never changes)."""
    info = runs.info(wire.validate_run_id(run_id))
    cache = getattr(request.app.state, "run_meta", None)
    if cache is None:
        cache = request.app.state.run_meta = {}
    key = (run_id, info.get("sha256"))
    if key not in cache:
        samples = info.get("samples")
        path = runs.mcap_path(run_id)
        cache[key] = await asyncio.to_thread(
            run_meta, path, samples if isinstance(samples, int) else None
        )
    return RunMetaOut(**cache[key])


@router.get("/{run_id}/series", response_model=RunSeriesOut, responses=_ERRORS)
async def get_run_series(
    run_id: str,
    runs: RunsDep,
    max_points: int = Query(2000, ge=10, le=20000, description="most points returned"),
) -> RunSeriesOut:
    """A run's reference, base, command and tip deflection, decimated to ``max_points``,
    with t = 0 at the shaped reference's arrival (the start of the residual vibration)."""
    info = runs.info(wire.validate_run_id(run_id))
    path = runs.mcap_path(run_id)
    data = await asyncio.to_thread(run_series, path, info.get("metrics"), max_points)
    return RunSeriesOut(**data)


def _report_lock(request: Request) -> asyncio.Lock:
    lock = getattr(request.app.state, "report_lock", None)
    if lock is None:
        lock = request.app.state.report_lock = asyncio.Lock()
    return lock


@router.post("/{run_id}/report", response_model=RunOut, responses=_AUTH_ERRORS)
async def make_run_report(
    run_id: str,
    request: Request,
    _auth: AuthDep,
    runs: RunsDep,
    baseline: str | None = Query(None, description="an unshaped run to compare with"),
) -> RunOut:
    """Write the run's report (``pipelines.report.write_report``, against ``baseline``
    when given) into the store, replacing any earlier one; the run with its report files.
    One report is made at a time."""
    from pipelines.report import write_report

    path = runs.mcap_path(wire.validate_run_id(run_id))
    base_path = None
    if baseline:
        try:
            base_path = runs.mcap_path(baseline)
        except LsctlError as err:
            err.field = "baseline"
            raise
    out_dir = runs.reports_dir / run_id
    async with _report_lock(request):
        await asyncio.to_thread(write_report, path, base_path, out_dir)
    return RunOut(**runs.info(run_id))
