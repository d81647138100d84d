"""Benchmark: the host's latency from ``POST /moves`` to the move's first tick, and
``GET /status`` under 50 concurrent clients against ``GET /health``.

A real simulated target (real-time clock) and a real host run on loopback as
separate processes (``host.stack.LocalStack``). This process listens to the
target's telemetry with its own Zenoh session (into a ring channel its main thread
drains between moves: no callback thread of this process competes for the GIL with
the request being timed).

1. Move latency: 200 moves of 1 mm (ramp at 1 m/s, no dwell), alternating
   direction, one after the other. For each, the time from just before the
   ``POST /moves`` request is sent to the moment the target ran the move's first
   tick: the target reports that tick's number (``start_tick``, the sample's
   ``seq``); its sample carries ``t_s`` (deadline since the target clock's start)
   and ``late_us``, and the target's status gives the clock's start
   ``t0_monotonic_s`` on this machine's monotonic clock, so the tick ran at
   ``t0 + t_s + late``. Reported: p50 / p99 / max [ms] and, for reference, the
   HTTP round trip of the 202 reply. Baseline in the same run, interleaved: the
   same move sent as ``cmd/move`` straight over Zenoh from this process (what the
   host adds is HTTP, validation and the tracker). Target (issue 4): p99 ≤ 10 ms.
   The timed request goes through a minimal keep-alive HTTP/1.1 client (one
   ``sendall``, :class:`_HttpConnection`): httpx costs 2-4 ms of this process's
   CPU per request on the loaded 2-core machine, which is the client's time, not
   the host's (``LSCTL_BENCH_HOST_CLIENT=httpx`` times httpx instead).
Both target layouts are measured in turn, each with a target and a host of its own
(``LSCTL_BENCH_HOST_LAYOUTS``, default ``single,split``: the loop on the target's
main thread, or in a process of its own with ``--loop-process``), and the
direct-Zenoh baseline interleaved within each; the goals are p99 <= 10 ms and
<= 2x the direct command's p99. ``LSCTL_BENCH_HOST_MOVES`` sets the moves (200).
   ``LSCTL_BENCH_HOST_TRACE=<folder>``: the host traces itself into
   ``<folder>/host-<layout>.jsonl`` (``LSCTL_HOST_TRACE``, host/trace.py: each step of
   a request with its thread's CPU and run-queue time, garbage collections, slow
   event-loop callbacks, the telemetry worker's batches) and each timed move's
   monotonic times (request start, sent, 202, first tick; the direct ones too) go to
   ``<folder>/moves-<layout>.jsonl``, to tell what the host did during a slow one.
   The trace costs the host a few reads of /proc a request: a traced run is for
   finding where time goes, not for the figures.
2. Throughput (the first layout only): 50 concurrent asyncio clients (50 keep-alive HTTP/1.1
   connections, a minimal client) call ``GET /status`` (a Zenoh query to the target per request)
   for a fixed time, then ``GET /health`` (no Zenoh) the same way, alternating
   three rounds each. Reported: requests per second and p50/p99 latency for
   both, and the ratio status / health. The clients share the 2 cores with the
   host and the target, so absolute figures are a lower bound.
"""

from __future__ import annotations

import asyncio
import collections
import json
import os
import secrets
import socket
import tempfile
import time
from pathlib import Path

import httpx

from bench.measure import percentile

__all__ = ["run"]

MOVES = int(os.environ.get("LSCTL_BENCH_HOST_MOVES", "200"))
#: The client the timed ``POST /moves`` is sent with: ``raw`` (a minimal HTTP/1.1 client) or
#: ``httpx``.
CLIENT = os.environ.get("LSCTL_BENCH_HOST_CLIENT", "raw")
CLIENTS = 50
ROUND_S = 3.0
ROUNDS = 3
TARGET_P99_MS = 10.0
#: A folder: the host traces itself there (``LSCTL_HOST_TRACE``, host/trace.py) and each
#: timed move's monotonic times go to ``moves-<layout>.jsonl`` beside it.
TRACE_DIR = os.environ.get("LSCTL_BENCH_HOST_TRACE") or None


def _telemetry_listener(endpoint: str, stage: str):
    """Own Zenoh session on the target's telemetry; returns (session, ticks).

    The batches wait in a Zenoh ring channel (Rust side) and are decoded by this
    process's main thread when it looks a tick up (:func:`_first_tick`), between
    moves: a Python callback thread would compete for the GIL with the HTTP client
    while it sends the request being timed (its sendall of the headers and of the
    body each release the GIL; getting it back behind a callback cost up to the
    5 ms switch interval), and the time measured would be this process's own.
    """
    import zenoh

    from common.wire import telemetry_key
    from host.zenoh_client import session_config

    session = zenoh.open(session_config([endpoint]))
    sub = session.declare_subscriber(telemetry_key(stage), zenoh.handlers.RingChannel(8192))
    return session, _Ticks(sub)


class _Ticks:
    """Run time of each tick (``seq`` -> ``t_s + late``, s since the clock's t0), from the
    telemetry batches drained from the subscriber's ring channel."""

    def __init__(self, sub) -> None:
        self.sub = sub
        self.ran: dict[int, float] = {}
        self._order: collections.deque = collections.deque()

    def drain(self) -> None:
        from common.wire import decode_batch

        ran, order = self.ran, self._order
        while (sample := self.sub.try_recv()) is not None:
            batch = decode_batch(sample.payload.to_bytes())
            for seq, t_s, late_us in zip(
                batch["seq"].tolist(),
                batch["t_s"].tolist(),
                batch["late_us"].tolist(),
                strict=True,
            ):
                ran[seq] = t_s + late_us * 1e-6
                order.append(seq)
        while len(order) > 200_000:
            ran.pop(order.popleft(), None)


def _first_tick(ticks: _Ticks, tick: int | None) -> float | None:
    """Target-clock run time [s since t0] of tick ``tick``, once its telemetry is in."""
    deadline = time.monotonic() + 1.0
    while tick is not None:
        ticks.drain()
        ran = ticks.ran.get(tick)
        if ran is not None or time.monotonic() > deadline:
            return ran
        time.sleep(0.01)
    return None


def _direct_move(session, stage: str, goal: float, n: int) -> tuple[float, int | None]:
    """Baseline: ``cmd/move`` straight over Zenoh from this process, then wait for its end.

    Returns the monotonic send time and the target's ``start_tick``.
    """
    from common.schemas import MoveCommand
    from common.wire import cmd_key, decode_reply, encode_json

    cmd = MoveCommand(
        position_m=goal,
        velocity_m_s=1.0,
        dwell_s=0.0,
        tag="bench-direct",
        move_id=f"d{n}x{secrets.token_hex(3)}",
    )
    payload = encode_json(cmd.model_dump(mode="json"))
    t_send = time.monotonic()
    replies = list(session.get(cmd_key(stage, "move"), payload=payload, timeout=5.0))
    result = decode_reply(replies[0].ok.payload.to_bytes())
    while True:
        st = decode_reply(
            next(
                iter(session.get(cmd_key(stage, "status"), payload=b"{}", timeout=5.0))
            ).ok.payload.to_bytes()
        )
        if st.get("move") is None and (st.get("last_move") or {}).get("move_id") == cmd.move_id:
            return t_send, result.get("start_tick")
        time.sleep(0.005)


class _HttpConnection:
    """A minimal keep-alive HTTP/1.1 client: one blocking socket (TCP_NODELAY), each request
    written with one ``sendall``, the reply read by its ``Content-Length``.

    The timed ``POST /moves`` goes through it: httpx's Python cost in this process
    (2-4 ms a request on the loaded 2-core machine, against a raw socket, for
    ``GET /health``) is the client's, not the host's, and the direct-Zenoh baseline
    has none of it. ``LSCTL_BENCH_HOST_CLIENT=httpx`` times httpx instead.
    """

    def __init__(self, base_url: str, timeout_s: float = 30.0) -> None:
        host, port = base_url.rsplit("//", 1)[1].rsplit(":", 1)
        self._host = host
        self._addr = (host, int(port))
        self._timeout_s = timeout_s
        self._sock = self._connect()
        self._buf = b""
        self.sent_s: float | None = None  # when the last request was sent [s, monotonic]

    def _connect(self) -> socket.socket:
        sock = socket.create_connection(self._addr, timeout=self._timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock

    def ensure_open(self) -> None:
        """Connect again if the host closed the connection (uvicorn closes one idle for 5 s);
        called before a timed request, so the time never includes a reconnection."""
        import select

        readable, _, _ = select.select([self._sock], [], [], 0)
        if readable and not self._sock.recv(1, socket.MSG_PEEK):
            self._sock.close()
            self._sock = self._connect()
            self._buf = b""

    def request(
        self, method: str, path: str, body: dict | None = None, token: str | None = None
    ) -> tuple[int, dict]:
        """``(status, JSON body)`` of one request."""
        data = b"" if body is None else json.dumps(body).encode()
        head = f"{method} {path} HTTP/1.1\r\nHost: {self._host}\r\n"
        if token is not None:
            head += f"Authorization: Bearer {token}\r\n"
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n"
        self._sock.sendall(head.encode() + b"\r\n" + data)
        self.sent_s = time.monotonic()  # for LSCTL_BENCH_HOST_TRACE: the client's own delay
        while b"\r\n\r\n" not in self._buf:
            self._recv()
        raw_head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        lines = raw_head.split(b"\r\n")
        length = 0
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        while len(self._buf) < length:
            self._recv()
        payload, self._buf = self._buf[:length], self._buf[length:]
        return int(lines[0].split()[1]), json.loads(payload) if payload else {}

    def _recv(self) -> None:
        chunk = self._sock.recv(65536)
        if not chunk:
            raise ConnectionError("the host closed the connection")
        self._buf += chunk

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


def _move_latency(
    base_url: str, token: str, endpoint: str, stage: str, timeline: list | None = None
) -> dict:
    session, ticks = _telemetry_listener(endpoint, stage)
    auth = {"Authorization": f"Bearer {token}"}
    lat_ms, rtt_ms, direct_ms, missing = [], [], [], 0
    raw = None
    try:
        with httpx.Client(base_url=base_url, timeout=30.0) as http:
            status = http.get("/status").json()
            t0 = float(status["clock"]["t0_monotonic_s"])
            pos = float(status["position_m"])
            time.sleep(1.0)  # let the telemetry subscription settle
            if CLIENT == "raw":  # opened now: the host closes a connection idle for 5 s
                raw = _HttpConnection(base_url)
            for i in range(MOVES):
                goal = pos + (0.001 if i % 2 == 0 else -0.001)
                body = {"position_m": goal, "velocity_m_s": 1.0, "dwell_s": 0.0, "tag": "bench"}
                if raw is not None:
                    raw.ensure_open()
                    t_post = time.monotonic()
                    code, reply = raw.request("POST", "/moves", body, token)
                    t_reply = time.monotonic()
                    t_sent = raw.sent_s
                    if code != 202:
                        raise RuntimeError(f"POST /moves answered {code}: {reply}")
                else:
                    t_post = t_sent = time.monotonic()
                    r = http.post("/moves", json=body, headers=auth)
                    t_reply = time.monotonic()
                    r.raise_for_status()
                    reply = r.json()
                move_id = reply["id"]
                while True:  # on the timed connection when raw: it never idles
                    rec = (
                        raw.request("GET", f"/moves/{move_id}")[1]
                        if raw is not None
                        else http.get(f"/moves/{move_id}").json()
                    )
                    if rec["state"] in ("done", "failed", "aborted"):
                        break
                    time.sleep(0.005)
                if rec["state"] != "done":
                    raise RuntimeError(
                        f"bench move {move_id} ended {rec['state']}: {rec['reason']}"
                    )
                pos = goal
                rtt_ms.append((t_reply - t_post) * 1e3)
                ran = _first_tick(ticks, rec.get("start_tick"))
                if ran is None:
                    missing += 1
                else:
                    lat_ms.append((t0 + ran - t_post) * 1e3)
                if timeline is not None:
                    timeline.append(
                        {"kind": "host", "id": move_id, "t_post": t_post, "t_reply": t_reply,
                         "t_sent": t_sent,
                         "t_tick": None if ran is None else t0 + ran}
                    )  # fmt: skip
                if i % 2 == 1:  # the baseline, interleaved so both see the same load
                    goal = pos + 0.001
                    t_send, tick = _direct_move(session, stage, goal, i)
                    ran = _first_tick(ticks, tick)
                    if ran is not None:
                        direct_ms.append((t0 + ran - t_send) * 1e3)
                    if timeline is not None:
                        timeline.append(
                            {"kind": "direct", "t_post": t_send,
                             "t_tick": None if ran is None else t0 + ran}
                        )  # fmt: skip
                    goal = pos
                    t_send, tick = _direct_move(session, stage, goal, i + MOVES)
    finally:
        session.close()
        if raw is not None:
            raw.close()

    def stats(xs: list[float]) -> dict:
        return {
            "p50": percentile(xs, 50),
            "p99": percentile(xs, 99),
            "max": max(xs) if xs else float("nan"),
            "min": min(xs) if xs else float("nan"),
            "n": len(xs),
        }

    return {
        "moves": MOVES,
        "client": CLIENT,
        "measured": len(lat_ms),
        "missing_ticks": missing,
        "first_tick_ms": stats(lat_ms),
        "direct_zenoh_first_tick_ms": stats(direct_ms),
        "host_over_direct_p50": percentile(lat_ms, 50) / percentile(direct_ms, 50),
        "host_over_direct_p99": percentile(lat_ms, 99) / percentile(direct_ms, 99),
        "meets_2x_direct_p99": percentile(lat_ms, 99) <= 2.0 * percentile(direct_ms, 99),
        "http_202_ms": {"p50": percentile(rtt_ms, 50), "p99": percentile(rtt_ms, 99)},
        "target_p99_ms": TARGET_P99_MS,
        "meets_target": bool(lat_ms) and percentile(lat_ms, 99) <= TARGET_P99_MS,
    }


async def _raw_client(port: int, path: str, end: float, lat: list[float], err: list[int]) -> None:
    """One keep-alive HTTP/1.1 connection sending GET ``path`` until ``end``.

    A minimal client on purpose: httpx's AsyncClient with 50 connections tops out
    near 100 req/s on this machine (its pool, not the server, is the bottleneck).
    """
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    request = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode()
    try:
        while time.monotonic() < end:
            t = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n"):
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            await reader.readexactly(length)
            lat.append((time.perf_counter() - t) * 1e3)
            if not head.startswith(b"HTTP/1.1 200"):
                err[0] += 1
    finally:
        writer.close()


async def _hammer(base_url: str, path: str, seconds: float) -> tuple[int, list[float], int]:
    port = int(base_url.rsplit(":", 1)[1])
    lat: list[float] = []
    err = [0]
    end = time.monotonic() + seconds
    await asyncio.gather(*(_raw_client(port, path, end, lat, err) for _ in range(CLIENTS)))
    return len(lat), lat, err[0]


def _throughput(base_url: str) -> dict:
    out: dict[str, dict] = {}
    for path in ("/status", "/health"):
        out[path] = {"requests": 0, "seconds": 0.0, "lat": [], "errors": 0}
    asyncio.run(_hammer(base_url, "/health", 0.5))  # warm-up
    for _ in range(ROUNDS):
        for path in ("/status", "/health"):
            n, lat, errors = asyncio.run(_hammer(base_url, path, ROUND_S))
            acc = out[path]
            acc["requests"] += n
            acc["seconds"] += ROUND_S
            acc["lat"].extend(lat)
            acc["errors"] += errors
    result = {}
    for path, acc in out.items():
        result[path.strip("/")] = {
            "rps": acc["requests"] / acc["seconds"],
            "p50_ms": percentile(acc["lat"], 50),
            "p99_ms": percentile(acc["lat"], 99),
            "errors": acc["errors"],
            "requests": acc["requests"],
        }
    result["status_over_health_rps"] = result["status"]["rps"] / result["health"]["rps"]
    result["clients"] = CLIENTS
    return result


_LAYOUT_ARGS = {"single": ["--no-loop-process"], "split": ["--loop-process"]}


def _one_stack(layout: str, with_load: bool) -> dict:
    """A target (``layout``) and a host: move latency, and the load test if asked."""
    from host.stack import LocalStack, StackConfig

    token = secrets.token_urlsafe(16)
    timeline: list | None = None
    if TRACE_DIR is not None:
        Path(TRACE_DIR).mkdir(parents=True, exist_ok=True)
        os.environ["LSCTL_HOST_TRACE"] = str(Path(TRACE_DIR) / f"host-{layout}.jsonl")
        timeline = []
    with tempfile.TemporaryDirectory(prefix="lsctl-bench-host-") as tmp:
        stack = LocalStack(
            StackConfig(
                data_dir=Path(tmp), stage_id="bench1", token=token,
                target_args=list(_LAYOUT_ARGS[layout]),
            )
        )  # fmt: skip
        try:
            stack.start(timeout_s=90.0)
            out = {
                "moves": _move_latency(
                    stack.base_url, token, stack.zenoh_endpoint, "bench1", timeline
                )
            }
            if with_load:
                out["load"] = _throughput(stack.base_url)
        finally:
            stack.stop()
            os.environ.pop("LSCTL_HOST_TRACE", None)
    if timeline is not None:
        with open(Path(TRACE_DIR) / f"moves-{layout}.jsonl", "w") as f:  # type: ignore[arg-type]
            f.writelines(json.dumps(m) + "\n" for m in timeline)
    return out


def run() -> dict:
    """Both target layouts in turn (``LSCTL_BENCH_HOST_LAYOUTS``, default single,split),
    each with a target and a host of its own; the results as a dict."""
    import os

    layouts = os.environ.get("LSCTL_BENCH_HOST_LAYOUTS", "single,split").split(",")
    results = {name: _one_stack(name, with_load=k == 0) for k, name in enumerate(layouts)}
    lines = []
    for name, res in results.items():
        moves = res["moves"]
        fl, dz = moves["first_tick_ms"], moves["direct_zenoh_first_tick_ms"]
        lines.append(
            f"{name}: POST /moves -> first tick: p50 {fl['p50']:.2f} ms, p99 {fl['p99']:.2f} ms, "
            f"max {fl['max']:.2f} ms over {moves['measured']} moves ({moves['client']} client) "
            f"(p99 <= {TARGET_P99_MS:g} ms: {'met' if moves['meets_target'] else 'NOT met'}); "
            f"202 reply p50 {moves['http_202_ms']['p50']:.2f} ms; cmd/move straight over "
            f"Zenoh: p50 {dz['p50']:.2f} ms, p99 {dz['p99']:.2f} ms (host / direct p50 "
            f"{moves['host_over_direct_p50']:.2f}, p99 {moves['host_over_direct_p99']:.2f})"
        )
    first = results[layouts[0]]
    load = first.get("load")
    if load:
        lines.append(
            f"{CLIENTS} clients ({layouts[0]}): GET /status {load['status']['rps']:.0f} req/s "
            f"(p50 {load['status']['p50_ms']:.1f} ms, p99 {load['status']['p99_ms']:.1f} ms), "
            f"GET /health {load['health']['rps']:.0f} req/s (p50 "
            f"{load['health']['p50_ms']:.1f} ms, p99 {load['health']['p99_ms']:.1f} ms): "
            f"status/health = {load['status_over_health_rps']:.2f}"
        )
    return {"summary": "\n".join(lines), "layouts": results,
            "moves": first["moves"], "load": load}  # fmt: skip


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))
