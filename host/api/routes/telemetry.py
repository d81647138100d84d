"""``GET /telemetry/stream``: live telemetry, decimated to ~50 Hz, as Server-Sent Events."""

from __future__ import annotations

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse

from common import wire
from common.errors import NotFoundError
from host.api.deps import HubDep, ZenohDep
from host.api.schemas import ErrorOut

__all__ = ["router"]

router = APIRouter(prefix="/telemetry", tags=["telemetry"])


@router.get(
    "/stream",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {}}},
        404: {"model": ErrorOut},
        422: {"model": ErrorOut},
    },
)
async def stream(
    hub: HubDep,
    zenoh: ZenohDep,
    target: str | None = Query(None, description="one stage; all stages when omitted"),
) -> StreamingResponse:
    """``event: telemetry`` with ``{"target", "points": [{"t_s", "ref_m", "base_m",
    "tip_m", "defl_m", ...}]}``; a comment line every second keeps the stream alive."""
    if target is not None:
        wire.validate_stage_id(target)
        if target not in zenoh.targets:
            raise NotFoundError(f"target {target!r} is unknown", field="target")
    return StreamingResponse(
        hub.stream(target),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
