"""``GET /status`` and the state commands ``POST /stop``, ``/estop``, ``/reset``."""

from __future__ import annotations

import asyncio
import logging

from fastapi import APIRouter, Query, Request

from common.errors import LsctlError, StateError
from host.api.deps import AuthDep, ZenohDep
from host.api.schemas import CommandOut, EstopOut, StatusOut, TargetIn, error_responses
from host.core.security import auth_error
from host.zenoh_client import ZenohClient

__all__ = ["router"]

router = APIRouter(tags=["status"])
log = logging.getLogger("lsctl.host")

TargetQuery = Query(None, description="stage id; may be omitted when one target is online")
_ERRORS = error_responses(401, 403, 404, 409, 422)


def _target(query: str | None, body: TargetIn | None) -> str | None:
    return query if query is not None else (body.target if body is not None else None)


async def _command(zenoh: ZenohClient, target: str | None, command: str) -> CommandOut:
    """Send the argument-less state ``command`` to the stage ``target`` resolves to."""
    stage = zenoh.resolve(target)
    return CommandOut(target=stage, result=await zenoh.command(stage, command, {}))


@router.get("/status", response_model=StatusOut, responses=_ERRORS)
async def get_status(zenoh: ZenohDep, target: str | None = TargetQuery) -> StatusOut:
    """The target's status, asked for now (``cmd/status``)."""
    stage = zenoh.resolve(target)
    return StatusOut(**await zenoh.status(stage))


@router.post("/stop", response_model=CommandOut, responses=_ERRORS)
async def stop(
    _auth: AuthDep,
    zenoh: ZenohDep,
    body: TargetIn | None = None,
    target: str | None = TargetQuery,
) -> CommandOut:
    """Controlled stop of the move in progress (it ends ``aborted``)."""
    return await _command(zenoh, _target(target, body), "stop")


@router.post("/reset", response_model=CommandOut, responses=_ERRORS)
async def reset(
    _auth: AuthDep,
    zenoh: ZenohDep,
    body: TargetIn | None = None,
    target: str | None = TargetQuery,
) -> CommandOut:
    """Leave FAULT (back to ACTIVE, holding the current position)."""
    return await _command(zenoh, _target(target, body), "reset")


def _check_estop_origin(request: Request) -> None:
    """Refuse a browser's cross-site e-stop (a page of another origin): 403.

    ``POST /estop`` needs no token (docs/reliability.md, "E-stop without the token"),
    so a page on another site could otherwise e-stop the stage through a visitor's
    browser. Browsers send ``Origin`` on every cross-origin POST; curl and the CLI send
    none, the console sends its own.
    """
    origin = request.headers.get("origin")
    if origin is None:
        return
    own = f"{request.url.scheme}://{request.headers.get('host', '')}"
    if origin != own:
        raise auth_error(
            403, f"e-stop from a page of another origin ({origin[:80]}) refused", field="Origin"
        )


@router.post("/estop", response_model=EstopOut, responses=_ERRORS)
async def estop(
    request: Request,
    zenoh: ZenohDep,
    body: TargetIn | None = None,
    target: str | None = TargetQuery,
) -> EstopOut:
    """E-stop: FAULT, output 0, amplifier off. Without ``target``: every online target.

    No token needed (any token given is ignored): stopping can only make the stage
    safer, and a person at the stage must never be kept from it by a login. Reset
    needs the token. A cross-origin browser request (``Origin`` not this host's) is
    refused with 403."""
    _check_estop_origin(request)
    client = request.client.host if request.client else "?"
    log.warning("e-stop requested from %s", client)
    name = _target(target, body)
    if name is not None:
        stages = [zenoh.resolve(name)]
    else:
        stages = sorted(s for s, t in zenoh.targets.items() if t.online)
        if not stages:
            raise StateError("no target is online", field="target")
    results = await asyncio.gather(
        *(zenoh.command(s, "estop", {}) for s in stages), return_exceptions=True
    )
    out = []
    for stage, res in zip(stages, results, strict=True):
        if isinstance(res, LsctlError):
            raise res
        if isinstance(res, BaseException):
            raise res
        out.append(CommandOut(target=stage, result=res))
    return EstopOut(targets=out)
