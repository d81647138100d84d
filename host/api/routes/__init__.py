"""One router per resource; ``ROUTERS`` lists them in the order the docs show them."""

from __future__ import annotations

from host.api.routes import (
    controllers,
    deploy,
    health,
    limits,
    moves,
    plants,
    runs,
    shapers,
    status,
    targets,
    telemetry,
)

__all__ = ["ROUTERS"]

ROUTERS = [
    health.router,
    targets.router,
    status.router,
    controllers.router,
    shapers.router,
    plants.router,
    limits.router,
    deploy.router,
    moves.router,
    runs.router,
    telemetry.router,
]
