"""``/runs``: runs in the host's store, their MCAP files and reports."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import FileResponse

from host.api.deps import RunsDep
from host.api.schemas import RunOut, RunsOut, error_responses

__all__ = ["router"]

router = APIRouter(prefix="/runs", tags=["runs"])
_ERRORS = error_responses(404, 422)


@router.get("", response_model=RunsOut)
async def list_runs(runs: RunsDep, target: str | None = None) -> RunsOut:
    """Stored runs, newest first; ``?target=ID``: only that stage's."""
    items = [r for r in runs.list() if target is None or r.get("stage_id") == target]
    return RunsOut(runs=[RunOut(**r) for r in items])


@router.get("/{run_id}", response_model=RunOut, responses=_ERRORS)
async def get_run(run_id: str, runs: RunsDep) -> RunOut:
    """One stored run: size, SHA-256, metrics, report files."""
    return RunOut(**runs.info(run_id))


@router.get(
    "/{run_id}/mcap",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_ERRORS},
)
async def get_run_mcap(run_id: str, runs: RunsDep) -> FileResponse:
    """The run file (MCAP), byte for byte as the target wrote it."""
    path = runs.mcap_path(run_id)
    return FileResponse(path, media_type="application/octet-stream", filename=f"{run_id}.mcap")


@router.get(
    "/{run_id}/report.json",
    response_class=FileResponse,
    responses={200: {"content": {"application/json": {}}}, **_ERRORS},
)
async def get_run_report_json(run_id: str, runs: RunsDep) -> FileResponse:
    """The pipeline's JSON summary of the run, when it has made one."""
    return FileResponse(runs.report_path(run_id, "json"), media_type="application/json")


@router.get(
    "/{run_id}/report",
    response_class=FileResponse,
    responses={200: {"content": {"text/html": {}}}, **_ERRORS},
)
async def get_run_report(run_id: str, runs: RunsDep) -> FileResponse:
    """The pipeline's HTML report of the run, when it has made one."""
    return FileResponse(runs.report_path(run_id, "html"), media_type="text/html")
