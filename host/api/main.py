"""Build the host's FastAPI app: :func:`create_app` (and nothing else happens here).

The :func:`lifespan` opens the Zenoh session (in a worker thread, after any fork
the server may do) and builds the services; the error handlers are
:mod:`host.api.errors` (a body is always ``{"detail": {"type", "message", "field"}}``).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from common import __version__
from host import trace
from host.api.deps import Services
from host.api.errors import document_body_errors, error_status, install_error_handlers
from host.api.routes import ROUTERS, design, run_views, sysid, tune_jobs
from host.core.config import Settings, token_file
from host.core.security import BodySizeLimitMiddleware, ensure_token
from host.moves import MoveTracker
from host.registry import Registry
from host.runstore import RunStore
from host.telemetry import TelemetryHub
from host.zenoh_client import ZenohClient

__all__ = ["create_app", "error_status", "lifespan"]

log = logging.getLogger("lsctl.host")

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Build the services of ``app.state.settings`` for the server's life, then close them.

    Sets ``app.state.services`` (:class:`host.api.deps.Services`) until shutdown.
    """
    settings: Settings = app.state.settings
    data_dir = Path(settings.data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    configured = settings.token.get_secret_value() if settings.token else None
    token = ensure_token(configured, token_file(data_dir))
    if configured is None:
        log.info("no token configured: the token is in %s", token_file(data_dir))
    zenoh = ZenohClient(
        settings.zenoh,
        settings.host_id,
        offline_after_s=settings.offline_after_s,
        command_timeout_s=settings.command_timeout_s,
        zenoh_config=settings.zenoh_config,
    )
    hub = TelemetryHub(
        settings.telemetry_rate_hz,
        buffer_s=settings.telemetry_buffer_s,
        replay_s=settings.telemetry_replay_s,
    )
    hub.bind(asyncio.get_running_loop())
    zenoh.subscribe("telemetry", hub.on_batch)
    hub.on_demand = zenoh.set_telemetry_demand(hub.has_clients)
    registry = Registry(data_dir / "registry")
    runs = RunStore(data_dir, zenoh)
    moves = MoveTracker(
        zenoh,
        registry,
        runs,
        run_wait_s=settings.run_wait_s,
        deploy_timeout_s=settings.deploy_timeout_s,
        store_dir=data_dir / "moves",
    )
    await zenoh.start()
    if getattr(app.state, "command_priority", False):  # set by host.__main__.serve only
        from host.priority import apply_command_priority

        worker = zenoh.telemetry_thread_id
        rt = apply_command_priority(settings.rt_priority, () if worker is None else (worker,))
        log.info("command path scheduling: %s", rt)
    app.state.services = Services(settings, token, zenoh, registry, runs, moves, hub)
    try:
        yield
    finally:
        app.state.services = None
        await moves.close()
        await zenoh.stop()
        trace.dump()


def create_app(settings: Settings) -> FastAPI:
    """The host's ASGI app for ``settings`` (build a fresh one per server or test).

    Parameters
    ----------
    settings : Settings
        Bind address, Zenoh endpoints, data directory, token, limits.
    """
    app = FastAPI(
        title="lsctl host",
        version=__version__,
        description="Upload controllers and input shapers, start moves on servo stages, "
        "pull and analyse their runs. Mutating endpoints need `Authorization: Bearer <token>`.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=settings.max_body_bytes)
    if trace.ENABLED:  # LSCTL_HOST_TRACE: the outermost layer, so it sees the whole request
        app.add_middleware(trace.TraceMiddleware)
    install_error_handlers(app)
    for router in (*ROUTERS, design.router, run_views.router, sysid.router, tune_jobs.router):
        app.include_router(router)
    document_body_errors(app)

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
