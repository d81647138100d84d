"""Build the host's FastAPI app: :func:`create_app` (and nothing else happens here).

The lifespan opens the Zenoh session (in a worker thread, after any fork the
server may do) and builds the services; errors map to status codes in one
place: ValidationError 422, NotFoundError 404, StateError 409,
LsctlTimeoutError 504, any other LsctlError 400. A body is always
``{"detail": {"type", "message", "field"}}``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from common import __version__
from common.errors import (
    LsctlError,
    LsctlTimeoutError,
    NotFoundError,
    StateError,
    ValidationError,
)
from common.pydantic_errors import describe_errors
from host.api.deps import Services
from host.api.routes import ROUTERS, design, run_views, sysid, tune_jobs
from host.core.config import Settings, token_file
from host.core.security import BodySizeLimitMiddleware, ensure_token
from host.moves import MoveTracker
from host.registry import Registry
from host.runstore import RunStore
from host.telemetry import TelemetryHub
from host.zenoh_client import ZenohClient

__all__ = ["create_app", "error_status"]

log = logging.getLogger("lsctl.host")

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


def error_status(err: LsctlError) -> int:
    """HTTP status of an lsctl error."""
    if isinstance(err, NotFoundError):
        return 404
    if isinstance(err, StateError):
        return 409
    if isinstance(err, LsctlTimeoutError):
        return 504
    if isinstance(err, ValidationError):
        return 422
    return 400


def _request_error(err: RequestValidationError) -> dict:
    message, first = describe_errors(
        err.errors(), drop_loc=("body", "query", "path"), no_loc="body", with_input=True
    )
    return {"type": "ValidationError", "message": message, "field": first}


def _document_body_errors(app: FastAPI) -> None:
    """Say in the OpenAPI schema that every operation with a body may answer 400 (body
    not parseable) and 413 (over ``max_body_bytes``), with the usual error body."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = base()
        error = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorOut"}}}
        for ops in spec.get("paths", {}).values():
            for op in ops.values():
                if not isinstance(op, dict) or "requestBody" not in op:
                    continue
                responses = op.setdefault("responses", {})
                responses.setdefault("400", {"description": "Body not parseable", "content": error})
                responses.setdefault("413", {"description": "Body too large", "content": error})
        return spec

    app.openapi = openapi  # type: ignore[method-assign]


def create_app(settings: Settings) -> FastAPI:
    """The host's ASGI app for ``settings`` (build a fresh one per server or test).

    Parameters
    ----------
    settings : Settings
        Bind address, Zenoh endpoints, data directory, token, limits.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        import asyncio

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
        app.state.services = Services(settings, token, zenoh, registry, runs, moves, hub)
        try:
            yield
        finally:
            app.state.services = None
            await moves.close()
            await zenoh.stop()

    app = FastAPI(
        title="lsctl host",
        version=__version__,
        description="Upload controllers and input shapers, start moves on servo stages, "
        "pull and analyse their runs. Mutating endpoints need `Authorization: Bearer <token>`.",
        lifespan=lifespan,
    )
    app.add_middleware(BodySizeLimitMiddleware, max_bytes=settings.max_body_bytes)

    @app.exception_handler(LsctlError)
    async def _lsctl_error(_request: Request, err: LsctlError) -> JSONResponse:
        return JSONResponse({"detail": err.to_dict()}, status_code=error_status(err))

    @app.exception_handler(RequestValidationError)
    async def _bad_request(_request: Request, err: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": _request_error(err)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, err: StarletteHTTPException) -> JSONResponse:
        detail = err.detail
        if not isinstance(detail, dict):
            text = str(detail)
            field = "body" if "body" in text.lower() else None
            detail = {"type": "HTTPError", "message": text, "field": field}
        return JSONResponse(
            {"detail": detail}, status_code=err.status_code, headers=getattr(err, "headers", None)
        )

    @app.exception_handler(RecursionError)
    async def _too_deep(_request: Request, _err: RecursionError) -> JSONResponse:
        return JSONResponse(
            {
                "detail": {
                    "type": "ValidationError",
                    "message": "body is nested too deeply",
                    "field": "body",
                }
            },
            status_code=422,
        )

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, err: Exception) -> JSONResponse:
        log.exception("unexpected error")
        return JSONResponse(
            {
                "detail": {
                    "type": type(err).__name__,
                    "message": f"internal error: {err}",
                    "field": None,
                }
            },
            status_code=500,
        )

    for router in (*ROUTERS, design.router, run_views.router, sysid.router, tune_jobs.router):
        app.include_router(router)
    _document_body_errors(app)

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
