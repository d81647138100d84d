"""The host API's error handlers: every error answers ``{"detail": {"type", "message", "field"}}``.

Status codes: ValidationError 422, NotFoundError 404, StateError 409,
LsctlTimeoutError 504, any other LsctlError 400; a request pydantic refuses 422,
a body nested too deeply 422, Starlette's HTTP errors their own code, anything
else 500. :func:`install_error_handlers` adds them to an app, and
:func:`document_body_errors` says in its OpenAPI schema that a body may be
refused with 400 or 413.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from common.errors import (
    LsctlError,
    LsctlTimeoutError,
    NotFoundError,
    StateError,
    ValidationError,
)
from common.pydantic_errors import describe_errors

__all__ = ["document_body_errors", "error_status", "install_error_handlers"]

log = logging.getLogger("lsctl.host")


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


async def _lsctl_error(_request: Request, err: LsctlError) -> JSONResponse:
    return JSONResponse({"detail": err.to_dict()}, status_code=error_status(err))


async def _bad_request(_request: Request, err: RequestValidationError) -> JSONResponse:
    return JSONResponse({"detail": _request_error(err)}, status_code=422)


async def _http_error(_request: Request, err: StarletteHTTPException) -> JSONResponse:
    detail = err.detail
    if not isinstance(detail, dict):
        text = str(detail)
        field = "body" if "body" in text.lower() else None
        detail = {"type": "HTTPError", "message": text, "field": field}
    return JSONResponse(
        {"detail": detail}, status_code=err.status_code, headers=getattr(err, "headers", None)
    )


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


#: Exception class -> handler, in the order they are added.
_HANDLERS = (
    (LsctlError, _lsctl_error),
    (RequestValidationError, _bad_request),
    (StarletteHTTPException, _http_error),
    (RecursionError, _too_deep),
    (Exception, _unexpected),
)


def install_error_handlers(app: FastAPI) -> None:
    """Add the handlers above to ``app``."""
    for exc_class, handler in _HANDLERS:
        app.add_exception_handler(exc_class, handler)  # type: ignore[arg-type]


def document_body_errors(app: FastAPI) -> None:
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
