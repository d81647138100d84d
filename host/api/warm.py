"""Build what FastAPI builds on a route's first request before the server takes any.

FastAPI (0.168) builds the effective routes of an included router the first time
a request is matched against it (a pydantic ``TypeAdapter`` per parameter and
response model), and reads each endpoint's source lines (``inspect``) the first
time it is called, for its error messages. On this machine the first
``POST /moves`` after start-up spent 30 ms of CPU on that (51 ms of wall time,
four garbage collections), the first of 100 moves in ``bench_host`` and the
first move a user makes. :func:`warm_routes` does it once at start-up (0.4 s).

Both are FastAPI internals, reached by duck typing: an attribute that is not
there is skipped, so a FastAPI without them costs nothing here.
"""

from __future__ import annotations

from typing import Any

__all__ = ["warm_routes"]


def warm_routes(app: Any) -> int:
    """Build every route's request-time state of ``app``; return how many routes.

    Parameters
    ----------
    app : fastapi.FastAPI
    """
    import fastapi.routing

    extract = getattr(fastapi.routing, "_extract_endpoint_context", None)
    seen = 0
    stack = list(app.router.routes)
    while stack:
        route = stack.pop()
        for name in ("effective_candidates", "effective_low_priority_routes"):
            build = getattr(route, name, None)
            if callable(build):
                stack.extend(build())
        endpoint = getattr(getattr(route, "original_route", route), "endpoint", None)
        if endpoint is not None:
            seen += 1
            if callable(extract):
                extract(endpoint)
    return seen
