"""Opt-in timing trace of the host process: ``LSCTL_HOST_TRACE=<file>``.

With the variable set, the host keeps a list of events (``time.monotonic()`` [s],
thread name, event name, fields) and writes them to ``<file>`` as JSON lines when it
shuts down. ``time.monotonic`` is the system's ``CLOCK_MONOTONIC``, so the events
line up with a client's and a target's timestamps on the same machine
(``bench_host`` does that with ``LSCTL_BENCH_HOST_TRACE``).

Events: a request's way through the host (``http_in``, ``move_route``,
``move_status``, ``move_profile``, ``query_sent``, ``query_reply`` (Zenoh's thread),
``query_resolved``, ``http_out``), the move tracker's collection of a finished move
(``collect_*``), garbage collections (``gc_start`` / ``gc_stop`` with the generation),
event-loop callbacks longer than :data:`SLOW_CALLBACK_S` (``slow_callback``, with
the callback's name) and the telemetry worker's batches (``telemetry``, with the
decode time). Without the variable :func:`mark` is a test of a module constant
and nothing is kept.
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

__all__ = ["ENABLED", "SLOW_CALLBACK_S", "TraceMiddleware", "dump", "install", "mark"]

_PATH = os.environ.get("LSCTL_HOST_TRACE") or None
#: True when the trace is on (``LSCTL_HOST_TRACE`` names a file).
ENABLED = _PATH is not None
#: An event-loop callback longer than this is traced [s].
SLOW_CALLBACK_S = 0.001

_events: list[tuple[float, str, str, dict[str, Any]]] = []


def mark(name: str, **fields: Any) -> None:
    """Trace event ``name`` now (nothing when the trace is off).

    Each event also carries the calling thread's CPU time and its time spent
    runnable but waiting for a CPU (``/proc/thread-self/schedstat``) [ms]: between
    two events of one thread, wall time minus both is time it was blocked (on the
    GIL, or idle).
    """
    if ENABLED:
        t = time.monotonic()
        try:
            with open("/proc/thread-self/schedstat", "rb") as f:
                run_ns, wait_ns = f.read().split()[:2]
            fields["cpu_ms"] = int(run_ns) * 1e-6
            fields["rq_ms"] = int(wait_ns) * 1e-6
        except (OSError, ValueError):
            pass
        # list.append is atomic under the GIL: any thread may mark.
        _events.append((t, threading.current_thread().name, name, fields))


def install() -> None:
    """Trace garbage collections and slow event-loop callbacks (when the trace is on).

    Called once, before the server starts; the callback timing wraps
    ``asyncio.events.Handle._run`` (a debugging aid: two clock reads per callback).
    """
    if not ENABLED:
        return
    import asyncio.events
    import gc

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            mark("gc_start", gen=info["generation"])
        else:
            mark("gc_stop", gen=info["generation"], collected=info["collected"])

    gc.callbacks.append(on_gc)
    handle_run = asyncio.events.Handle._run

    def timed_run(self: asyncio.events.Handle) -> None:
        t0 = time.monotonic()
        handle_run(self)
        dt_s = time.monotonic() - t0
        if dt_s > SLOW_CALLBACK_S:
            _events.append((t0, "loop", "slow_callback", {"dt_ms": dt_s * 1e3, "cb": _name(self)}))

    asyncio.events.Handle._run = timed_run  # type: ignore[method-assign]


def _name(handle: Any) -> str:
    cb = getattr(handle, "_callback", None)
    task = getattr(cb, "__self__", None)
    coro = getattr(task, "get_coro", None)
    if coro is not None:
        c = coro()
        return getattr(c, "__qualname__", repr(c))
    return getattr(cb, "__qualname__", repr(cb))


def dump() -> None:
    """Write the events kept so far to the trace file (JSON lines) and forget them."""
    if not ENABLED:
        return
    events = list(_events)
    del _events[: len(events)]
    with open(_PATH, "a", encoding="utf-8") as f:  # type: ignore[arg-type]
        for t, thread, name, fields in events:
            f.write(json.dumps({"t": t, "th": thread, "ev": name, **fields}, default=str) + "\n")


class TraceMiddleware:
    """ASGI middleware marking ``http_in`` (the app called) and ``http_out`` (the
    response's last body chunk handed to the server) of every HTTP request."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        mark("http_in", method=scope.get("method"), path=path)

        async def traced_send(message: Any) -> None:
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body"):
                mark("http_out", path=path)

        await self.app(scope, receive, traced_send)
