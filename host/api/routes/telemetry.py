"""``GET /telemetry/stream``: live telemetry, decimated to ~50 Hz, as Server-Sent Events.

Lossless while the client's points are in the host's history (``host.telemetry``):
every event has an ``id:``, and a client that reconnects with ``Last-Event-ID``
(EventSource does so by itself) gets the points after it; points lost all the
same are reported as ``event: gap``.
"""

from __future__ import annotations

from fastapi import APIRouter, Header, Query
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
    last_event_id: str | None = Header(
        None,
        alias="Last-Event-ID",
        description="resume after this event id (``stage:seq[,stage:seq...]``)",
    ),
) -> StreamingResponse:
    """``event: telemetry`` with ``{"target", "points": [{"t_s", "ref_m", "base_m",
    "tip_m", "defl_m", ...}]}`` and ``id: stage:seq[,...]``; ``event: gap`` with
    ``{"target", "lost_points", "from_seq", "to_seq"}`` for points this client lost;
    ``retry:`` once, a comment line every second of silence keeps the stream alive."""
    if target is not None:
        wire.validate_stage_id(target)
        if target not in zenoh.targets:
            raise NotFoundError(f"target {target!r} is unknown", field="target")
    return StreamingResponse(
        hub.stream(target, last_event_id=last_event_id),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
