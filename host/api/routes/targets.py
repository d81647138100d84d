"""``GET /targets``: every target seen, online or offline (liveliness + status age)."""

from __future__ import annotations

from fastapi import APIRouter

from host.api.deps import ZenohDep
from host.api.schemas import TargetOut, TargetsOut

__all__ = ["router"]

router = APIRouter(tags=["targets"])


@router.get("/targets", response_model=TargetsOut)
async def list_targets(zenoh: ZenohDep) -> TargetsOut:
    """Targets known to this host; ``online`` follows a change within ~1.5 s."""
    items = [TargetOut(**t.summary()) for _, t in sorted(zenoh.targets.items())]
    return TargetsOut(targets=items)
