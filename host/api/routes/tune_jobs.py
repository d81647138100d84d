"""``POST /tune`` (202, a job id), ``GET /tune[/{id}]``, ``POST /tune/{id}/cancel``.

The job runs ``host.tune.tune`` in a worker thread with a ``HostClient`` pointed at
this host (``host.tune_jobs``): the same REST calls ``lsctl tune`` makes. Its
progress lines, result table and report files are read back here; the console
polls ``GET /tune/{id}?since=N`` for the lines it has not shown yet.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, Query, Request, status
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from common.errors import LsctlError, NotFoundError, ValidationError
from common.schemas import FiniteFloat, Name, PositiveFloat
from host.api.deps import AuthDep, ServicesDep
from host.api.schemas import error_responses
from host.tune_jobs import SERVED_SUFFIXES, TuneJob, TuneJobs

__all__ = ["TuneAccepted", "TuneIn", "TuneJobOut", "router"]

router = APIRouter(prefix="/tune", tags=["tune"])
_ERRORS = error_responses(401, 403, 404, 409, 422)
_UNSPECIFIED = {"", "0.0.0.0", "::", "[::]"}


class TuneIn(BaseModel):
    """``POST /tune``: the options of ``lsctl tune``; omitted ones keep its defaults."""

    model_config = ConfigDict(extra="forbid")

    target: Name = Field(description="the stage to tune (it runs minutes of moves on it)")
    method: Literal["seed", "auto"] | None = Field(
        None,
        description="the shaper choice; omitted: auto (model-based, the seed's ZV⊗ZVD "
        "when no credible model is identified)",
    )
    mode_loads_kg: list[PositiveFloat] | None = Field(
        None, description="tip masses [kg] of the free responses, unloaded first"
    )
    verify_loads_kg: list[PositiveFloat] | None = Field(
        None, description="tip masses [kg] of the shaped vs unshaped verification moves"
    )
    measure_modes: bool | None = Field(None, description="false: the seed's Table 3 modes")
    step_test: bool | None = Field(None, description="begin with the open-loop voltage step")
    sysid: bool | None = Field(None, description="identify the flexible model at the end")
    pluck_m: PositiveFloat | None = Field(None, description="initial tip displacement [m]")
    mode_regime: str | None = None
    rigid_v_tol: PositiveFloat | None = None
    distance_m: FiniteFloat | None = Field(None, description="verification ramp length [m]")
    velocity_m_s: PositiveFloat | None = Field(None, description="verification ramp velocity [m/s]")
    dwell_s: PositiveFloat | None = Field(None, description="recording after the arrival [s]")
    free_response_s: PositiveFloat | None = Field(None, description="free response length [s]")
    shaper_name: Name | None = None


class TuneAccepted(BaseModel):
    id: str
    state: str
    target: str


class TuneLine(BaseModel):
    t_s: float = Field(description="wall-clock time of the line [s, epoch]")
    text: str


class TuneJobOut(BaseModel):
    id: str
    target: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    config: dict[str, Any]
    created_s: float
    started_s: float | None
    ended_s: float | None
    n_lines: int = Field(description="progress lines so far (``since`` pages through them)")
    lines: list[TuneLine]
    result: dict[str, Any] | None = Field(description="TuneResult.table() once done")
    error: dict[str, Any] | None = Field(description="{type, message, field} when it failed")
    files: list[str] = Field(description="report files: GET /tune/{id}/files/{name}")
    runs: list[str] = Field(description="runs it made: GET /runs/{id}, /runs/{id}/report")


class TuneJobsOut(BaseModel):
    jobs: list[TuneJobOut]


def _jobs(request: Request, services: Any) -> TuneJobs:
    jobs = getattr(request.app.state, "tune_jobs", None)
    if jobs is None:
        jobs = request.app.state.tune_jobs = TuneJobs(Path(services.settings.data_dir) / "tune")
    return jobs


def self_url(request: Request, bind_host: str, port: int) -> str:
    """The URL the host reaches itself at: its bind address (loopback for an unspecified
    one) and port (the request's when the host was started on port 0)."""
    host = "127.0.0.1" if bind_host in _UNSPECIFIED else bind_host
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"{request.url.scheme}://{host}:{port or request.url.port}"


def _config_kwargs(body: TuneIn, out_dir: Path) -> dict[str, Any]:
    given = body.model_dump(exclude_unset=True, exclude_none=True)
    kwargs: dict[str, Any] = {"out_dir": out_dir, "target": body.target}
    for name, value in given.items():
        if name != "target":
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return kwargs


@router.post(
    "", response_model=TuneAccepted, status_code=status.HTTP_202_ACCEPTED, responses=_ERRORS
)
async def start_tune(
    body: TuneIn, request: Request, _auth: AuthDep, services: ServicesDep
) -> TuneAccepted:
    """Start ``lsctl tune`` on an online target; refused while another job runs. The
    options are checked (``TuneConfig``) before anything moves."""
    from host.http_client import HostClient
    from host.tune import TuneConfig, tune

    stage = services.zenoh.resolve(body.target)
    jobs = _jobs(request, services)
    jobs.check_idle()
    base_url = self_url(request, services.settings.bind_host, services.settings.port)
    token = services.token
    # TuneConfig checks the options (ValidationError naming the field: 422) before 202.
    TuneConfig(**_config_kwargs(body, jobs.root / "check"))

    def run(job: TuneJob) -> dict[str, Any]:
        cfg = TuneConfig(**_config_kwargs(body, job.out_dir))
        with HostClient(base_url, token, timeout_s=60.0) as client:
            return tune(client, cfg, job.say).table()

    config = body.model_dump(mode="json", exclude_none=True)
    job = jobs.start(stage, config, run)
    return TuneAccepted(id=job.id, state=job.state, target=stage)


@router.get("", response_model=TuneJobsOut)
async def list_tunes(request: Request, services: ServicesDep) -> TuneJobsOut:
    """Tune jobs since the host started, oldest first (without their progress lines)."""
    jobs = _jobs(request, services).all()
    return TuneJobsOut(jobs=[TuneJobOut(**{**j.to_dict(), "lines": []}) for j in jobs])


@router.get("/{job_id}", response_model=TuneJobOut, responses=_ERRORS)
async def get_tune(
    job_id: str,
    request: Request,
    services: ServicesDep,
    since: int = Query(0, ge=0, description="first progress line to return"),
) -> TuneJobOut:
    """State, progress lines from ``since``, result table, report files and runs."""
    return TuneJobOut(**_jobs(request, services).get(job_id).to_dict(since))


@router.post("/{job_id}/cancel", response_model=TuneJobOut, responses=_ERRORS)
async def cancel_tune(
    job_id: str, request: Request, _auth: AuthDep, services: ServicesDep
) -> TuneJobOut:
    """Cancel a job: the move in progress is stopped and the procedure ends ``cancelled``."""
    job = _jobs(request, services).get(job_id)
    if job.state in ("queued", "running"):
        job.cancel.set()
        # No move running, or the target is away: the flag ends it at its next step.
        with contextlib.suppress(LsctlError):
            await services.zenoh.command(job.target, "stop", {})
    return TuneJobOut(**job.to_dict())


@router.get(
    "/{job_id}/files/{name}",
    response_class=FileResponse,
    responses={200: {"content": {"application/json": {}, "text/html": {}}}, **_ERRORS},
)
async def get_tune_file(
    job_id: str, name: str, request: Request, services: ServicesDep
) -> FileResponse:
    """One report file of a job (``tune.json``, the shaper's YAML, ...)."""
    job = _jobs(request, services).get(job_id)
    if name not in job.files():
        if "/" in name or name.startswith(".") or Path(name).suffix not in SERVED_SUFFIXES:
            raise ValidationError(f"file name {name!r} is not a report file", field="name")
        raise NotFoundError(f"tune job {job_id} has no file {name!r}", field="name")
    path = job.out_dir / name
    return FileResponse(path, media_type=SERVED_SUFFIXES[path.suffix])
