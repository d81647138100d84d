"""The services a request handler needs, and typed dependency aliases for them.

Every dependency is ``async def``: FastAPI runs a plain ``def`` dependency in a
worker thread, a hop that cost more than the rest of a request.

``create_app`` builds one :class:`Services` in its lifespan and keeps it in
``app.state.services``; handlers declare what they use
(``def handler(zenoh: ZenohDep, ...)``) and never reach for globals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from host.core.config import Settings
from host.core.security import check_bearer
from host.moves import MoveTracker
from host.registry import Registry
from host.runstore import RunStore
from host.telemetry import TelemetryHub
from host.zenoh_client import ZenohClient

__all__ = [
    "AuthDep",
    "HubDep",
    "MovesDep",
    "RegistryDep",
    "RunsDep",
    "Services",
    "ServicesDep",
    "SettingsDep",
    "ZenohDep",
    "require_token",
]


@dataclass
class Services:
    """Everything the host runs, built once per app (see ``create_app``)."""

    settings: Settings
    token: str
    zenoh: ZenohClient
    registry: Registry
    runs: RunStore
    moves: MoveTracker
    hub: TelemetryHub


async def get_services(request: Request) -> Services:
    services = getattr(request.app.state, "services", None)
    if services is None:
        raise HTTPException(
            503, detail={"type": "StateError", "message": "host is starting", "field": None}
        )
    return services


ServicesDep = Annotated[Services, Depends(get_services)]


async def require_token(request: Request, services: ServicesDep) -> None:
    """Dependency of every mutating endpoint: 401 without / 403 with a wrong token."""
    check_bearer(request, services.token)


AuthDep = Annotated[None, Depends(require_token)]


async def _settings(s: ServicesDep) -> Settings:
    return s.settings


async def _zenoh(s: ServicesDep) -> ZenohClient:
    return s.zenoh


async def _registry(s: ServicesDep) -> Registry:
    return s.registry


async def _runs(s: ServicesDep) -> RunStore:
    return s.runs


async def _moves(s: ServicesDep) -> MoveTracker:
    return s.moves


async def _hub(s: ServicesDep) -> TelemetryHub:
    return s.hub


SettingsDep = Annotated[Settings, Depends(_settings)]
ZenohDep = Annotated[ZenohClient, Depends(_zenoh)]
RegistryDep = Annotated[Registry, Depends(_registry)]
RunsDep = Annotated[RunStore, Depends(_runs)]
MovesDep = Annotated[MoveTracker, Depends(_moves)]
HubDep = Annotated[TelemetryHub, Depends(_hub)]
