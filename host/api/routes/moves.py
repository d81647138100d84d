"""``POST /moves`` (202) and ``GET /moves/{id}``: moves and their outcome."""

from __future__ import annotations

from fastapi import APIRouter, status

from common.schemas import MoveRequest
from host.api.deps import AuthDep, MovesDep
from host.api.schemas import ErrorOut, MoveAccepted, MoveOut

__all__ = ["router"]

router = APIRouter(prefix="/moves", tags=["moves"])
_ERRORS = {
    401: {"model": ErrorOut},
    403: {"model": ErrorOut},
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
}


@router.post(
    "", response_model=MoveAccepted, status_code=status.HTTP_202_ACCEPTED, responses=_ERRORS
)
async def start_move(body: MoveRequest, _auth: AuthDep, moves: MovesDep) -> MoveAccepted:
    """Start a move; refused when the target is offline, in FAULT, busy, or the move
    would break its limits. Deploys the named shaper first if another one is active."""
    rec = await moves.start(body)
    return MoveAccepted(id=rec.id, state=rec.state, run_id=rec.run_id)  # type: ignore[arg-type]


@router.get("", response_model=list[MoveOut])
async def list_moves(moves: MovesDep) -> list[MoveOut]:
    """Moves this host started since it started, oldest first."""
    return [MoveOut(**r.to_dict()) for r in moves.all()]


@router.get("/{move_id}", response_model=MoveOut, responses=_ERRORS)
async def get_move(move_id: str, moves: MovesDep) -> MoveOut:
    """State (queued | running | done | failed | aborted), reason and metrics."""
    return MoveOut(**moves.get(move_id).to_dict())
