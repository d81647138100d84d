"""The loop process: the 1 kHz tick, the driver and the safety checks, alone on one thread.

``python -m target.loop_proc --segment NAME --config JSON`` is started by the
service process (:class:`target.shm_client.LoopClient`) in a session of its
own, so it outlives the service. It opens the driver, closes the loop at the
current position, creates the shared-memory segment (:mod:`target.shm`) and
ticks. Nothing else runs Python in this process: no Zenoh, no logging, no
other thread, so no GIL is ever held by anyone else when the loop wakes.

Per tick, on top of :meth:`target.loop.Loop.tick` (compiled on real time for the
ordinary ticks of a move, :mod:`target.loop_rt`): the ring's ``written`` is
published and the status block written (~1.4 µs warm); every 64 ticks the
service's heartbeat is checked. Commands come through the command channel
(drained after each tick, as :attr:`Loop.mailbox`), events and replies go out
through the event channel without waiting (a full channel drops the event
and counts it), and after a tick that produced events or answered commands a
snapshot of the slower status (state, fault, move, active files) follows them.

Doorbells (:class:`target.shm.Doorbell`): the loop rings the service's after it
posted a reply (at once) or events and snapshots (with the next publication of
``written``), and on the virtual clock after each publication that advanced
``written``; one non-blocking write, dropped if the FIFO is full. The real-time
loop never waits on its own doorbell (the mailbox is drained between ticks as
before; the bell is emptied every 1024 ticks); the virtual clock's idle wait blocks
on it for at most one beat (:data:`target.shm_client.BEAT_S`), its heartbeat and
its look at the service's.

Failure semantics:

- The service stops beating for ``host_lost_s``: a move in progress is stopped
  (controlled stop) and then faults ``host_lost``; an idle stage holds. A
  service that attaches again carries on with the loop as it is.
- No service for ``loop_orphan_s`` (default 30 s): the loop process shuts down as below.
- SIGTERM or a ``shutdown`` command: the move ends ``aborted``, the amplifier
  is disabled, the driver closed, the segment removed.
- Killed outright: the driver's device closes with the process (the I/O
  node's watchdog cuts the amplifier); the service sees the heartbeat stop.

Real time: SCHED_FIFO at ``rt_priority``, pinned to ``loop_cpu`` (or ``cpus``),
``mlockall`` when permitted (``CAP_IPC_LOCK`` or an unlimited
``RLIMIT_MEMLOCK``); what was granted, or why not, goes to status ``rt``. The
virtual clock runs the same ticks without waiting, publishing every batch.
Events are posted before the ring's ``written`` that covers them is published, so
a reader that reads ``written`` and then the event channel has every event of the
samples it reads (:attr:`target.shm_client.LoopClient.written`).
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import pickle
import resource
import signal
import sys
import time
from typing import Any

from common.errors import LsctlError
from common.wire import FLAG_BITS
from target.config import TargetConfig
from target.lifecycle import State
from target.loop import Active, Loop
from target.shm import (
    H_CONSUMED,
    H_EVT_DROPPED,
    H_LOOP_PID,
    H_LOOP_READY,
    H_READER_LEAD,
    H_SERVICE_HB_NS,
    H_T0_NS,
    H_WRITTEN,
    STATUS_BITS,
    Layout,
    Segment,
    require_tso,
)
from target.stats import Histogram

__all__ = ["STATE_CODES", "ProcLoop", "build_active_from_files", "main", "try_mlockall"]

#: Index of each lifecycle state in the status block's ``state`` field.
STATE_CODES = {s: i for i, s in enumerate(State)}
_F_OVERRUN = FLAG_BITS["overrun"]
_B_AMP = STATUS_BITS["amp_enabled"]
_B_MOVING = STATUS_BITS["moving"]
_B_REC = STATUS_BITS["recording"]
_B_STOPPING = STATUS_BITS["stopping"]
_WATCH_MASK = 63  # check the service's heartbeat every 64 ticks
_BELL_MASK = 1023  # real time: empty the loop's doorbell every 1024 ticks (nobody waits on it)
# Virtual clock, idle: the longest wait on the doorbell [s] (the heartbeat in the status
# block and the look at the service's come at least this often), as the service's beat.
_IDLE_BEAT_S = 0.02
_VIRTUAL_BATCH = 1024  # virtual clock: ticks between two publications at most
# Virtual clock, ticks in Python: publish (the heartbeat with it) at least this often
# [ns]; a driver that waits on its bus each tick (cia402 in lockstep, ~1 ms) would
# otherwise go quiet for a whole batch, longer than the service's loop_lost_s.
_VIRTUAL_PUBLISH_NS = 5_000_000
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def build_active_from_files(files: dict[str, Any], taps: Any, shaper_duration_s: float) -> Active:
    """The :class:`Active` of files the service validated: fresh steppers, no checks again.

    Parameters
    ----------
    files : dict
        ``controller``, ``plant``, ``limits`` and ``shaper`` (None) as schema objects.
    taps : common.shapers.discrete.Taps or None
        The shaper's taps as the service discretised them.
    shaper_duration_s : float
        Time the shaper's output takes to settle [s].
    """
    from common.controllers import ControllerStepper
    from common.shapers import ShaperStepper

    return Active(
        controller_file=files["controller"],
        plant_file=files["plant"],
        limits_file=files["limits"],
        shaper_file=files["shaper"],
        controller=ControllerStepper.from_file(files["controller"]),
        shaper=ShaperStepper.from_taps(taps) if taps is not None else None,
        shaper_duration_s=float(shaper_duration_s),
    )


def try_mlockall() -> tuple[bool, str]:
    """Lock every page of this process in memory, now and later, when that is safe.

    ``MCL_FUTURE`` under a finite ``RLIMIT_MEMLOCK`` without ``CAP_IPC_LOCK`` would
    make later allocations fail, so it is asked for only with the capability or
    an unlimited limit.

    Returns
    -------
    (bool, str)
        Whether memory is locked, and a note saying why not.
    """
    soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and not _has_cap_ipc_lock():
        return False, f"mlockall not permitted: RLIMIT_MEMLOCK {soft} B and no CAP_IPC_LOCK"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            return False, f"mlockall failed: {os.strerror(err)}"
    except (OSError, AttributeError) as err:
        return False, f"mlockall unavailable: {err}"
    return True, ""


def _has_cap_ipc_lock() -> bool:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) & (1 << 14))
    except (OSError, ValueError):
        pass
    return False


class _Mailbox:
    """:attr:`Loop.mailbox` over the command channel: ``(call_id, name, args)`` messages."""

    def __init__(self, loop: ProcLoop) -> None:
        self._loop = loop
        self._ch = loop.segment.commands
        self.empty = self._ch.empty

    def get_nowait(self) -> tuple[Any, Any]:
        raw = self._ch.get()
        loop = self._loop
        try:
            call_id, name, args = pickle.loads(raw)
        except Exception as err:  # a message this loop cannot read: answer nobody
            return (lambda: None), _Reply(loop, -1, f"undecodable command: {err}")
        fn = loop.commands.get(name)
        if fn is None:
            return (lambda: None), _Reply(loop, call_id, f"unknown loop command {name!r}")
        return (lambda: fn(*args)), _Reply(loop, call_id)

    def get(self, timeout: float) -> tuple[Any, Any]:
        """The next command, waiting up to ``timeout`` [s] on the doorbell for one."""
        import queue

        bell = self._loop.segment.to_loop
        deadline = time.monotonic() + timeout
        while self._ch.empty():
            left = deadline - time.monotonic()
            if left <= 0:
                raise queue.Empty
            bell.wait(left)
        return self.get_nowait()


class _Reply:
    """The reply queue of one command: ``put((ok, value))`` posts it to the service."""

    __slots__ = ("_error", "_id", "_loop")

    def __init__(self, loop: ProcLoop, call_id: int, error: str = "") -> None:
        self._loop = loop
        self._id = call_id
        self._error = error

    def put(self, item: tuple[bool, Any]) -> None:
        ok, value = item
        if self._error:
            ok, value = False, LsctlError(self._error, field="loop")
        if not ok:
            value = value.to_dict() if isinstance(value, LsctlError) else {"message": str(value)}
        loop = self._loop
        loop.snap_due = True
        loop.flush()  # the command's events and the state after it, then the reply
        loop.post(("reply", self._id, ok, value))
        loop.ring_service()  # somebody waits for this one


class _Events:
    """:attr:`Loop.events` over the event channel (never waits; a full channel drops)."""

    def __init__(self, loop: ProcLoop) -> None:
        self._loop = loop

    def put(self, item: tuple) -> None:
        loop = self._loop
        loop.pending_events.append(item)
        loop.snap_due = True

    def empty(self) -> bool:
        return True


class ProcLoop(Loop):
    """:class:`Loop` writing into a shared-memory segment instead of in-process queues.

    Parameters
    ----------
    segment : target.shm.Segment
        The segment it created (ring size = the loop's ring size).
    host_lost_s : float
        How long without the service's heartbeat before a move is stopped and
        faults ``host_lost`` [s].
    *args, **kwargs
        As :class:`Loop`.
    """

    def __init__(
        self,
        *args: Any,
        segment: Segment,
        host_lost_s: float = 1.0,
        orphan_s: float = 30.0,
        **kwargs: Any,
    ):
        super().__init__(*args, ring_size=segment.layout.ring_slots, **kwargs)
        self.segment = segment
        self._hdr = segment.header
        self._ring = segment.ring.buf  # the tick packs straight into shared memory
        self._ring_records = segment.ring._records
        self._status_write = segment.status.write
        self.stats.tet._bins = segment.tet_bins
        self.stats.lateness._bins = segment.late_bins
        self.mailbox = _Mailbox(self)
        self.events = _Events(self)
        self.snap_due = False
        self.pending_events: list[tuple] = []  # (seq, kind, payload) since the last flush
        self.host_lost_ns = int(host_lost_s * 1e9)
        self.orphan_ns = int(orphan_s * 1e9)
        self._born_ns = time.monotonic_ns()
        self._service_lost = False
        self._watched_ns = self._born_ns  # the last look at the service's heartbeat
        self._resumed_ns = 0  # when this process last came back from a stall of its own
        self.stop_requested = False
        #: The compiled batch of ordinary ticks (target.loop_fast.batch), or None.
        self.fast_batch: Any = None
        self.rt_report: dict = {}
        self._post_raw = segment.events.try_put
        self._bell = segment.to_service
        self._bell_due = False  # something was posted since the last ring
        self._rung_written = 0  # virtual clock: ``written`` at the last ring
        self._ring_on_samples = bool(self.virtual)
        host_lost_s = self.host_lost_ns / 1e9
        self._idle_wait_s = min(_IDLE_BEAT_S, host_lost_s / 20)
        self.commands = {
            "start_move": self.start_move,
            "stop_move": self.stop_move,
            "estop": self.estop,
            "reset": self.reset,
            "apply_files": self._apply_files,
            "inject_fault": self._inject_fault,
            "host_presence": self.host_presence,
            "hello": self._hello,
            "shutdown": self._request_shutdown,
        }

    # ------------------------------------------------------------------ the channel

    def post(self, msg: tuple) -> None:
        """Post one message to the service without waiting (dropped and counted if full)."""
        try:
            ok = self._post_raw(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        except Exception:  # too large or not picklable: never let it reach the tick
            ok = False
        if ok:
            self._bell_due = True
        else:
            self._hdr[H_EVT_DROPPED] += 1

    def ring_service(self) -> None:
        """Ring the service's doorbell (one non-blocking write)."""
        self._bell_due = False
        self._bell.ring()

    def snapshot(self, with_files: bool = False) -> dict:
        """The slower part of status (everything but the per-tick fields)."""
        st = Loop.status(self, timing={})
        del st["timing"]
        st["hold_generation"] = self.hold_generation
        st["tip_mass_kg"] = getattr(self.driver, "tip_mass_kg", None)
        st["rt"] = self.rt_report
        st["pid"] = os.getpid()
        st["move_stopping"] = bool(self.move is not None and self.move.stopping)
        st["move_start_tick"] = self.move.start_tick if self.move is not None else None
        if with_files:
            a = self.active
            st["files"] = {
                "controller": a.controller_file,
                "plant": a.plant_file,
                "limits": a.limits_file,
                "shaper": a.shaper_file,
            }
            st["t0_monotonic_s"] = getattr(self.clock, "t0_monotonic_s", None)
            st["sim_faults"] = hasattr(self.driver, "inject_fault")
        return st

    def flush(self) -> None:
        """Post the events since the last flush with the state after them, as one message
        (the service never sees an event without the status it leads to)."""
        self.snap_due = False
        events, self.pending_events = self.pending_events, []
        self.post(("events", events, self.snapshot()))

    _post_snapshot = flush

    # ------------------------------------------------------------------ commands

    def _apply_files(self, files: dict, taps: Any, shaper_duration_s: float) -> dict:
        return self.apply_active(build_active_from_files(files, taps, shaper_duration_s))

    def _inject_fault(self, kind: str, counts: int) -> dict:
        self.driver.inject_fault(kind, counts=counts)
        return {"injected": kind, "counts": counts, "t_s": self.t_s}

    def _hello(self, service_pid: int) -> dict:
        """A service attached: it gets everything it needs to mirror the loop."""
        self._service_lost = False
        return self.snapshot(with_files=True)

    def _request_shutdown(self) -> dict:
        self.stop_requested = True
        return {"state": self.lifecycle.state.value}

    # ------------------------------------------------------------------ per tick

    def publish(self) -> None:
        """Make the samples written visible and write the status block; ring the service
        if something was posted (or, on the virtual clock, samples were written)."""
        written = self.written
        self._hdr[H_WRITTEN] = written
        mv = self.move
        bits = (
            (_B_AMP if self.amp_enabled else 0)
            | (0 if mv is None else (_B_MOVING | (_B_STOPPING if mv.stopping else 0)))
            | (_B_REC if self.recording else 0)
        )
        stats = self.stats
        tet, late = stats.tet, stats.lateness
        base = self.base_m
        self._status_write(
            self.clock.tick, self.written, self.t_s, base if base == base else math.nan,
            self.hold_m, self.u_v, STATE_CODES[self.lifecycle.state], bits,
            self.hold_generation, stats.ticks, stats.overruns, tet.count, late.count,
            tet.max_us, late.max_us, time.monotonic_ns(),
        )  # fmt: skip
        if self._bell_due or (self._ring_on_samples and written != self._rung_written):
            self._rung_written = written
            self.ring_service()

    def watch_service(self) -> None:
        """Stop a move whose service went quiet for ``host_lost_s``; then it faults host_lost."""
        hb = self._hdr[H_SERVICE_HB_NS]
        now = time.monotonic_ns()
        if now - self._watched_ns > self.host_lost_ns // 2:
            # This process itself did not run for a while (the whole target frozen:
            # SIGSTOP, a paused VM): the service's heartbeat is as old, and it is not
            # the service's fault; it gets host_lost_s from now to show it is there.
            self._resumed_ns = now
        self._watched_ns = now
        hb = max(hb, self._resumed_ns) if hb else 0
        if now - (hb or self._born_ns) > self.orphan_ns:
            self.stop_requested = True  # nobody serves this stage any more: shut down
            return
        if hb == 0:
            return  # no service yet
        lost = now - hb > self.host_lost_ns
        if lost and not self._service_lost:
            self._service_lost = True
            self._event("event", {"t_s": self.t_s, "type": "service_lost"})
            if self.move is not None:
                self.stop_move("service process lost", code="host_lost")
        elif not lost and self._service_lost:
            self._service_lost = False

    def run_segment(self) -> None:
        """Tick until a shutdown is requested (command or SIGTERM)."""
        clock = self.clock
        self.enable_rt_fast()
        self.running = True
        clock.start()
        t0 = getattr(clock, "t0_monotonic_s", None)
        self._hdr[H_T0_NS] = int(t0 * 1e9) if t0 else 0
        self.publish()
        self._hdr[H_LOOP_READY] = 1
        try:
            if self.virtual:
                self._run_virtual_segment()
            else:
                self._run_real_time()
        finally:
            self.running = False

    def _run_real_time(self) -> None:
        clock = self.clock
        stats = self.stats
        wait_next = clock.wait_next
        tick = self.tick
        publish = self.publish
        drain_bell = self.segment.to_loop.drain
        k = 0
        while not self.stop_requested:
            late_s, skipped = wait_next()
            if skipped:
                stats.add_overruns(skipped)
                self._overrun_flag = _F_OVERRUN
            tick(late_s)
            if self.snap_due:  # events before the samples they precede are published
                self._post_snapshot()
            publish()
            k += 1
            if not k & _WATCH_MASK:
                self.watch_service()
                if not k & _BELL_MASK:
                    drain_bell()

    def _run_virtual_segment(self) -> None:
        clock = self.clock
        hdr = self._hdr
        mb = self.mailbox
        bell = self.segment.to_loop
        idle_wait_s = self._idle_wait_s
        fast = self.fast_batch
        records = self.segment.ring._records
        while not self.stop_requested:
            if not self.busy():
                if not mb.empty():
                    self._drain_mailbox()
                    self._post_snapshot()
                    self.publish()
                    continue
                self.publish()  # heartbeat while idle
                self.watch_service()
                # Until a command rings (the bell is drained before the mailbox is
                # looked at again: a command posted meanwhile rings anew) or a beat.
                bell.wait(idle_wait_s)
                continue
            lead = hdr[H_READER_LEAD] or self.ring_size // 2
            ahead = lead - (self.written - hdr[H_CONSUMED])
            if ahead <= 0:  # the service is behind: virtual time waits for it
                self.publish()
                self.watch_service()
                time.sleep(0.00005)
                continue
            wait_next = clock.wait_next
            tick = self.tick
            limit = min(ahead, _VIRTUAL_BATCH)
            k = 0
            published_ns = time.monotonic_ns()
            while k < limit:
                if fast is not None:
                    k += fast(self, limit - k, records)  # ordinary ticks, compiled
                    if not mb.empty():
                        self._drain_mailbox()
                    if k >= limit:
                        break
                wait_next()  # an extraordinary tick (or no compiled path): Python
                tick(0.0)
                k += 1
                if self.snap_due:
                    self.flush()
                if self.move is None and not self.recording:
                    break
                now_ns = time.monotonic_ns()
                if now_ns - published_ns > _VIRTUAL_PUBLISH_NS:
                    if self.snap_due:
                        self.flush()
                    self.publish()
                    self.watch_service()
                    published_ns = now_ns
            if self.snap_due:
                self._post_snapshot()
            self.publish()
            self.watch_service()


def _layout_bins() -> int:
    return len(Histogram()._bins)


def main(argv: list[str] | None = None) -> int:
    """Entry point: open the driver, create the segment, tick until told to stop."""
    p = argparse.ArgumentParser(prog="python -m target.loop_proc")
    p.add_argument("--segment", required=True, help="shared memory name")
    p.add_argument("--config", required=True, help="TargetConfig as JSON")
    p.add_argument("--replace", action="store_true", help="remove a stale segment first")
    args = p.parse_args(argv)
    cfg = TargetConfig.model_validate_json(args.config)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service decides when this ends
    require_tso()

    # Imported now, not between two ticks: a deploy's taps and a move's plan are
    # unpickled, and new steppers built, in the tick's thread; importing these there
    # (~1 s of CPU, scipy.optimize behind common.shapers) stalled the loop for seconds
    # on a loaded machine, past the service's loop_lost_s (FAULT internal at a deploy).
    import common.controllers
    import common.profiles
    import common.shapers  # noqa: F401
    from target.app import _load_plant
    from target.clock import RealTimeClock, VirtualClock, apply_rt_policy, freeze_gc
    from target.deployment import default_active
    from target.drivers import get_driver

    plant = _load_plant(cfg.plant)
    kwargs = dict(cfg.driver_options)
    if cfg.driver == "sim" and plant is not None:
        kwargs.setdefault("plant", plant)
    driver = get_driver(cfg.driver, **kwargs)
    period_s = 1.0 / cfg.rate_hz
    clock: Any = (
        VirtualClock(period_s) if cfg.virtual_clock else RealTimeClock(period_s, cfg.spin_us * 1e-6)
    )
    seg = Segment.create(
        args.segment, Layout(ring_slots=cfg.loop_ring_slots, hist_bins=_layout_bins()),
        replace=args.replace,
    )  # fmt: skip
    seg.header[H_LOOP_PID] = os.getpid()
    driver.open(cfg.rate_hz)
    loop = ProcLoop(
        driver,
        clock,
        default_active(cfg.rate_hz, plant),
        segment=seg,
        host_lost_s=cfg.host_lost_s,
        orphan_s=cfg.loop_orphan_s,
        stage_id=cfg.stage_id,
        rate_hz=cfg.rate_hz,
        encoder_max_speed_m_s=cfg.encoder_max_speed_m_s,
        post_fault_record_s=cfg.post_fault_record_s,
    )
    signal.signal(signal.SIGTERM, lambda *_: setattr(loop, "stop_requested", True))
    if cfg.virtual_clock and os.environ.get("LSCTL_LOOP_FAST", "1") != "0":
        from target import loop_fast

        loop_fast.warm_up()
        loop.fast_batch = loop_fast.batch
    try:
        loop.configure()
        loop.activate()
        rt: dict = {"sched_fifo": False, "notes": ["virtual clock"], "process": "loop"}
        if not cfg.virtual_clock:
            cpus = [cfg.loop_cpu] if cfg.loop_cpu is not None else cfg.cpus
            rt = apply_rt_policy(cfg.rt_priority, cpus, None)
            rt["process"] = "loop"
            locked, note = try_mlockall()
            rt["mlockall"] = locked
            if note:
                rt["notes"].append(note)
        loop.rt_report = rt
        freeze_gc()
        loop.run_segment()
    finally:
        loop.shutdown()
        loop.flush()
        loop.publish()
        seg.header[H_LOOP_READY] = 2
        seg.unlink()
        seg.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
