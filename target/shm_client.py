"""The service process's side of the loop process: :class:`LoopClient`.

The service (:class:`target.service.TargetService`) talks to a :class:`target.loop.Loop`
through a few attributes and calls; :class:`LoopClient` offers the same ones
over the shared-memory segment of a loop process (:mod:`target.loop_proc`):

- commands go into the command channel as ``(call_id, name, args)`` and are
  answered through the event channel (:meth:`LoopClient.invoke`);
- samples are copied out of the ring (:meth:`LoopClient.read_samples`), with
  what the loop overwrote first counted in :attr:`LoopClient.lost`;
- status is the status block (per tick) plus the last snapshot the loop sent
  after a change (state, fault, move, active files).

One thread (``lsctl-loop-link``) reads the event channel, beats the service's
heartbeat into the header and watches the loop process: if it exits or its
heartbeat stops for ``loop_lost_s``, the client reports FAULT ``internal``, closes
an open run as not complete, and refuses commands. It does not poll: it blocks on
the segment's doorbell (:class:`target.shm.Doorbell`), which the loop rings after
it posts on the event channel, for at most one beat (:data:`BEAT_S`, less for short
``host_lost_s`` or ``loop_lost_s``), the period of its heartbeat and of its look at
the loop. A command posted here rings the loop's doorbell.

A service that starts while a loop process for its stage and data directory
runs attaches to it instead of starting one (:meth:`LoopClient.start`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import __version__
from common.errors import LsctlError, LsctlTimeoutError, StateError, error_from_dict
from common.wire import SAMPLE_DTYPE
from target.lifecycle import State
from target.shm import (
    H_ATTACH,
    H_CONSUMED,
    H_LOOP_PID,
    H_LOOP_READY,
    H_READER_LEAD,
    H_SERVICE_HB_NS,
    H_SERVICE_PID,
    H_T0_NS,
    STATUS_BITS,
    Segment,
    segment_name,
)
from target.stats import Histogram

__all__ = ["LoopClient"]

_STATES = list(State)
_B_AMP = STATUS_BITS["amp_enabled"]
_B_MOVING = STATUS_BITS["moving"]
_B_REC = STATUS_BITS["recording"]
#: The service's heartbeat period and the period of its look at the loop [s] when no
#: event wakes the link thread earlier; at most 1/20 of ``host_lost_s`` and ``loop_lost_s``.
BEAT_S = 0.02
_REPO = Path(__file__).resolve().parents[1]


class _Lifecycle:
    """The loop's lifecycle as the service sees it (state from the status block)."""

    def __init__(self, client: LoopClient) -> None:
        self._c = client

    @property
    def state(self) -> State:
        return self._c.state()

    @property
    def fault(self) -> dict | None:
        return self._c.fault()


class _Clock:
    virtual: bool

    def __init__(self, virtual: bool, t0_s: float | None) -> None:
        self.virtual = virtual
        self.t0_monotonic_s = t0_s


class _Stats:
    """:class:`target.stats.TimingStats`'s ``summary`` from the shared histograms."""

    def __init__(self, client: LoopClient) -> None:
        self._c = client

    def summary(self) -> dict:
        c = self._c
        b = c.block()
        seg = c.segment

        def hist(bins: memoryview, count: int, max_us: float) -> dict:
            h = Histogram()
            h._bins = bins.tolist()
            h.count = int(count)
            h.max_us = float(max_us)
            return h.summary()

        return {
            "ticks": b["ticks"],
            "overruns": b["overruns"],
            "lateness_us": hist(seg.late_bins, b["late_count"], b["late_max_us"]),
            "tet_us": hist(seg.tet_bins, b["tet_count"], b["tet_max_us"]),
        }


class _Driver:
    """What the service asks of the driver, done in the loop process."""

    def __init__(self, client: LoopClient) -> None:
        self._c = client

    @property
    def tip_mass_kg(self) -> float | None:
        return self._c.snap.get("tip_mass_kg")

    def prepare_run(self, **_knobs: Any) -> None:
        """None: the loop process applies the knobs itself at the move's start."""
        return None

    def inject_fault(self, kind: str, *, counts: int = 1000) -> dict:
        return self._c.invoke("inject_fault", kind, counts)

    def disable(self) -> None:
        """The loop did not answer an estop: end its process (the driver closes with it,
        the I/O node's watchdog cuts the amplifier)."""
        self._c.kill()


class LoopClient:
    """A loop process seen through its shared-memory segment, as the service uses a Loop.

    Parameters
    ----------
    segment : target.shm.Segment
        The attached segment.
    cfg : target.config.TargetConfig
        The target's configuration.
    proc : subprocess.Popen or None
        The loop process if this service started it (None: attached to a running one).
    loop_lost_s : float
        How long the loop's heartbeat may stop before it is taken as dead [s].
    """

    def __init__(
        self, segment: Segment, cfg: Any, proc: Any = None, loop_lost_s: float = 2.0
    ) -> None:
        self.segment = segment
        self.cfg = cfg
        self.proc = proc
        hdr = segment.header
        self._hdr = hdr
        self.pid = int(hdr[H_LOOP_PID])
        self.stage_id = cfg.stage_id
        self.rate_hz = float(cfg.rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.virtual = bool(cfg.virtual_clock)
        t0 = hdr[H_T0_NS]
        self.clock = _Clock(self.virtual, t0 / 1e9 if t0 else None)
        self.ring_size = segment.layout.ring_slots
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.lifecycle = _Lifecycle(self)
        self.stats = _Stats(self)
        self.driver = _Driver(self)
        self.hand_over: Any = None  # the in-process loop's hook; unused here
        self.lost = 0
        self.snap: dict = {}
        self.active: Any = None
        self.dead: str = ""  # why the loop process is taken as gone
        self._loop_lost_ns = int(loop_lost_s * 1e9)
        host_lost_s = float(getattr(cfg, "host_lost_s", 1.0))
        self.beat_s = min(BEAT_S, host_lost_s / 20, loop_lost_s / 20)
        #: Set by the link thread when samples or events came (the virtual clock's
        #: publisher waits on it instead of polling the ring).
        self.produced = threading.Event()
        #: The link thread's wake-ups (rung or timed out), for tests.
        self.link_wakeups = 0
        self._watched_ns = time.monotonic_ns()  # the last look at the loop's heartbeat
        self._resumed_ns = 0  # when this process last came back from a stall of its own
        self._ids = itertools.count(1)
        self._waiting: dict[int, list] = {}
        self._meta: dict[str, dict] = {}
        self._send_lock = threading.Lock()
        self._drain_lock = threading.RLock()  # the event channel has one reader at a time
        self._stop = threading.Event()
        self._block: dict = {}
        self._shutting_down = False
        hdr[H_ATTACH] += 1
        hdr[H_SERVICE_PID] = os.getpid()
        hdr[H_SERVICE_HB_NS] = time.monotonic_ns()
        segment.events.discard()  # what a previous service left unread
        self._link = threading.Thread(target=self._run_link, name="lsctl-loop-link", daemon=True)
        self._link.start()
        hello = self.invoke("hello", os.getpid(), timeout_s=10.0)
        self.snap = hello
        self.active = _rebuild_active(hello["files"], self.rate_hz)
        self.sim_faults = bool(hello.get("sim_faults"))

    # ------------------------------------------------------------------ start / stop

    @classmethod
    def start(cls, cfg: Any, timeout_s: float = 300.0) -> LoopClient:
        """:meth:`launch`, then :meth:`connect`."""
        return cls.connect(cls.launch(cfg), timeout_s)

    @classmethod
    def launch(cls, cfg: Any) -> tuple:
        """Find the loop process serving ``cfg``'s stage and data directory, or start one
        (returns at once; :meth:`connect` waits for it to tick).

        Raises
        ------
        StateError
            Another live service is attached to the running loop.
        """
        name = segment_name(cfg.stage_id, Path(cfg.data_dir))
        with contextlib.suppress(LsctlError):
            seg = Segment.attach(name)
            pid = int(seg.header[H_LOOP_PID])
            if seg.header[H_LOOP_READY] == 1 and _alive(pid):
                other = int(seg.header[H_SERVICE_PID])
                if other and other != os.getpid() and _alive(other):
                    seg.close()
                    raise StateError(
                        f"the loop process {pid} of stage {cfg.stage_id} is served by "
                        f"process {other} already",
                        field="stage_id",
                    )
                return cfg, name, seg, None
            seg.close()
        Path(cfg.data_dir).mkdir(parents=True, exist_ok=True)
        log = open(Path(cfg.data_dir) / "loop-process.log", "ab")  # noqa: SIM115 - child's
        args = [sys.executable, "-m", "target.loop_proc", "--segment", name,
                "--config", cfg.model_dump_json(), "--replace"]  # fmt: skip
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(_REPO), env.get("PYTHONPATH")]))
        proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env,
            start_new_session=True,  # outlives this service (and its Ctrl-C)
        )  # fmt: skip
        log.close()
        return cfg, name, None, proc

    @classmethod
    def connect(cls, launched: tuple, timeout_s: float = 300.0) -> LoopClient:
        """Attach to what :meth:`launch` found or started, once it ticks.

        Raises
        ------
        StateError
            The loop process exited during start-up (its log's tail in the message),
            or did not tick within ``timeout_s`` [s].
        """
        cfg, name, seg, proc = launched
        if seg is not None:
            return cls(seg, cfg)
        log_path = Path(cfg.data_dir) / "loop-process.log"
        deadline = time.monotonic() + timeout_s
        while True:
            code = proc.poll()
            if code is not None:
                tail = log_path.read_text(errors="replace")[-2000:]
                raise StateError(
                    f"the loop process exited with {code} during start-up: {tail}",
                    field="loop_process",
                )
            try:
                seg = Segment.attach(name)
            except LsctlError:
                seg = None
            if seg is not None:
                if seg.header[H_LOOP_READY] == 1 and seg.header[H_LOOP_PID] == proc.pid:
                    return cls(seg, cfg, proc)
                seg.close()
            if time.monotonic() > deadline:
                proc.kill()
                raise StateError(
                    f"the loop process did not start within {timeout_s} s", field="loop_process"
                )
            time.sleep(0.01)

    def kill(self) -> None:
        """End the loop process now (SIGKILL)."""
        with contextlib.suppress(OSError):
            os.kill(self.pid, signal.SIGKILL)

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Stop the loop process cleanly (move aborted, amplifier off, driver closed) and
        take its last events. Idempotent."""
        self._shutting_down = True
        if not self.dead:
            with contextlib.suppress(LsctlError):
                self.invoke("shutdown", timeout_s=2.0)
            deadline = time.monotonic() + timeout_s
            while self._hdr[H_LOOP_READY] != 2 and not self.dead:
                if time.monotonic() > deadline:
                    self.kill()
                    break
                time.sleep(0.005)
            time.sleep(0.01)  # the link thread takes the last events
        self._stop.set()
        self.segment.to_service.ring()
        self._link.join(2.0)
        self._drain_events()
        if self.proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout_s)

    def close(self) -> None:
        """Detach (the loop process goes on if it runs)."""
        self._stop.set()
        self.segment.to_service.ring()  # the link thread wakes now, not after a beat
        if self._link.is_alive():
            self._link.join(2.0)
        with contextlib.suppress(Exception):
            self.segment.close()

    # The in-process Loop's start-up steps: the loop process has done them.
    def configure(self) -> None:
        """Nothing: the loop process opened the driver."""

    def activate(self) -> None:
        """Nothing: the loop process closed the loop."""

    def run(self, stop: Any) -> None:
        """Wait for ``stop`` (the main thread of the service process).

        Polled with ``is_set`` and a sleep, not ``stop.wait``: the SIGINT/SIGTERM handler
        sets ``stop`` on this same thread, and a signal arriving while ``wait`` holds the
        event's lock (re-acquiring it after a timeout) deadlocked the handler's ``set``
        on it: the service never exited.
        """
        while not stop.is_set():
            time.sleep(0.05)

    # ------------------------------------------------------------------ commands

    def invoke(self, name: str, *args: Any, timeout_s: float = 5.0) -> Any:
        """Run loop command ``name(*args)`` between two ticks and return its result.

        Raises
        ------
        LsctlError
            The loop's refusal, as it raised it.
        LsctlTimeoutError
            No answer within ``timeout_s`` [s].
        StateError
            The loop process is gone.
        """
        if self.dead:
            raise StateError(f"{name} refused: {self.dead}", field="loop")
        if name == "start_move":
            (ms,) = args
            self._meta[ms.run_id] = ms.metadata
            args = (dataclasses.replace(ms, metadata={}),)
        call_id = next(self._ids)
        slot = [threading.Event(), None]
        self._waiting[call_id] = slot
        data = pickle.dumps((call_id, name, args), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            with self._send_lock:
                self.segment.commands.put(data, timeout_s)
            self.segment.to_loop.ring()
            if not slot[0].wait(timeout_s):
                raise LsctlTimeoutError(
                    f"the loop process did not answer {name} within {timeout_s} s", field="loop"
                )
        finally:
            self._waiting.pop(call_id, None)
        ok, value = slot[1]
        if ok:
            return value
        raise (value if isinstance(value, LsctlError) else error_from_dict(value))

    # The in-process Loop's commands, each run between two ticks of the loop process.
    remote = True  # TargetService: call these directly, not through Loop.call

    def start_move(self, ms: Any) -> dict:
        """Start a validated :class:`target.loop.MoveStart` (its metadata stays here)."""
        return self.invoke("start_move", ms)

    def stop_move(self) -> dict:
        """Controlled stop of the move in progress."""
        return self.invoke("stop_move")

    def estop(self, timeout_s: float = 0.5) -> dict:
        """E-stop: FAULT now."""
        return self.invoke("estop", timeout_s=timeout_s)

    def reset(self) -> dict:
        """FAULT → the state before it."""
        return self.invoke("reset")

    def apply_active(self, active: Any) -> dict:
        """Swap in a deployment the service validated: its files and the shaper's taps
        go to the loop process, which builds fresh steppers and swaps them in between
        two ticks, all or nothing; then this mirror takes ``active``."""
        files = {
            "controller": active.controller_file,
            "plant": active.plant_file,
            "limits": active.limits_file,
            "shaper": active.shaper_file,
        }
        taps = active.shaper.taps if active.shaper is not None else None
        out = self.invoke("apply_files", files, taps, active.shaper_duration_s)
        self.active = active
        return out

    def host_presence(self, host_id: str, alive: bool) -> None:
        """A host's liveliness token came or went (not waited for)."""
        self.post("host_presence", host_id, alive)

    def post(self, name: str, *args: Any) -> None:
        """Send loop command ``name(*args)`` without waiting for its answer."""
        if self.dead:
            return
        data = pickle.dumps((0, name, args), protocol=pickle.HIGHEST_PROTOCOL)
        with self._send_lock, contextlib.suppress(LsctlError):
            self.segment.commands.put(data, 1.0)
            self.segment.to_loop.ring()

    # ------------------------------------------------------------------ link thread

    def _run_link(self) -> None:
        """The one reader of the event channel: drain it, beat, look at the loop; then
        block on the doorbell until the loop rings or the next beat is due.

        The doorbell is drained (in its ``wait``) before the channel is: a message the
        loop posts after this drain rings again, so none waits for the next beat.
        """
        hdr = self._hdr
        bell = self.segment.to_service
        ring = self.segment.ring
        beat_ns = int(self.beat_s * 1e9)
        next_beat = 0
        last_written = -1
        while not self._stop.is_set():
            now = time.monotonic_ns()
            hdr[H_SERVICE_HB_NS] = now
            got = self._drain_events()
            w = ring.written
            if got or w != last_written:
                last_written = w
                self.produced.set()
            if now >= next_beat:
                next_beat = now + beat_ns
                if not self.dead:
                    self._watch_loop()
            bell.wait((next_beat - time.monotonic_ns()) / 1e9)
            self.link_wakeups += 1

    def _drain_events(self) -> bool:
        with self._drain_lock:
            return self._drain_events_locked()

    def _drain_events_locked(self) -> bool:
        ch = self.segment.events
        got = False
        while (raw := ch.get()) is not None:
            got = True
            try:
                msg = pickle.loads(raw)
            except Exception:  # never stop reading over one bad message
                continue
            kind = msg[0]
            if kind == "reply":
                _, call_id, ok, value = msg
                slot = self._waiting.get(call_id)
                if slot is not None:
                    slot[1] = (ok, value)
                    slot[0].set()
            elif kind == "event":
                _, seq, ev, payload = msg
                if ev == "run_start":
                    run_id, _meta = payload
                    payload = (run_id, self._meta.pop(run_id, {}))
                self.events.put((seq, ev, payload))
            elif kind == "events":  # events with the state after them
                _, events, snap = msg
                self.snap = snap
                for seq, ev, payload in events:
                    if ev == "run_start":
                        run_id, _meta = payload
                        payload = (run_id, self._meta.pop(run_id, {}))
                    self.events.put((seq, ev, payload))
            elif kind == "snap":
                self.snap = msg[1]
        return got

    def _watch_loop(self) -> None:
        """Take the loop as gone if its process exited or its heartbeat stopped."""
        if self._hdr[H_LOOP_READY] == 2:
            if not self._shutting_down:  # ended by someone else (SIGTERM): gone all the same
                self._lose(f"loop process {self.pid} shut down")
            return  # asked to shut down: a clean end, whether it exited yet or not
        why = ""
        if self.proc is not None:
            code = self.proc.poll()
            if code is not None:
                why = f"loop process exited ({code})"
        elif not _alive(self.pid):
            why = f"loop process {self.pid} is gone"
        if not why:
            now = time.monotonic_ns()
            if now - self._watched_ns > self._loop_lost_ns // 2:
                # This process did not run for a while (the whole target frozen): the
                # loop's heartbeat is as old; it gets loop_lost_s from now.
                self._resumed_ns = now
            self._watched_ns = now
            b = self.segment.status.read()
            if (
                b is not None
                and now - max(b["heartbeat_ns"], self._resumed_ns) > self._loop_lost_ns
            ):
                why = f"loop process {self.pid} stopped ticking"
        if why:
            self._lose(why)

    def _lose(self, why: str) -> None:
        """The loop is gone: FAULT internal, an open run closed as not complete."""
        self._drain_events()
        self.dead = why
        seq = self.written
        fault = {"code": "internal", "message": why, "t_s": self.snap.get("t_s"), "seq": seq}
        self.snap = dict(self.snap, state=State.FAULT.value, fault=fault, move=None)
        self.events.put((seq, "event", {"t_s": fault["t_s"], "type": "fault", **fault}))
        self.events.put((seq, "run_end", {"complete": False, "reason": f"internal: {why}"}))
        for slot in list(self._waiting.values()):
            slot[1] = (False, StateError(f"refused: {why}", field="loop"))
            slot[0].set()

    # ------------------------------------------------------------------ what the service reads

    def block(self) -> dict:
        """The status block (the last one read, if the loop is gone)."""
        if not self.dead:
            with contextlib.suppress(LsctlError):
                b = self.segment.status.read()
                if b is not None:
                    self._block = b
        return self._block

    def state(self) -> State:
        if self.dead:
            return State.FAULT
        b = self.block()
        return _STATES[b["state"]] if b else State.UNCONFIGURED

    def fault(self) -> dict | None:
        if self.dead:
            return self.snap.get("fault")
        if self.state() is State.FAULT:
            return self.snap.get("fault") or {"code": "", "message": "", "t_s": None}
        return None

    @property
    def move(self) -> Any:
        """Not None while a move is in progress (the snapshot's move, or True)."""
        if self.dead:
            return None
        b = self.block()
        if not b or not b["bits"] & _B_MOVING:
            return None
        return self.snap.get("move") or True

    @property
    def recording(self) -> bool:
        b = self.block()
        return bool(b and b["bits"] & _B_REC) and not self.dead

    @property
    def hold_m(self) -> float:
        return self.block().get("hold_m", math.nan)

    @property
    def hold_generation(self) -> int:
        return int(self.block().get("hold_generation", 0))

    @property
    def written(self) -> int:
        """Samples the loop has written; every event of those samples is in :attr:`events`
        by the time this returns (the loop posts events before it publishes ``written``,
        and the channel is read here after ``written``): a reader that takes ``written``
        and then drains ``events``, as the publisher does, never reads a sample before
        the event that precedes it (the run_start of the run it belongs to)."""
        w = int(self.segment.ring.written)
        if not self.dead:
            self._drain_events()
        return w

    @property
    def consumed(self) -> int:
        return int(self._hdr[H_CONSUMED])

    @consumed.setter
    def consumed(self, n: int) -> None:
        self._hdr[H_CONSUMED] = int(n)

    @property
    def reader_lead(self) -> int:
        return int(self._hdr[H_READER_LEAD]) or self.ring_size // 2

    @reader_lead.setter
    def reader_lead(self, n: int) -> None:
        self._hdr[H_READER_LEAD] = int(n)

    def read_samples(self, start: int, stop: int) -> np.ndarray:
        """Samples ``start`` ≤ seq < ``stop`` that are still intact (a copy); those the
        loop overwrote before they were read are added to :attr:`lost`."""
        out, lost = self.segment.ring.read(start, stop)
        self.lost += lost
        return out if len(out) else np.zeros(0, SAMPLE_DTYPE)

    def status(self, timing: dict | None = None) -> dict:
        """The status object a :class:`target.loop.Loop` would give, from the segment."""
        snap = self.snap
        b = self.block()
        state = self.state()
        move = None
        if self.move is not None and isinstance(snap.get("move"), dict):
            move = dict(snap["move"])
            start = snap.get("move_start_tick")
            if start is not None:
                move["t_s"] = (b.get("written", 0) - start) * self.period_s
        base = b.get("base_m", math.nan)
        return {
            "stage_id": self.stage_id,
            "state": state.value,
            "t_s": b.get("t_s", snap.get("t_s")),
            "position_m": base if math.isfinite(base) else None,
            "hold_m": b.get("hold_m", snap.get("hold_m")),
            "u_v": b.get("u_v", 0.0),
            "amp_enabled": bool(b.get("bits", 0) & _B_AMP) and not self.dead,
            "fault": self.fault(),
            "move": move,
            "last_move": snap.get("last_move"),
            "active": snap.get("active"),
            "limits_file": snap.get("limits_file"),
            "timing": timing if timing is not None else self.stats.summary(),
            "rate_hz": self.rate_hz,
            "virtual_clock": self.virtual,
            "samples": b.get("written", 0),
            "software_version": __version__,
            "loop_process": {
                "pid": self.pid,
                "alive": not self.dead,
                "error": self.dead or None,
                "lost_samples": self.lost,
                "rt": snap.get("rt"),
            },
        }


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie child of this process counts as gone
    with contextlib.suppress(OSError, ValueError), open(f"/proc/{pid}/stat") as f:
        if f.read().rsplit(")", 1)[1].split()[0] == "Z":
            return False
    return True


def _rebuild_active(files: dict, rate_hz: float) -> Any:
    """The service's mirror of the loop's deployment (validated again, as any upload)."""
    from common.schemas import DeployCommand
    from target.deployment import build_active

    cmd = DeployCommand(
        controller=files["controller"],
        plant=files["plant"],
        limits=files["limits"],
        shaper=files["shaper"],
    )
    return build_active(None, cmd, rate_hz)
