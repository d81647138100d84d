"""What keeps ``POST /moves`` quick: the command path's scheduling (host.priority), the
routes built before the first request (host.api.warm), and an idle telemetry hub that
leaves the event loop alone (host.telemetry)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import textwrap

import numpy as np

from common.wire import SAMPLE_DTYPE
from host.telemetry import TelemetryHub

_CHILD = textwrap.dedent(
    """
    import json, os, threading
    from host.priority import apply_command_priority

    stop = threading.Event()
    plain = threading.Thread(target=stop.wait, name="plain")  # stays ordinary
    kept = threading.Thread(target=stop.wait, name="kept")  # raised with the loop
    plain.start(); kept.start()
    report = apply_command_priority(1, (kept.native_id,))
    later = []
    after = threading.Thread(target=lambda: later.append(os.sched_getscheduler(0)))
    after.start(); after.join()  # started by the raised thread after the change
    policy = {
        "main": os.sched_getscheduler(0),
        "plain": os.sched_getscheduler(plain.native_id),
        "kept": os.sched_getscheduler(kept.native_id),
        "after": later[0],
    }
    stop.set()
    print(json.dumps({"report": report, "policy": policy}))
    """
)


def test_command_path_priority_leaves_batch_threads_ordinary():
    """In a child process (the test's own threads keep their policy): the calling
    thread and the kept one at SCHED_FIFO, a Python thread not named stays ordinary,
    and a thread started afterwards is ordinary again (SCHED_RESET_ON_FORK). Where
    SCHED_FIFO is not permitted the report says so and nothing changes."""
    import os

    out = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=60, check=True
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    report, policy = got["report"], got["policy"]
    reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
    assert policy["plain"] == os.SCHED_OTHER
    assert policy["after"] == os.SCHED_OTHER
    if report["sched_fifo"]:
        assert report["priority"] == 1 and report["threads"] >= 2  # caller and kept
        assert policy["main"] & ~reset == os.SCHED_FIFO
        assert policy["kept"] & ~reset == os.SCHED_FIFO
    else:
        assert report["notes"] and "not permitted" in report["notes"][0]
        assert policy["main"] == policy["kept"] == os.SCHED_OTHER


def test_routes_are_built_before_the_first_request(tmp_path):
    """warm_routes builds each included router's routes and reads each endpoint's
    source context, which FastAPI otherwise does in the first request to reach it."""
    import fastapi.routing

    from host.api.main import create_app
    from host.api.routes.moves import start_move
    from host.api.warm import warm_routes
    from host.core.config import load_settings

    app = create_app(load_settings(None, data_dir=str(tmp_path), token="t0ken-for-tests"))
    assert warm_routes(app) >= 40  # every endpoint of the API
    cache = getattr(fastapi.routing, "_endpoint_context_cache", None)
    if cache is not None:
        assert id(start_move) in cache
    for route in app.router.routes:
        if hasattr(route, "effective_candidates"):
            # built: the next call returns the same list (no rebuild in a request)
            assert route.effective_candidates() is route.effective_candidates()


def _batch(seq0: int, n: int) -> np.ndarray:
    b = np.zeros(n, dtype=SAMPLE_DTYPE)
    b["seq"] = np.arange(seq0, seq0 + n)
    b["t_s"] = b["seq"] / 1000.0
    return b


class _CountingLoop:
    """An event loop stand-in that counts what the telemetry worker hands it."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.calls = 0

    def is_closed(self) -> bool:
        return False

    def call_soon_threadsafe(self, fn, *args):
        self.calls += 1
        return self.loop.call_soon_threadsafe(fn, *args)


def test_idle_hub_keeps_history_without_waking_the_loop():
    """No stream client: batches go into history and the loop is not called (an idle
    host's loop slept through ~50 wake-ups a second per stage); a client that connects
    then starts with the recent points, and the next batch is pushed to it once."""

    async def main():
        counting = _CountingLoop(asyncio.get_running_loop())
        hub = TelemetryHub(rate_hz=50.0, history=5)
        hub.bind(counting)  # type: ignore[arg-type]
        for k in range(10):  # 200 samples at 1 kHz: 10 points, seq 0, 20, ... 180
            hub.on_batch("s1", _batch(20 * k, 20))
        idle_calls = counting.calls
        stream = hub.stream("s1", heartbeat_s=5.0)
        await anext(stream)  # the hello: the client is registered
        first = await asyncio.wait_for(anext(stream), 1.0)  # the recent history
        hub.on_batch("s1", _batch(200, 20))
        await asyncio.sleep(0)
        second = await asyncio.wait_for(anext(stream), 1.0)
        await stream.aclose()
        return idle_calls, counting.calls, first, second

    idle_calls, calls, first, second = asyncio.run(main())
    assert idle_calls == 0
    assert calls == 1

    def seqs(text: str) -> list[int]:
        data = next(line for line in text.splitlines() if line.startswith("data: "))
        return [p["seq"] for p in json.loads(data[6:])["points"]]

    assert seqs(first) == [100, 120, 140, 160, 180]  # the last 5 of history
    assert seqs(second) == [200]


_TRACE_CHILD = textwrap.dedent(
    """
    import asyncio, gc
    from host import trace

    trace.install()
    trace.mark("move_route", id="m1")

    async def main():
        await asyncio.sleep(0)
        sum(range(3_000_000))  # a callback of the loop longer than 1 ms

    asyncio.run(main())
    gc.collect()
    trace.dump()
    """
)


def test_trace_is_written_only_when_asked(tmp_path):
    """LSCTL_HOST_TRACE=<file>: marks with the thread's CPU and run-queue time, garbage
    collections and slow loop callbacks, as JSON lines; without it, nothing."""
    import os

    path = tmp_path / "trace.jsonl"
    env = {**os.environ, "LSCTL_HOST_TRACE": str(path)}
    subprocess.run([sys.executable, "-c", _TRACE_CHILD], env=env, timeout=60, check=True)
    events = [json.loads(line) for line in path.read_text().splitlines()]
    names = {e["ev"] for e in events}
    assert {"move_route", "gc_start", "gc_stop", "slow_callback"} <= names
    mark = next(e for e in events if e["ev"] == "move_route")
    assert mark["id"] == "m1" and mark["th"] == "MainThread"
    assert mark["cpu_ms"] >= 0 and mark["rq_ms"] >= 0
    assert any(e["ev"] == "slow_callback" and e["dt_ms"] > 1.0 for e in events)
    env.pop("LSCTL_HOST_TRACE")
    quiet = tmp_path / "quiet"
    quiet.mkdir()
    subprocess.run([sys.executable, "-c", _TRACE_CHILD], env=env, cwd=quiet, timeout=60, check=True)
    assert list(quiet.iterdir()) == []
