"""The target's publisher thread: telemetry, the recorder's feed and status.

One publisher thread follows the loop's sample ring: it publishes telemetry
batches (``≤ telemetry_batch`` samples, sequence-numbered by the samples'
``seq``, target time ``t_s`` in each), feeds the recorder with the samples of
the open run and the loop's events in sequence order, and publishes status
every ``status_period_s``.

On the virtual clock (loop in this process) the loop ticks far faster than
``telemetry_period_s``: it hands each batch over itself, on its own thread
(:meth:`Publisher.hand_over`), so the recorder's process works alongside it
instead of after it; the two drain one at a time. With the loop in a process of
its own on the virtual clock, the thread waits on the link's ``produced`` event
(:attr:`target.shm_client.LoopClient.produced`, set when samples or events came)
for at most ``telemetry_period_s``, instead of looking at the ring every 2 ms
while nothing is written. The wiring (the Zenoh session, the publishers, the
status object) is :class:`target.service.TargetService`'s.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from common.wire import FLAG_BITS, encode_batch

if TYPE_CHECKING:
    from target.config import TargetConfig
    from target.protocols import BatchPublisher, RunRecorder, SampleRing

__all__ = ["Publisher"]

_REC = FLAG_BITS["recording"]
# Samples queued at the recorder before the virtual clock is held back (as batches:
# 400 of real time's 50 samples, 20 of the virtual clock's 1000).
_REC_HIGH_SAMPLES = 20_000
# The loop in its own process on the virtual clock, without a ``produced`` event to
# wait on: how often the publisher looks at its ring [s] (it runs ahead by up to half
# the ring, and waits for this process).
_REMOTE_VIRTUAL_POLL_S = 0.002


class Publisher:
    """The thread that publishes and records what the loop wrote.

    Parameters
    ----------
    loop : target.protocols.SampleRing
        The loop whose sample ring and event queue are followed (a
        :class:`target.loop.Loop`, or a ``target.shm_client.LoopClient``).
    cfg : TargetConfig
        Telemetry batch sizes and periods, the status period.
    recorder : target.protocols.RunRecorder or None
        Where the samples and events of each move's run go (None: no recording).
    publish_status : callable
        ``publish_status()`` publishes status now (never raises).
    on_error : callable
        ``on_error(message)`` reports an error of this thread (it goes on).
    remote : bool
        The loop runs in a process of its own.
    """

    def __init__(
        self,
        loop: SampleRing,
        cfg: TargetConfig,
        recorder: RunRecorder | None,
        publish_status: Callable[[], None],
        on_error: Callable[[str], None],
        remote: bool = False,
    ) -> None:
        self.loop = loop
        self.cfg = cfg
        self.recorder = recorder
        self._publish_status = publish_status
        self._on_error = on_error
        self._remote = remote
        self._telemetry_pub: BatchPublisher | None = None
        self._stop = threading.Event()
        # The loop process on the virtual clock: wait on what it produces, not a timer.
        self._produced: threading.Event | None = (
            getattr(loop, "produced", None) if remote and loop.virtual else None
        )
        self._drain_lock = threading.Lock()  # virtual clock: the loop drains too
        self._thread: threading.Thread | None = None
        self._read = 0
        self._pending: collections.deque = collections.deque()
        self.run_open = False
        self.recent_events: collections.deque = collections.deque(maxlen=20)
        # A move ended or the loop faulted: the status goes out after this batch, not at
        # the next status period (a host following the move, or checking the stage before
        # the next one, sees ``last_move`` or the fault within a telemetry period).
        self._status_due = False
        self.published = 0
        self.lost = 0
        self.batches = 0

    def start(self, telemetry_pub: BatchPublisher) -> None:
        """Start the thread, publishing telemetry batches on ``telemetry_pub``.

        On the virtual clock with the loop in this process, the loop hands its
        batches over itself (:meth:`hand_over`), every :meth:`batch` samples.
        """
        self._telemetry_pub = telemetry_pub
        if self.loop.virtual and not self._remote:
            self.loop.reader_lead = self.batch()
            self.loop.hand_over = self.hand_over
        self._thread = threading.Thread(
            target=self._publish_loop, name="lsctl-publisher", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the thread after its final drain; wait up to ``timeout_s`` [s] for it."""
        self._stop.set()
        if self._produced is not None:
            self._produced.set()  # wake the wait now
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def busy(self) -> bool:
        """True while a run is open here or loop events wait to be applied."""
        return bool(self.run_open or self._pending)

    def _wait_s(self, period_s: float) -> float:
        """How long to sleep for about ``period_s`` [s]. On real time the wake-up is put
        30 % into a loop period, just after a tick, so this thread's GIL use falls
        where the loop sleeps, not where it spins towards its next deadline."""
        t0 = getattr(self.loop.clock, "t0_monotonic_s", None)
        if self._remote:  # another process: follow it closely on the virtual clock
            return min(period_s, _REMOTE_VIRTUAL_POLL_S) if self.loop.virtual else period_s
        if self.loop.virtual or not t0:
            return period_s
        tick_s = self.loop.period_s
        now = time.monotonic()
        k = math.ceil((now + period_s - t0) / tick_s)
        return max(0.0, t0 + (k + 0.3) * tick_s - now)

    def batch(self) -> int:
        """Samples per telemetry batch (and recorder write) [count]."""
        return self.cfg.telemetry_batch_virtual if self.loop.virtual else self.cfg.telemetry_batch

    def _error(self, err: Exception) -> None:
        self._on_error(f"{type(err).__name__}: {err}")

    def _forward(self) -> None:
        """Publish and record what the loop wrote (the publisher, or on the virtual clock
        the loop's thread too: one at a time)."""
        with self._drain_lock:
            self._wait_for_recorder()
            self._drain()

    def hand_over(self) -> None:
        """Virtual clock, on the loop's thread: :meth:`_forward`.

        Never raises into the loop: an error is reported (``on_error``, status
        ``publisher_error``) and the loop tries again after ``telemetry_period_s``.
        """
        try:
            self._forward()
        except Exception as err:
            self._error(err)
            time.sleep(self.cfg.telemetry_period_s)

    def _idle(self, period_s: float) -> bool:
        """Wait for the next round; True when the thread is to stop.

        The loop process on the virtual clock: until it produced something (the
        event is cleared before the round reads the ring, so nothing produced after
        the read is missed) or ``period_s`` [s] passed; else a timed wait."""
        produced = self._produced
        if produced is None:
            return self._stop.wait(self._wait_s(period_s))
        produced.wait(period_s)
        produced.clear()
        return self._stop.is_set()

    def _publish_loop(self) -> None:
        next_status = 0.0
        period = self.cfg.telemetry_period_s
        while not self._idle(period):
            try:
                self._forward()
                if self.recorder is not None:
                    self.recorder.poll()  # a closed run's status goes out now
                now = time.monotonic()
                if now >= next_status or self._status_due:
                    self._status_due = False
                    next_status = now + self.cfg.status_period_s
                    self._publish_status()
            except Exception as err:  # keep publishing; report in status
                self._error(err)
        # Final drain after the loop stopped: the last samples and the run's end
        # (stopping: nothing waits for the recorder).
        try:
            self._forward()
        except Exception as err:
            self._error(err)
        self._publish_status()

    def _wait_for_recorder(self) -> None:
        """Virtual clock only: hold off while the recorder is far behind, so that the
        loop (which hands its batches over through here) never outruns the recorder's
        queue and a simulated run is never recorded with gaps."""
        if not self.loop.virtual or self.recorder is None:
            return
        high = max(4, _REC_HIGH_SAMPLES // self.batch())
        while not self._stop.is_set() and self.recorder.behind(high):
            if not self.recorder.status().get("ok", True):
                return  # failed or gone: its status says why; the loop goes on
            time.sleep(0.002)

    def _drain(self) -> None:
        loop = self.loop
        n = loop.ring_size
        mask = n - 1
        w = loop.written
        r = self._read
        if w - r > n - 1024:  # the ring was overwritten under us (real time only)
            skip = w - r - (n - 1024)
            self.lost += skip
            r += skip
        pending = self._pending
        events = loop.events
        while not events.empty():
            pending.append(events.get_nowait())
        batch = self.batch()
        while r < w or (pending and pending[0][0] <= w):
            if pending and pending[0][0] <= r:
                self._apply_event(pending.popleft())
                continue
            end = min(w, r + batch, r - (r & mask) + n)
            if pending:
                end = min(end, pending[0][0])
            chunk = loop.read_samples(r, end)
            self._telemetry_pub.put(encode_batch(chunk))
            self.published += len(chunk)
            self.batches += 1
            if self.run_open and self.recorder is not None:
                recorded = (chunk["flags"] & _REC) != 0
                if recorded.all():
                    self.recorder.write(chunk)  # a move's batches: no copy
                elif recorded.any():
                    self.recorder.write(chunk[recorded])
            r = end
            loop.consumed = r
        self._read = r
        loop.consumed = r

    def _apply_event(self, item: tuple) -> None:
        _seq, kind, payload = item
        rec = self.recorder
        if kind == "run_start":
            run_id, metadata = payload
            if rec is not None:
                rec.start_run(run_id, metadata)
            self.run_open = True
        elif kind == "run_end":
            if rec is not None and self.run_open:
                rec.finish_run(complete=payload["complete"], reason=payload["reason"])
            self.run_open = False
        else:
            if payload.get("type") in ("move_end", "fault"):
                self._status_due = True
            self.recent_events.append(payload)
            if rec is not None and self.run_open:
                rec.event(payload)
