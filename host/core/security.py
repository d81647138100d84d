"""Request security: bearer token on mutating endpoints, request body size limit.

A missing or malformed ``Authorization`` header gets 401 (with
``WWW-Authenticate: Bearer``); a well-formed header with the wrong token gets
403. Tokens are compared with :func:`hmac.compare_digest` and never logged.
"""

from __future__ import annotations

import hmac
import json
import os
import secrets
from pathlib import Path

from fastapi import HTTPException, Request, status
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["BodySizeLimitMiddleware", "auth_error", "check_bearer", "ensure_token"]


def ensure_token(configured: str | None, path: Path) -> str:
    """The token the service requires: the configured one, else one kept in ``path``.

    A host started without a token generates a random one once and keeps it in
    ``path`` (mode 0600) so that local clients (the CLI) can read it, as Jupyter does.
    """
    if configured:
        return configured
    path = Path(path)
    if path.is_file():
        text = path.read_text().strip()
        if len(text) >= 8:
            return text
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.replace(tmp, path)
    return token


def auth_error(status_code: int, message: str, field: str = "Authorization") -> HTTPException:
    """The reply refusing a request's credentials: ``AuthError`` naming ``field``.

    Parameters
    ----------
    status_code : int
        401 (no or malformed credentials: with ``WWW-Authenticate: Bearer``) or 403.
    message : str
        What was refused (never the token).
    field : str
        The header at fault.
    """
    headers = (
        {"WWW-Authenticate": "Bearer"} if status_code == status.HTTP_401_UNAUTHORIZED else None
    )
    return HTTPException(
        status_code,
        detail={"type": "AuthError", "message": message, "field": field},
        headers=headers,
    )


def check_bearer(request: Request, expected: str) -> None:
    """Raise 401/403 unless the request carries ``Authorization: Bearer <expected>``."""
    header = request.headers.get("authorization")
    if not header:
        raise auth_error(status.HTTP_401_UNAUTHORIZED, "missing Authorization: Bearer <token>")
    scheme, _, given = header.partition(" ")
    given = given.strip()
    if scheme.lower() != "bearer" or not given or " " in given:
        raise auth_error(
            status.HTTP_401_UNAUTHORIZED,
            "malformed Authorization header: expected 'Bearer <token>'",
        )
    if not hmac.compare_digest(given.encode(), expected.encode()):
        raise auth_error(status.HTTP_403_FORBIDDEN, "token refused")


class BodySizeLimitMiddleware:
    """Answer 413 to any request whose body exceeds ``max_bytes``.

    The declared ``Content-Length`` is checked first; a chunked body is counted
    as it arrives and buffered (bounded by ``max_bytes``) before the app sees it.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or ())
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                size = int(declared)
            except ValueError:
                await _reply(send, 400, "Content-Length is not an integer", "Content-Length")
                return
            if size > self.max_bytes:
                await self._too_large(send, size)
                return
            await self.app(scope, receive, send)
            return
        if scope.get("method") in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                await self._too_large(send, total)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replay: list[Message] = [
            {"type": "http.request", "body": b"".join(chunks), "more_body": False}
        ]

        async def _receive() -> Message:
            return replay.pop() if replay else await receive()

        await self.app(scope, _receive, send)

    async def _too_large(self, send: Send, size: int) -> None:
        await _reply(
            send,
            413,
            f"request body of {size} bytes exceeds the limit of {self.max_bytes} bytes "
            "(max_body_bytes)",
            "body",
        )


async def _reply(send: Send, code: int, message: str, field: str) -> None:
    body = json.dumps(
        {"detail": {"type": "ValidationError", "message": message, "field": field}}
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": code,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
