"""``GET /health``: is the service up (no Zenoh round trip)."""

from __future__ import annotations

from fastapi import APIRouter

from common import __version__
from host.api.deps import ServicesDep
from host.api.schemas import HealthOut

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthOut)
async def health(services: ServicesDep) -> HealthOut:
    """Liveness of the host itself."""
    zenoh = services.zenoh
    return HealthOut(
        version=__version__,
        host_id=zenoh.host_id,
        zenoh_open=zenoh.is_open,
        targets_online=sum(1 for t in zenoh.targets.values() if t.online),
        telemetry_lost=dict(services.hub.gaps),
    )
