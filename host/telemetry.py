"""Live telemetry for browsers and the CLI: decimation to ~50 Hz and an SSE stream.

The target publishes every 1 kHz sample in batches; the host keeps one sample
per ``1 / rate_hz`` seconds of target time per stage (enough for a live plot)
and fans the points out to any number of Server-Sent-Events clients. Each
client has a bounded queue; a slow client loses its oldest points, never
slows the others.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
from collections.abc import AsyncIterator
from typing import Any

import numpy as np

__all__ = ["POINT_FIELDS", "TelemetryHub", "decimate"]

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
        The kept samples.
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
    return batch[keep], last_t_s


def _clean(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _points(stage: str, kept: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for row in kept:
        tip = float(row["tip_m"])
        base = float(row["base_m"])
        out.append(
            {
                "seq": int(row["seq"]),
                "t_s": float(row["t_s"]),
                "ref_raw_m": _clean(float(row["ref_raw_m"])),
                "ref_m": _clean(float(row["ref_m"])),
                "base_m": _clean(base),
                "tip_m": _clean(tip),
                "defl_m": _clean(tip - float(row["base_true_m"]))
                if math.isfinite(tip) and math.isfinite(float(row["base_true_m"]))
                else None,
                "err_m": _clean(float(row["err_m"])),
                "u_v": _clean(float(row["u_v"])),
                "accel_v": _clean(float(row["accel_v"])),
                "flags": int(row["flags"]),
            }
        )
    return out


class TelemetryHub:
    """Decimate telemetry batches and fan them out to stream clients.

    Parameters
    ----------
    rate_hz : float
        Points per second per stage after decimation (~50 Hz).
    history : int
        Points per stage kept for a client that connects (the last few seconds).
    """

    def __init__(self, rate_hz: float = 50.0, history: int = 100) -> None:
        self.period_s = 1.0 / float(rate_hz)
        self._last_t: dict[str, float] = {}  # worker thread only
        self._last_seq: dict[str, int] = {}
        self.gaps: dict[str, int] = collections.defaultdict(int)  # lost samples per stage
        self._history: dict[str, collections.deque] = {}
        self._clients: set[tuple[str | None, asyncio.Queue]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._hist_len = int(history)

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Deliver points on ``loop``."""
        self._loop = loop

    def on_batch(self, stage: str, batch: np.ndarray) -> None:
        """Telemetry worker thread: decimate one batch and hand the points to the loop."""
        if len(batch) == 0:
            return
        seq0 = int(batch["seq"][0])
        prev = self._last_seq.get(stage)
        if prev is None:
            self.gaps[stage] += 0  # a stage heard from is listed, with 0 lost
        elif seq0 > prev + 1:
            self.gaps[stage] += seq0 - prev - 1
        self._last_seq[stage] = int(batch["seq"][-1])
        kept, self._last_t[stage] = decimate(
            batch, self._last_t.get(stage, -math.inf), self.period_s
        )
        if len(kept) and self._loop is not None and not self._loop.is_closed():
            points = _points(stage, kept)
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._publish, stage, points)

    def _publish(self, stage: str, points: list[dict[str, Any]]) -> None:
        hist = self._history.setdefault(stage, collections.deque(maxlen=self._hist_len))
        hist.extend(points)
        for want, queue in list(self._clients):
            if want is not None and want != stage:
                continue
            if queue.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    queue.get_nowait()
            queue.put_nowait((stage, points))

    async def stream(self, target: str | None, heartbeat_s: float = 1.0) -> AsyncIterator[str]:
        """SSE text: recent history, then ``event: telemetry`` per batch of points.

        Each event's data is ``{"target", "points": [{POINT_FIELDS...}]}``; a comment
        line is sent every ``heartbeat_s`` so proxies and clients see a live stream.
        """
        queue: asyncio.Queue = asyncio.Queue(maxsize=100)
        client = (target, queue)
        for stage, hist in self._history.items():
            if target is None or stage == target:
                queue.put_nowait((stage, list(hist)))
        self._clients.add(client)
        try:
            yield ": lsctl telemetry stream\n\n"
            while True:
                try:
                    stage, points = await asyncio.wait_for(queue.get(), heartbeat_s)
                except TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                data = json.dumps({"target": stage, "points": points}, allow_nan=False)
                yield f"event: telemetry\ndata: {data}\n\n"
        finally:
            self._clients.discard(client)
