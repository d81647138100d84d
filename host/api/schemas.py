"""Request and response models of the REST API (apart from common's file schemas).

Requests forbid unknown keys; responses declare what a client may rely on and
allow the extra fields a target adds to its status.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from common.schemas import Name, StatusMsg

__all__ = [
    "CommandOut",
    "DeployIn",
    "DeployOut",
    "ErrorDetail",
    "ErrorOut",
    "EstopOut",
    "HealthOut",
    "MoveAccepted",
    "MoveOut",
    "RegistryDocOut",
    "RegistryItem",
    "RegistryListOut",
    "RunOut",
    "RunsOut",
    "ShaperDocOut",
    "StatusOut",
    "TargetIn",
    "TargetOut",
    "TargetsOut",
    "UploadOut",
    "error_responses",
]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


class ErrorDetail(_Out):
    """What went wrong: the lsctl error class, a message naming field and bound."""

    type: str
    message: str
    field: str | None = None


class ErrorOut(BaseModel):
    """Body of every 4xx/5xx reply."""

    detail: ErrorDetail


def error_responses(*status_codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route: each of ``status_codes`` answers an ``ErrorOut``.

    Parameters
    ----------
    *status_codes : int
        HTTP status codes the route may reply with, in the order the docs list them.

    Returns
    -------
    dict
        ``{code: {"model": ErrorOut}}`` for FastAPI's OpenAPI document.
    """
    return {code: {"model": ErrorOut} for code in status_codes}


class HealthOut(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    host_id: str
    zenoh_open: bool
    targets_online: int
    telemetry_lost: dict[str, int] = Field(
        default_factory=dict,
        description="telemetry samples per stage the host never received (sequence gaps)",
    )


class TargetOut(_Out):
    id: str
    online: bool
    since_s: float = Field(description="wall-clock time of the last online/offline change [s]")
    reason: str = ""
    state: str | None = None
    position_m: float | None = None
    active: dict[str, Any] = Field(default_factory=dict)
    status_age_s: float | None = None


class TargetsOut(BaseModel):
    targets: list[TargetOut]


class StatusOut(StatusMsg):
    """A target's status (``cmd/status``), as the target sends it."""


class TargetIn(_In):
    """Body of ``POST /stop``, ``/estop``, ``/reset`` (optional)."""

    target: Name | None = None


class CommandOut(BaseModel):
    target: str
    result: dict[str, Any]


class EstopOut(BaseModel):
    targets: list[CommandOut]


class RegistryItem(_Out):
    name: str
    kind: str
    modified_s: float
    description: str = ""


class RegistryListOut(BaseModel):
    items: list[RegistryItem]


class UploadOut(BaseModel):
    kind: str
    name: str
    created: bool


class RegistryDocOut(BaseModel):
    kind: str
    name: str
    document: dict[str, Any]
    yaml: str


class ShaperDocOut(RegistryDocOut):
    impulses: list[dict[str, float]]
    duration_s: float
    modes: list[dict[str, Any]]
    sensitivity: dict[str, Any] = Field(
        description='{"freq_hz": [...], "curves": [{"zeta", "v": [...]}]}: V(f, ζ)'
    )


class DeployIn(_In):
    """``POST /deploy``: registry names, validated together, applied all or nothing."""

    target: Name | None = None
    controller: Name | None = None
    shaper: Name | None = None
    plant: Name | None = None
    limits: Name | None = None
    clear_shaper: bool = False


class DeployOut(BaseModel):
    target: str
    active: dict[str, Any]


class MoveAccepted(BaseModel):
    id: str
    state: Literal["queued", "running", "done", "failed", "aborted"]
    run_id: str | None


class MoveOut(BaseModel):
    id: str
    target: str
    state: Literal["queued", "running", "done", "failed", "aborted"]
    phase: str = Field(description="while running: moving | transferring | analyzing")
    run_id: str | None
    start_tick: int | None = Field(
        None, description="the target's tick (telemetry seq) at which the move started"
    )
    reason: str
    request: dict[str, Any]
    created_s: float
    started_s: float | None
    ended_s: float | None
    duration_s: float | None = Field(description="the profile's duration [s]")
    metrics: dict[str, Any] | None = Field(
        description="residual_vibration_m, rise_time_s, settling_time_s, "
        "peak_following_error_m, ... (pipelines.metrics.move_metrics)"
    )
    run_stored: bool
    run_error: str
    offline_s: float | None = Field(
        None, description="when the target went unreachable during the move [s, epoch]"
    )
    outcome_pending: bool = Field(
        False,
        description="failed by an outage; reconciled with the target's record when it is back",
    )
    outage: str = Field(
        "", description="when the target was unreachable and where the outcome came from"
    )


class RunOut(_Out):
    run_id: str
    stage_id: str
    size_bytes: int
    sha256: str
    pulled_s: float
    move_id: str | None = None
    tag: str | None = None
    metrics: dict[str, Any] | None = None
    report: list[str] = Field(default_factory=list)


class RunsOut(BaseModel):
    runs: list[RunOut]
