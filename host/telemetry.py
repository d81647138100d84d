"""Live telemetry for browsers and the CLI: decimation to ~50 Hz and a lossless SSE stream.

The target publishes every 1 kHz sample in batches; the host keeps one sample
per ``1 / rate_hz`` seconds of target time per stage (enough for a live plot)
and fans the points out to any number of Server-Sent-Events clients.

Each point is serialised to JSON once (on the telemetry worker thread) and
shared by every client. Each client has its own buffer of points per stage,
bounded by time (``buffer_s`` of points at the stream rate), and an
:class:`asyncio.Event` that wakes its writer; the writer drains everything
buffered into one ``event: telemetry`` per stage, so a slow client (or an event
loop that stalled while the Zenoh channel filled) gets fewer, larger events
instead of losing points. A slow client never slows the others.

With no client connected the points still go into history (on the worker
thread, under a lock that orders them against a client's arrival), and the event
loop is not woken for them; the worker then takes the batches in bursts
(``ZenohClient.set_telemetry_demand``), and a client's arrival wakes it.

Every event carries an SSE ``id:``: the last ``seq`` sent per stage,
``stage:seq[,stage:seq...]``. The hub keeps the last ``replay_s`` of points per
stage; a client that reconnects with ``Last-Event-ID`` gets the points after
that id (nothing lost while they are still in history, nothing twice). Points
that are lost all the same (a client buffer that really overflowed, a reconnect
after the history) are reported as ``event: gap`` with
``{"target", "lost_points", "from_seq", "to_seq"}``, never dropped silently.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
import threading
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np

from common import wire
from common.errors import ValidationError

__all__ = [
    "BUFFER_S",
    "POINT_FIELDS",
    "REPLAY_S",
    "RETRY_MS",
    "TelemetryHub",
    "decimate",
    "format_event_id",
    "parse_event_id",
]

#: Fields of one streamed point (SI); ``defl_m`` = tip − base deflection (sim truth).
POINT_FIELDS = (
    "seq",
    "t_s",
    "ref_raw_m",
    "ref_m",
    "base_m",
    "tip_m",
    "defl_m",
    "err_m",
    "u_v",
    "accel_v",
    "flags",
)

#: Per-client buffer bound: this many seconds of points at the stream rate, per stage [s].
BUFFER_S = 60.0
#: History kept per stage for clients that reconnect with ``Last-Event-ID`` [s].
REPLAY_S = 30.0
#: Reconnection delay the stream asks EventSource clients for (SSE ``retry:``) [ms].
RETRY_MS = 1000
_MAX_EVENT_ID_CHARS = 4096  # a Last-Event-ID longer than this is ignored


def decimate(batch: np.ndarray, last_t_s: float, period_s: float) -> tuple[np.ndarray, float]:
    """Keep the samples of ``batch`` that are at least ``period_s`` after the last kept one.

    Parameters
    ----------
    batch : ndarray of SAMPLE_DTYPE
        One telemetry batch.
    last_t_s : float
        Target time of the last kept sample [s] (``-inf`` at the start).
    period_s : float
        Minimum spacing of kept samples [s].

    Returns
    -------
    kept : ndarray
        The kept samples (a view of ``batch`` when it keeps one sample or none).
    last_t_s : float
        Target time of the last kept sample [s]. A time that goes backwards (the
        target restarted) restarts the decimation.
    """
    keep = []
    step_s = period_s * (1.0 - 1e-6)  # sample times are sums of periods: allow rounding
    for i, t in enumerate(batch["t_s"].tolist()):
        if t >= last_t_s + step_s or t < last_t_s - 1.0:
            keep.append(i)
            last_t_s = t
    # A batch keeps one sample or none (a 20 ms period, 20-sample batches): a view of
    # it then, not numpy's fancy indexing (30 us a batch on this machine, twice the loop).
    if not keep:
        return batch[:0], last_t_s
    if len(keep) == 1:
        return batch[keep[0] : keep[0] + 1], last_t_s
    return batch[keep], last_t_s


def format_event_id(cursor: dict[str, int]) -> str:
    """SSE id of a stream position: ``stage:seq`` per stage, comma-separated, sorted.

    Parameters
    ----------
    cursor : dict
        Stage id -> ``seq`` of the last point sent of that stage.
    """
    return ",".join(f"{stage}:{seq}" for stage, seq in sorted(cursor.items()))


def parse_event_id(text: str | None) -> dict[str, int]:
    """Stage id -> last ``seq`` from a ``Last-Event-ID`` (:func:`format_event_id`).

    Malformed entries (and an id over 4096 characters) are ignored: a client
    with an id the host cannot read starts as a new client.
    """
    cursor: dict[str, int] = {}
    if not text or len(text) > _MAX_EVENT_ID_CHARS:
        return cursor
    for item in text.split(","):
        stage, sep, seq = item.strip().rpartition(":")
        if not sep:
            continue
        try:
            cursor[wire.validate_stage_id(stage)] = int(seq)
        except (ValidationError, ValueError):
            continue
    return cursor


def _clean(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _points(kept: np.ndarray) -> list[tuple[int, str]]:
    """``(seq, JSON text)`` of each kept sample: serialised once, shared by all clients."""
    out = []
    for row in kept:
        tip = float(row["tip_m"])
        base_true = float(row["base_true_m"])
        point = {
            "seq": int(row["seq"]),
            "t_s": float(row["t_s"]),
            "ref_raw_m": _clean(float(row["ref_raw_m"])),
            "ref_m": _clean(float(row["ref_m"])),
            "base_m": _clean(float(row["base_m"])),
            "tip_m": _clean(tip),
            "defl_m": _clean(tip - base_true)
            if math.isfinite(tip) and math.isfinite(base_true)
            else None,
            "err_m": _clean(float(row["err_m"])),
            "u_v": _clean(float(row["u_v"])),
            "accel_v": _clean(float(row["accel_v"])),
            "flags": int(row["flags"]),
        }
        out.append((point["seq"], json.dumps(point, allow_nan=False)))
    return out


class _Client:
    """One stream client: buffered points and pending gap reports per stage, its cursor."""

    def __init__(self, target: str | None, capacity: int, cursor: dict[str, int]) -> None:
        self.target = target
        self.capacity = capacity  # points per stage
        self.cursor = dict(cursor)  # stage -> seq of the last point sent (the SSE id)
        self.buf: dict[str, collections.deque[tuple[int, str]]] = {}
        self.lost: dict[str, dict[str, Any]] = {}  # stage -> gap not yet reported
        self.wake = asyncio.Event()

    def wants(self, stage: str) -> bool:
        return self.target is None or self.target == stage

    def push(self, stage: str, points: list[tuple[int, str]]) -> int:
        """Buffer ``points``; return how many old ones an overflow dropped."""
        buf = self.buf.get(stage)
        if buf is None:
            buf = self.buf[stage] = collections.deque()
        buf.extend(points)
        over = len(buf) - self.capacity
        if over > 0:
            first = buf[0][0]
            for _ in range(over - 1):
                buf.popleft()
            last = buf.popleft()[0]
            self.add_gap(stage, over, first, last)
        self.wake.set()
        return max(over, 0)

    def add_gap(self, stage: str, lost: int, from_seq: int, to_seq: int, **extra: Any) -> None:
        gap = self.lost.get(stage)
        if gap is None:
            self.lost[stage] = {
                "target": stage,
                "lost_points": int(lost),
                "from_seq": int(from_seq),
                "to_seq": int(to_seq),
                **extra,
            }
        else:  # one report for everything lost since the last drain
            gap["lost_points"] += int(lost)
            gap["to_seq"] = int(to_seq)
            gap.update(extra)
        self.wake.set()

    def drain(self) -> str:
        """SSE text of everything pending: per stage its gap (if any), then its points."""
        parts = []
        for stage in sorted(set(self.lost) | set(self.buf)):
            gap = self.lost.pop(stage, None)
            if gap is not None:
                self.cursor[stage] = gap["to_seq"]
                data = json.dumps(gap, allow_nan=False)
                parts.append(f"event: gap\nid: {format_event_id(self.cursor)}\ndata: {data}\n\n")
            buf = self.buf.get(stage)
            if buf:
                self.cursor[stage] = buf[-1][0]
                points = ",".join(text for _, text in buf)
                buf.clear()
                parts.append(
                    f"event: telemetry\nid: {format_event_id(self.cursor)}\n"
                    f'data: {{"target": {json.dumps(stage)}, "points": [{points}]}}\n\n'
                )
        return "".join(parts)


class TelemetryHub:
    """Decimate telemetry batches and fan them out to stream clients, losslessly.

    Parameters
    ----------
    rate_hz : float
        Points per second per stage after decimation (~50 Hz).
    history : int
        Points per stage a new client (no ``Last-Event-ID``) starts with.
    buffer_s : float
        Per-client buffer bound, per stage: ``buffer_s * rate_hz`` points [s].
    replay_s : float
        History kept per stage for reconnecting clients: ``replay_s * rate_hz``
        points [s].

    Attributes
    ----------
    gaps : dict
        Stage -> samples missing in what the host received (``seq`` gaps before
        decimation; ``GET /health`` ``telemetry_lost``).
    dropped : dict
        Stage -> points dropped from client buffers that overflowed (all clients;
        each drop was reported to its client as ``event: gap``).
    """

    def __init__(
        self,
        rate_hz: float = 50.0,
        history: int = 100,
        *,
        buffer_s: float = BUFFER_S,
        replay_s: float = REPLAY_S,
    ) -> None:
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.buffer_points = max(1, math.ceil(buffer_s * self.rate_hz))
        self._start_len = int(history)
        self._hist_len = max(self._start_len, math.ceil(replay_s * self.rate_hz))
        self._last_t: dict[str, float] = {}  # worker thread only
        self._last_seq: dict[str, int] = {}  # worker thread only
        self._spacing: dict[str, float] = {}  # samples per point (for estimated gaps)
        self.gaps: dict[str, int] = collections.defaultdict(int)  # lost samples per stage
        self.dropped: dict[str, int] = collections.defaultdict(int)
        self._history: dict[str, collections.deque[tuple[int, str]]] = {}
        self._clients: set[_Client] = set()
        # Orders "points into history" (worker) against "history snapshot + client added"
        # (loop): each point reaches a client once, from history or pushed, never both.
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        #: Called when a client connects (ZenohClient.set_telemetry_demand's waker).
        self.on_demand: Callable[[], None] | None = None

    def has_clients(self) -> bool:
        """Whether a stream client is connected (any thread): points are awaited."""
        return bool(self._clients)

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Deliver points on ``loop``."""
        self._loop = loop

    def on_batch(self, stage: str, batch: np.ndarray) -> None:
        """Telemetry worker thread: decimate one batch, serialise its points, keep them in
        history and hand them to the stream clients.

        The event loop is woken only when a client is there: an idle host's loop
        does nothing for the ~50 batches a second of each stage.
        """
        if len(batch) == 0:
            return
        seqs = batch["seq"]
        seq0 = int(seqs[0])
        prev = self._last_seq.get(stage)
        if prev is None:
            self.gaps[stage] += 0  # a stage heard from is listed, with 0 lost
        elif seq0 > prev + 1:
            self.gaps[stage] += seq0 - prev - 1
        elif seq0 <= prev:
            self._last_t.pop(stage, None)  # seq went back: the target restarted
        self._last_seq[stage] = int(seqs[-1])
        if len(batch) > 1 and stage not in self._spacing:
            dt_s = (float(batch["t_s"][-1]) - float(batch["t_s"][0])) / (len(batch) - 1)
            if dt_s > 0:
                self._spacing[stage] = max(1.0, self.period_s / dt_s)
        kept, self._last_t[stage] = decimate(
            batch, self._last_t.get(stage, -math.inf), self.period_s
        )
        loop = self._loop
        if not len(kept) or loop is None or loop.is_closed():
            return
        points = _points(kept)
        with self._lock:
            hist = self._history.get(stage)
            if hist is None:
                hist = self._history[stage] = collections.deque(maxlen=self._hist_len)
            hist.extend(points)
            # tuple(set) runs in C, without a thread switch: the loop may discard meanwhile
            clients = [c for c in tuple(self._clients) if c.wants(stage)]
        if clients:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(self._publish, stage, points, clients)

    def _publish(self, stage: str, points: list[tuple[int, str]], clients: list[_Client]) -> None:
        """Loop thread: push ``points`` to the clients there when they went into history."""
        for client in clients:
            lost = client.push(stage, points)
            if lost:
                self.dropped[stage] += lost

    def _open(self, target: str | None, last_event_id: str | None) -> _Client:
        """A new client: resumed after ``last_event_id`` from history, else the recent points."""
        resume = parse_event_id(last_event_id)
        if target is not None:
            resume = {s: q for s, q in resume.items() if s == target}
        client = _Client(target, self.buffer_points, resume)
        with self._lock:  # history as of now, and every later point pushed (on_batch)
            self._clients.add(client)
            history = {stage: list(hist) for stage, hist in self._history.items()}
        if self.on_demand is not None:  # batches drained in bursts meanwhile: now
            self.on_demand()
        for stage, hist in history.items():
            if not client.wants(stage) or not hist:
                continue
            if stage not in resume:
                client.push(stage, self._recent(hist))
                continue
            points, gap = _after(hist, resume[stage])
            if points is None:  # the client is ahead of the history: the target restarted
                points = self._recent(hist)
            elif gap is not None:
                # points one spacing apart strictly between the two seqs
                spacing = self._spacing.get(stage, 1.0)
                lost = max(1, round((gap[1] - gap[0] + 2) / spacing) - 1)
                client.add_gap(stage, lost, gap[0], gap[1], estimated=True)
            client.push(stage, points)
        return client

    def _recent(self, hist: list[tuple[int, str]]) -> list[tuple[int, str]]:
        """The points a new client starts with (no more than its buffer holds)."""
        n = min(self._start_len, self.buffer_points)
        return hist[-n:] if n else []

    async def stream(
        self,
        target: str | None,
        heartbeat_s: float = 1.0,
        last_event_id: str | None = None,
    ) -> AsyncIterator[str]:
        """SSE text: recent history (or a replay after ``last_event_id``), then live points.

        Each ``event: telemetry`` has ``data`` ``{"target", "points": [{POINT_FIELDS...}]}``
        and an ``id:`` (:func:`format_event_id`); ``event: gap`` reports points this
        client lost (``{"target", "lost_points", "from_seq", "to_seq"}``, plus
        ``"estimated": true`` when counted from the sample spacing). A comment line is
        sent every ``heartbeat_s`` [s] of silence so proxies and clients see a live stream.
        """
        client = self._open(target, last_event_id)
        try:
            yield f": lsctl telemetry stream\nretry: {RETRY_MS}\n\n"
            while True:
                if not client.wake.is_set():
                    try:
                        await asyncio.wait_for(client.wake.wait(), heartbeat_s)
                    except TimeoutError:
                        yield ": keep-alive\n\n"
                        continue
                client.wake.clear()
                text = client.drain()
                if text:
                    yield text
        finally:
            self._clients.discard(client)


def _after(
    hist: list[tuple[int, str]], seq: int
) -> tuple[list[tuple[int, str]] | None, tuple[int, int] | None]:
    """Points of ``hist`` after ``seq``, and the ``(from_seq, to_seq)`` range missing.

    Only the newest run of increasing ``seq`` counts (a target restart starts
    another). None for the points when ``seq`` is beyond the newest point (the
    client saw a run the history no longer has).
    """
    items = hist
    i = len(items)
    while i > 0 and items[i - 1][0] > seq and (i == len(items) or items[i - 1][0] < items[i][0]):
        i -= 1
    if i == len(items) and items and items[-1][0] < seq:
        return None, None
    tail = items[i:]
    if i == 0 and tail and tail[0][0] > seq + 1:
        return tail, (seq + 1, tail[0][0] - 1)  # the history does not reach back to seq
    return tail, None
