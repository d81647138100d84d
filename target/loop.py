"""The tick of the target: read → update → write, once per period, on one thread.

Reference path per tick: move profile → input shaper → controller →
saturation → driver. Other threads never touch the loop's state directly:

- commands come in through :meth:`Loop.call`, a mailbox (``SimpleQueue``) the
  loop drains after each tick and answers through a per-call ``SimpleQueue``;
  validated objects are swapped in whole, between moves;
- samples go out through a preallocated ring of :data:`SAMPLE_DTYPE` records
  (a ``bytearray`` the tick packs one record into with ``struct.pack_into``:
  ~0.2 µs, where a numpy record assignment costs ~3.6 µs; one writer: the
  loop; one reader, which follows :attr:`Loop.written` and copies blocks out
  as numpy records with :meth:`Loop.read_samples`: the service's publisher
  thread, or on the virtual clock the loop itself through :attr:`Loop.hand_over`)
  and events (run start/end, faults) through a ``SimpleQueue`` tagged with the
  sample sequence number they precede.

Nothing in the tick blocks on a lock, and no exception leaves it: a failure
becomes FAULT with a reason.

On the real-time clock the ordinary ticks of a move, and the ticks of a stage
holding still (ACTIVE, no move, not recording), run compiled
(:mod:`target.loop_rt`, :meth:`Loop.enable_rt_fast`): the same samples bit for
bit, one numba call a tick, its state written back to the loop's objects before
any command or any tick that is not ordinary. ``tet_us`` is from the start of
:meth:`Loop.tick` until the tick's sample is in the ring.

In virtual-clock mode the loop ticks as fast as the CPU allows while a move
or a recording is in progress and stands still while idle (it waits for the
next command instead), so a given sequence of commands always produces the
same samples: ``tet_us`` and ``late_us`` are recorded as 0 there, since they
measure the host computer, not the simulated stage.
"""

from __future__ import annotations

import functools
import math
import os
import queue
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from common import __version__
from common.errors import LsctlError, LsctlTimeoutError, StateError, ValidationError
from common.schemas import MoveCommand
from common.wire import FLAG_BITS, SAMPLE_DTYPE
from target.lifecycle import Lifecycle, State
from target.safety import Safety
from target.stats import TimingStats

if TYPE_CHECKING:
    import threading

    from common.controllers import ControllerStepper
    from common.profiles import OpenLoopStep, Profile
    from common.schemas import ControllerFile, LimitsFile, PlantFile, ShaperFile
    from common.shapers.discrete import ShaperStepper
    from target.drivers.base import PreparedRun
    from target.protocols import Clock, LoopDriver

__all__ = ["Active", "Loop", "MoveStart"]

_T = TypeVar("_T")

# The tick compares states by identity with these: an Enum member lookup
# (State.ACTIVE) costs ~65 ns, a module global ~10 ns.
_ACTIVE = State.ACTIVE
_FAULT = State.FAULT
# Virtual clock: the TET of every 16th tick goes into the statistics (counting one
# costs ~0.25 µs, 7 % of a tick there); every tick is counted.
_VIRTUAL_TET_EVERY_MASK = 15
_F_MOVING = FLAG_BITS["moving"]
_F_SHAPED = FLAG_BITS["shaped"]
_F_SAT = FLAG_BITS["saturated"]
_F_FAULT = FLAG_BITS["fault"]
_F_AMP = FLAG_BITS["amp_enabled"]
_F_OVERRUN = FLAG_BITS["overrun"]
_F_REC = FLAG_BITS["recording"]
# One ring record, packed as SAMPLE_DTYPE lays it out.
_STRUCT_CODES = {"<u8": "Q", "<f8": "d", "<f4": "f", "<u4": "I"}
_SAMPLE = struct.Struct(
    "<" + "".join(_STRUCT_CODES[SAMPLE_DTYPE.fields[n][0].str] for n in SAMPLE_DTYPE.names)
)
_RECORD_BYTES = _SAMPLE.size
assert SAMPLE_DTYPE.itemsize == _RECORD_BYTES


@dataclass
class Active:
    """What the target runs with: files (for status and run metadata) and their steppers.

    Built and validated off the loop's thread (``target.deployment``), then
    handed to the loop whole.
    """

    controller_file: ControllerFile
    plant_file: PlantFile
    limits_file: LimitsFile
    shaper_file: ShaperFile | None
    controller: ControllerStepper  # step(err_m) -> u_v, reset()
    shaper: ShaperStepper | None  # step(x) -> x_shaped, reset(x0)
    shaper_duration_s: float = 0.0

    @functools.cached_property
    def limits_json(self) -> dict[str, Any]:
        """The limits file as JSON, for status ``limits_file`` (computed once)."""
        return self.limits_file.model_dump(mode="json")

    def names(self) -> dict[str, str | None]:
        """Names of the active files, as in status ``active``."""
        return {
            "controller": self.controller_file.name,
            "shaper": self.shaper_file.name if self.shaper_file is not None else None,
            "plant": self.plant_file.name,
            "limits": self.limits_file.name,
        }


@dataclass
class MoveStart:
    """A validated move, ready for the loop (profile built off the loop's thread)."""

    cmd: MoveCommand
    run_id: str
    profile: Profile  # position_at(t_s) -> m, duration_s
    start_m: float
    metadata: dict[str, str]
    hold_generation: int
    host_alive: bool = True  # False: the watchdog counts from the start of the move
    # Driver.prepare_run of the move's tip knobs, done off the loop; None: done at start.
    prepared_run: PreparedRun | None = None


@dataclass
class _Move:
    start: MoveStart
    start_tick: int
    shaped: bool
    arrive_s: float  # profile + shaper: the reference has arrived
    end_s: float  # arrive + dwell
    prev_raw_m: float
    stopping: bool = False
    stop_reason: str = ""
    stop_code: str = ""  # a trip to raise once the controlled stop is complete
    stop_v_m_s: float = 0.0
    stop_done_s: float = math.inf
    host_deadline_s: float = math.inf
    position_at: Callable[[float], float] | None = None  # the profile's, looked up once
    wall_start_s: float = 0.0  # time.monotonic() at the start (virtual-clock speed)
    # An open-loop voltage step (common.profiles.OpenLoopStep) while it lasts, else None.
    open_loop: OpenLoopStep | None = None


class Loop:
    """The 1 kHz loop of one stage.

    Parameters
    ----------
    driver : target.drivers.base.Driver
        An opened driver.
    clock : RealTimeClock or VirtualClock
        Sleep policy (``target.clock``).
    active : Active
        The controller, shaper, plant and limits to start with.
    stage_id : str
        Stage id (run ids, status).
    rate_hz : float
        Loop rate [Hz].
    encoder_max_speed_m_s : float
        Encoder card speed limit [m/s] (safety).
    ring_size : int
        Samples the ring holds (power of two).
    post_fault_record_s : float
        How long a run keeps recording after a fault [s] (shows the stop).
    """

    def __init__(
        self,
        driver: LoopDriver,
        clock: Clock,
        active: Active,
        *,
        stage_id: str,
        rate_hz: float,
        encoder_max_speed_m_s: float = 1.25,
        ring_size: int = 1 << 17,
        post_fault_record_s: float = 0.5,
    ) -> None:
        if ring_size & (ring_size - 1):
            raise ValidationError(f"ring_size {ring_size} must be a power of two")
        self.driver = driver
        self.clock = clock
        self.virtual = bool(clock.virtual)
        self.stage_id = stage_id
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.active = active
        self.lifecycle = Lifecycle()
        self.safety = Safety(active.limits_file, self.period_s, encoder_max_speed_m_s)
        self.stats = TimingStats()
        self.mailbox: queue.SimpleQueue = queue.SimpleQueue()
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.ring_size = ring_size
        self._ring = bytearray(ring_size * _RECORD_BYTES)
        # Written once now, so that no tick takes a page fault on its first lap (the
        # zeroed pages of a fresh allocation are mapped on first write; in a VM that
        # can cost the host's fault too: milliseconds, measured as late ticks).
        np.frombuffer(self._ring, dtype=np.uint8).fill(0)
        self._ring_records = np.frombuffer(self._ring, dtype=SAMPLE_DTYPE)
        self._pack = _SAMPLE.pack_into
        self._mask = ring_size - 1
        self.written = 0  # samples written so far; the next sample's seq
        self.consumed = 0  # advanced by the reader (virtual-clock back-pressure)
        # Virtual clock: how far [samples] the loop may run ahead of the reader. There,
        # hand_over (if set) is called on the loop's thread to take the samples (and
        # advance consumed); without it the loop waits for a reader thread.
        self.reader_lead = ring_size // 2
        self.hand_over: Callable[[], None] | None = None
        self.move: _Move | None = None
        self.last_move: dict | None = None
        self.hold_m = 0.0
        self.hold_generation = 0
        self.recording_until_s = -1.0  # record while t_s < this (post-fault tail)
        self.recording = False
        self.t_s = 0.0
        self.base_m = math.nan
        self.u_v = 0.0
        self.amp_enabled = False
        self._post_fault_s = float(post_fault_record_s)
        self._overrun_flag = 0
        self._sample_seq = -1
        self.running = False
        # Real time: the compiled tick (target.loop_rt.RtFast) once enable_rt_fast ran,
        # and it again in _rt while the move's ticks run compiled (None: Python ticks).
        self._rt_path: Any = None
        self._rt: Any = None

    # ------------------------------------------------------------------ lifecycle

    def configure(self) -> None:
        """UNCONFIGURED → INACTIVE: the driver is open; take the first reading."""
        self.lifecycle.configure()
        s = self.driver.read()
        self.base_m = s.base_m
        self.safety.rebase(s.base_m)

    def activate(self) -> None:
        """INACTIVE → ACTIVE: hold the current position, enable the amplifier."""
        self.lifecycle.activate()
        self._close_loop_here()

    def _close_loop_here(self) -> None:
        s = self.driver.read()
        base = s.base_m if math.isfinite(s.base_m) else 0.0
        self.hold_m = base
        self.hold_generation += 1
        self.safety.rebase(base)
        self.active.controller.reset()
        if self.active.shaper is not None:
            self.active.shaper.reset(base)
        self.driver.enable()
        self.amp_enabled = True

    # ------------------------------------------------------------------ cross-thread API

    def call(self, fn: Callable[[], _T], timeout_s: float = 5.0) -> _T:
        """Run ``fn()`` on the loop's thread between ticks and return its result.

        Called from other threads (Zenoh callbacks). An :class:`LsctlError`
        raised by ``fn`` is raised here, without the loop thread's traceback.

        Raises
        ------
        LsctlTimeoutError
            The loop did not run the call within ``timeout_s`` [s].
        """
        reply: queue.SimpleQueue = queue.SimpleQueue()
        self.mailbox.put((fn, reply))
        try:
            ok, value = reply.get(timeout=timeout_s)
        except queue.Empty:
            raise LsctlTimeoutError(
                f"the loop did not answer within {timeout_s} s", field="loop"
            ) from None
        if ok:
            return value
        # A raised exception held by a local of this frame is a cycle (exception ->
        # traceback -> frame -> exception) that only the garbage collector breaks; the
        # traceback also holds the caller's frames, so a Zenoh query in one of them
        # stayed open, unanswered as far as its sender knew, until the collector ran.
        err = value.with_traceback(None)
        del value
        try:
            raise err
        finally:
            del err

    def _drain_mailbox(self) -> None:
        if self._rt is not None:
            self._rt_exit()  # a command sees (and changes) the loop's own objects
        mb = self.mailbox
        while not mb.empty():
            fn, reply = mb.get_nowait()
            self._run_call(fn, reply)

    def _run_call(self, fn: Callable[[], Any], reply: queue.SimpleQueue) -> None:
        try:
            reply.put((True, fn()))
        except LsctlError as err:
            reply.put((False, err))
        except Exception as err:  # a bug in a command must not stop the loop
            reply.put((False, LsctlError(f"internal error: {type(err).__name__}: {err}")))

    def read_samples(self, start: int, stop: int) -> np.ndarray:
        """Samples ``start`` ≤ seq < ``stop`` as :data:`SAMPLE_DTYPE` records (a copy).

        For the reader thread; the range must not wrap the ring (``start`` and
        ``stop - 1`` in the same lap) and must still be held (``written - start``
        ≤ ring size).
        """
        i = (start & self._mask) * _RECORD_BYTES
        # a bytes slice, then a view: ~10x faster than copying the structured records
        chunk = self._ring[i : i + (stop - start) * _RECORD_BYTES]
        return np.frombuffer(chunk, dtype=SAMPLE_DTYPE)

    def _event(self, kind: str, payload: Any) -> None:
        self.events.put((self.written, kind, payload))

    # ------------------------------------------------------------------ commands (loop thread)

    def apply_active(self, new: Active) -> dict:
        """Swap in a validated deployment (between moves only)."""
        if self._rt is not None:
            self._rt_exit()  # holding compiled: the steppers' state back first
        if self.move is not None:
            raise StateError("deploy refused: a move is in progress", field="state")
        self.active = new
        self.safety.set_limits(new.limits_file)
        new.controller.reset()
        if new.shaper is not None:
            new.shaper.reset(self.hold_m)
        names = new.names()
        self._event("event", {"t_s": self.t_s, "type": "deploy", "active": names})
        return {"active": names}

    def start_move(self, ms: MoveStart) -> dict:
        """Start a validated move on the next tick; opens its run."""
        if self._rt is not None:
            self._rt_exit()  # holding compiled: the loop's objects as the last tick left them
        state = self.lifecycle.state
        if state is not State.ACTIVE:
            raise StateError(f"move refused in state {state.value}", field="state")
        if self.move is not None:
            raise StateError(
                f"move refused: move {self.move.start.cmd.move_id!r} is in progress",
                field="state",
            )
        if ms.hold_generation != self.hold_generation:
            raise StateError("move refused: the stage moved since it was planned; retry")
        cmd = ms.cmd
        if ms.prepared_run is not None:
            self.driver.configure_run(ms.prepared_run)  # O(1): prepared by the command handler
        elif cmd.tip_mass_kg is not None or cmd.tip_offset_m is not None:
            self.driver.configure_run(tip_mass_kg=cmd.tip_mass_kg, tip_offset_m=cmd.tip_offset_m)
        shaped = cmd.shaper is not None and self.active.shaper is not None
        if shaped:
            self.active.shaper.reset(self.hold_m)
        arrive = float(ms.profile.duration_s) + (self.active.shaper_duration_s if shaped else 0.0)
        start_tick = self.written
        self.safety.rest_accel()
        self.move = _Move(
            start=ms,
            start_tick=start_tick,
            shaped=shaped,
            arrive_s=arrive,
            end_s=arrive + cmd.dwell_s,
            prev_raw_m=ms.start_m,
            position_at=ms.profile.position_at,
            wall_start_s=time.monotonic(),
            open_loop=ms.profile if ms.profile.name == "step" else None,
        )
        if cmd.host_id is not None and not ms.host_alive:
            self.move.host_deadline_s = self.t_s + self.active.limits_file.watchdog.timeout_s
        self.recording = True
        self.recording_until_s = math.inf
        self._event("run_start", (ms.run_id, ms.metadata))
        self._event(
            "event",
            {
                "t_s": self.t_s,
                "type": "move_start",
                "move_id": cmd.move_id,
                "run_id": ms.run_id,
                "shaped": shaped,
            },
        )
        return {"move_id": cmd.move_id, "run_id": ms.run_id, "start_tick": start_tick}

    def stop_move(self, reason: str = "stop requested", code: str = "") -> dict:
        """Controlled stop of the move in progress: decelerate the reference at
        ``accel_max_m_s2`` and let the shaper settle; the move ends ``aborted``."""
        if self._rt is not None:
            self._rt_exit()
        mv = self.move
        if mv is None:
            return {"stopped": False}
        if not mv.stopping:
            mv.stopping = True
            mv.stop_reason = reason
            mv.stop_code = code
            rel_s = (self.written - 1 - mv.start_tick) * self.period_s
            if mv.open_loop is not None:  # the loop closes where the base is, and holds
                self._close_open_loop(mv, rel_s, self.base_m, "stop")
            mv.stop_v_m_s = float(mv.start.profile.velocity_at(rel_s))
            self._event("event", {"t_s": self.t_s, "type": "stop", "reason": reason})
        return {"stopped": True, "move_id": mv.start.cmd.move_id}

    def estop(self) -> dict:
        """E-stop: FAULT(``estop``), output 0 and amplifier disabled now."""
        self._trip("estop", "E-stop requested")
        return {"state": self.lifecycle.state.value}

    def reset(self) -> dict:
        """FAULT → the state before the fault; ACTIVE holds the current position."""
        back = self.lifecycle.reset()
        self.driver.sensors.ok = True
        self.driver.sensors.reason = ""
        if back is State.ACTIVE:
            self._close_loop_here()
        self._event("event", {"t_s": self.t_s, "type": "reset", "state": back.value})
        return {"state": back.value}

    def host_presence(self, host_id: str, alive: bool) -> None:
        """The service saw a host's liveliness token appear or disappear."""
        if self._rt is not None:
            self._rt_exit()
        mv = self.move
        if mv is None or mv.start.cmd.host_id != host_id:
            return
        if alive:
            mv.host_deadline_s = math.inf
            return
        wd = self.active.limits_file.watchdog
        mv.host_deadline_s = self.t_s + wd.timeout_s
        self._event(
            "event",
            {"t_s": self.t_s, "type": "host_gone", "host_id": host_id, "action": wd.action},
        )

    # ------------------------------------------------------------------ the tick

    def _trip(self, code: str, message: str) -> None:
        """Fault now: output 0, amplifier disabled, the move failed, the reason kept."""
        if self._rt is not None:
            self._rt_exit()
        self.driver.disable()
        self.amp_enabled = False
        self.u_v = 0.0
        if not self.lifecycle.trip(code, message, self.t_s):
            return
        self.lifecycle.fault["seq"] = self.written
        self._event("event", {"t_s": self.t_s, "type": "fault", "code": code, "message": message})
        if self.move is not None:
            self._end_move("failed", f"{code}: {message}")
        if self.recording:
            self.recording_until_s = self.t_s + self._post_fault_s

    def _end_move(self, state: str, reason: str) -> None:
        mv = self.move
        self.move = None
        cmd = mv.start.cmd
        self.last_move = {
            "move_id": cmd.move_id,
            "run_id": mv.start.run_id,
            "state": state,
            "reason": reason,
            "t_end_s": self.t_s,
            "duration_s": (self.written - mv.start_tick) * self.period_s,
            "wall_s": time.monotonic() - mv.wall_start_s,
        }
        self._event("event", {"t_s": self.t_s, "type": "move_end", **self.last_move})
        self.recording_until_s = self.t_s  # the dwell is part of the move

    def _open_loop_lasts(self, mv: _Move, rel_s: float, base_m: float) -> bool:
        """Whether a move's open-loop step goes on this tick; if not, the loop closes here."""
        step = mv.open_loop
        if rel_s < step.duration_s and not step.reached(base_m):
            mv.prev_raw_m = base_m
            return True
        self._close_open_loop(
            mv, rel_s, base_m, "duration" if rel_s >= step.duration_s else "position"
        )
        return False

    def _close_open_loop(self, mv: _Move, rel_s: float, base_m: float, why: str) -> None:
        """End a move's open-loop step: hold ``base_m`` [m] closed-loop for the dwell."""
        mv.open_loop = None
        mv.prev_raw_m = base_m
        mv.position_at = lambda _t_s, hold=base_m: hold
        mv.arrive_s = rel_s
        mv.end_s = rel_s + mv.start.cmd.dwell_s
        self.active.controller.reset()  # bumpless: no error history from before the step
        self._event(
            "event",
            {"t_s": self.t_s, "type": "step_end", "reason": why, "position_m": base_m,
             "step_s": rel_s},
        )  # fmt: skip

    def _reference(self, mv: _Move, rel_s: float) -> tuple[float, int]:
        """Raw reference [m] of a stopping move at ``rel_s`` after its start, and its flags.

        Only a stopping move comes here (``tick`` takes a running move's reference from
        its profile): it decelerates at ``accel_max_m_s2`` from the stop's velocity."""
        v = mv.stop_v_m_s
        if v != 0.0:
            dv = self.active.limits_file.accel_max_m_s2 * self.period_s
            v = max(0.0, v - dv) if v > 0.0 else min(0.0, v + dv)
            mv.stop_v_m_s = v
            mv.prev_raw_m += v * self.period_s
            if v == 0.0:
                mv.stop_done_s = rel_s + (self.active.shaper_duration_s if mv.shaped else 0.0)
        elif mv.stop_done_s == math.inf:
            mv.stop_done_s = rel_s + (self.active.shaper_duration_s if mv.shaped else 0.0)
        return mv.prev_raw_m, _F_MOVING

    def tick(self, late_s: float) -> None:
        """One period: read → update → write, then answer pending commands.

        Never raises; an exception becomes FAULT(``internal``).
        """
        t_start = time.perf_counter()
        rt = self._rt
        if rt is not None:
            # An ordinary tick of a move or of holding, compiled (target.loop_rt): the
            # reference here, the rest in one call; 0 back means not ordinary: the
            # Python tick runs it.
            seq = self.written
            late_us = late_s * 1e6
            mv = rt.mv
            try:  # _rt_step, inlined (a call less a tick, on cold caches)
                if mv is None:  # holding
                    ref_raw = rt.hold_m
                elif rt.primed_seq == seq:  # the clock's prime computed it
                    ref_raw = rt.primed_ref
                else:
                    ref_raw = mv.position_at((seq - mv.start_tick) * self.period_s)
                done = rt.step(rt.f, rt.ki, rt.plant, rt.ring, ref_raw, seq, self.clock.tick,
                               late_us, self._overrun_flag, 0)  # fmt: skip
            except Exception:
                done = 0  # the Python tick meets the failure and faults with it
            if done:
                rt.pack_tet(rt.ring_buf, (seq & self._mask) * _RECORD_BYTES + rt.tet_offset,
                            (time.perf_counter() - t_start) * 1e6)  # fmt: skip
                self._overrun_flag = 0
                self._sample_seq = seq
                self.written = seq + 1
                self.t_s = self.clock.tick * self.period_s
                f = rt.f  # no tuple: nothing for the garbage collector per tick
                self.base_m = f.item(rt.i_base)
                self.u_v = f.item(rt.i_u)
                self.stats.add((time.perf_counter() - t_start) * 1e6, late_us)
                if done == 2:  # the sim kernel raised a flag: Python handles it
                    self._rt_exit()
                if not self.mailbox.empty():
                    self._drain_mailbox()
                return
            self._rt_exit()
        try:
            self._tick_body(late_s, t_start)
        except Exception as err:
            self._trip("internal", f"{type(err).__name__}: {err}")
            self.driver.write(0.0)
            self._fault_sample()
        if not self.mailbox.empty():
            self._drain_mailbox()
        if self._rt_path is not None:
            self._rt_enter()

    def enable_rt_fast(self) -> bool:
        """Real time: tick the ordinary ticks of a move, and of holding, compiled
        (``target.loop_rt``), unless ``LSCTL_LOOP_FAST=0``; compiles (or loads) the kernel
        now. Returns whether it is on."""
        if self.virtual or os.environ.get("LSCTL_LOOP_FAST", "1") == "0":
            return False
        try:
            from target.loop_rt import RtFast

            self._rt_path = RtFast(self._ring_records, self._ring)
        except Exception:  # no compiled kernel (numba could not build or load it)
            self._rt_path = None
            return False  # the Python tick, as with LSCTL_LOOP_FAST=0
        if hasattr(self.clock, "prime"):
            self.clock.prime = self._rt_prime
        return True

    def _rt_step(self, rt: Any, seq: int, late_us: float, dry: int) -> int:
        """The compiled tick of sample ``seq`` (``dry``: read only, see ``loop_rt.rt_tick``;
        :meth:`tick` has the same lines inlined).

        The prime runs this same code dry before the deadline, so the tick finds it
        (and what it reads) in the caches. Returns the kernel's answer, 0 on a failure
        (the Python tick then meets it and faults with it)."""
        try:
            mv = rt.mv
            if mv is None:  # holding
                ref_raw = rt.hold_m
            elif rt.primed_seq == seq:  # the clock's prime computed it before the deadline
                ref_raw = rt.primed_ref
            else:
                ref_raw = mv.position_at((seq - mv.start_tick) * self.period_s)
            return rt.step(rt.f, rt.ki, rt.plant, rt.ring, ref_raw, seq, self.clock.tick,
                           late_us, self._overrun_flag, dry)  # fmt: skip
        except Exception:
            return 0

    def _rt_prime(self) -> None:
        """Before the deadline (the clock's prime hook): the next tick's reference, and a
        dry run of the kernel that reads what the tick will (warm caches at the deadline).

        The reference depends on the move and the sample's seq only, and neither can
        change before the tick (commands are drained after a tick)."""
        rt = self._rt
        if rt is None:
            return
        seq = self.written
        mv = rt.mv
        if mv is None:  # holding: the reference is hold_m
            self._rt_step(rt, seq, 0.0, 1)
            return
        try:
            rt.primed_ref = mv.position_at((seq - mv.start_tick) * self.period_s)
            rt.primed_seq = seq
        except Exception:
            rt.primed_seq = -1  # the tick computes it itself (and meets the failure)
            return
        self._rt_step(rt, seq, 0.0, 1)

    def _rt_enter(self) -> None:
        """After a Python tick: the next ticks compiled, if the move is ordinary or the
        stage holds (``target.loop_rt``)."""
        if self._rt is None and self._rt_path.enter(self):
            self._rt = self._rt_path

    def _rt_exit(self) -> None:
        """The compiled path's state back into the loop's objects; Python ticks next."""
        rt = self._rt
        self._rt = None
        rt.exit(self)

    def _fault_sample(self) -> None:
        """The sample of a tick that failed half-way: what is known, output 0, FAULT."""
        seq = self.written
        if seq != self._sample_seq:  # the failure came before the sample was written
            return
        s = self.driver.sensors
        flags = _F_FAULT | (_F_REC if self.recording else 0)
        hold = self.hold_m
        self._pack(
            self._ring, (seq & self._mask) * _RECORD_BYTES,
            seq, self.t_s, hold, hold, s.base_m, s.accel_v, 0.0, hold - s.base_m,
            0.0, 0.0, flags, s.tip_m, s.base_true_m,
        )  # fmt: skip
        self.written = seq + 1

    def _tick_body(self, late_s: float, t_start: float) -> None:
        driver = self.driver
        lc = self.lifecycle
        seq = self.written
        self._sample_seq = seq
        t_s = self.clock.tick * self.period_s
        self.t_s = t_s
        s = driver.read()
        base = s.base_m
        self.base_m = base
        safety = self.safety
        code = safety.check_sensors(base, s.accel_v, s.ok, s.reason)
        ref_raw = ref = self.hold_m
        u = 0.0
        flags = self._overrun_flag
        self._overrun_flag = 0
        state = lc.state
        mv = self.move
        if state is _ACTIVE:
            active = self.active
            step = None
            if mv is not None:
                rel = (seq - mv.start_tick) * self.period_s
                if mv.open_loop is not None and self._open_loop_lasts(mv, rel, base):
                    step = mv.open_loop
                    ref_raw = base  # the reference is the base: no following error
                    flags |= _F_MOVING
                elif mv.stopping:
                    ref_raw, f = self._reference(mv, rel)
                    flags |= f
                else:
                    ref_raw = mv.position_at(rel)
                    mv.prev_raw_m = ref_raw
                    if rel < mv.arrive_s:
                        flags |= _F_MOVING
                if mv.shaped:
                    ref = active.shaper.step(ref_raw)
                    flags |= _F_SHAPED
                else:
                    ref = ref_raw
            err = ref - base
            ctl = active.controller
            u_c = ctl.step(err) if step is None else step.voltage_v
            u = safety.clamp(u_c)
            if u != u_c or ctl.saturated:
                flags |= _F_SAT
            if not code:
                code = safety.check_following(err)
                if not code and mv is not None:
                    code = safety.check_accel(s.accel_v)
            if not code and u != u:
                code, safety.message = "internal", f"controller output {u_c} is not finite"
            if code:
                self._trip(code, safety.message)
                u = 0.0
            elif mv is not None:
                self._advance_move(mv, rel, ref)
        else:
            err = ref - base
            if code and state is not _FAULT:
                self._trip(code, safety.message)
        if lc.state is _FAULT:
            flags |= _F_FAULT
            u = 0.0
        if self.amp_enabled:
            flags |= _F_AMP
        driver.write(u)
        self.u_v = u
        rec = self.recording
        if rec:
            if t_s < self.recording_until_s or self.move is not None:
                flags |= _F_REC
            else:
                self.recording = False
                last = self.last_move or {}
                done = last.get("state") == "done"
                self._event("run_end", {"complete": done, "reason": last.get("reason", "")})
        if self.virtual:
            tet_us = late_us = 0.0
        else:
            late_us = late_s * 1e6
            tet_us = (time.perf_counter() - t_start) * 1e6
        self._pack(
            self._ring,
            (seq & self._mask) * _RECORD_BYTES,
            seq,
            t_s,
            ref_raw,
            ref,
            base,
            s.accel_v,
            u,
            err,
            tet_us,
            late_us,
            flags,
            s.tip_m,
            s.base_true_m,
        )
        self.written = seq + 1
        stats = self.stats
        if not self.virtual:
            stats.add((time.perf_counter() - t_start) * 1e6, late_s * 1e6)
        elif seq & _VIRTUAL_TET_EVERY_MASK:
            stats.ticks += 1
        else:
            stats.add_tet((time.perf_counter() - t_start) * 1e6)

    def _advance_move(self, mv: _Move, rel_s: float, ref_m: float) -> None:
        """Move bookkeeping after a healthy tick: watchdog, end of stop, end of move."""
        if self.t_s >= mv.host_deadline_s:
            mv.host_deadline_s = math.inf
            action = self.active.limits_file.watchdog.action
            host = mv.start.cmd.host_id
            if action == "stop":
                self.stop_move(f"host {host!r} lost", code="host_lost")
            else:
                self._event("event", {"t_s": self.t_s, "type": "watchdog", "action": "finish"})
        if mv.stopping:
            if rel_s >= mv.stop_done_s:
                self.hold_m = ref_m
                self.hold_generation += 1
                self._end_move("aborted", mv.stop_reason)
                if mv.stop_code:
                    self._trip(mv.stop_code, mv.stop_reason)
        elif rel_s >= mv.end_s:
            self.hold_m = ref_m
            self.hold_generation += 1
            self._end_move("done", "")

    # ------------------------------------------------------------------ running

    def busy(self) -> bool:
        """True while a move or a recording is in progress (virtual clock: tick)."""
        return self.move is not None or self.recording

    def run(self, stop: threading.Event) -> None:
        """Tick until ``stop`` (a ``threading.Event``) is set.

        With a real-time clock it ticks at every deadline; with a virtual clock
        it ticks flat out while :meth:`busy` and otherwise waits for commands.
        """
        clock = self.clock
        stats = self.stats
        self.enable_rt_fast()
        self.running = True
        clock.start()
        try:
            if self.virtual:
                self._run_virtual(stop)
                return
            while not stop.is_set():
                late_s, skipped = clock.wait_next()
                if skipped:
                    stats.add_overruns(skipped)
                    self._overrun_flag = _F_OVERRUN
                self.tick(late_s)
        finally:
            self.running = False
            self._drain_mailbox()

    def _run_virtual(self, stop: threading.Event) -> None:
        clock = self.clock
        hand_over = self.hand_over
        while not stop.is_set():
            if not self.busy():
                if self.consumed != self.written and hand_over is not None:
                    hand_over()  # the run's last samples and its end, now
                try:
                    fn, reply = self.mailbox.get(timeout=0.05)
                except queue.Empty:
                    continue
                self._run_call(fn, reply)
                continue
            ahead = self.reader_lead - (self.written - self.consumed)
            if ahead <= 0:
                if hand_over is not None:
                    hand_over()
                else:
                    time.sleep(0.0002)  # let the reader thread catch up; virtual time waits
                continue
            # Up to the next hand-over without the checks above (~0.2 µs a tick);
            # stop is seen within one batch.
            wait_next = clock.wait_next
            tick = self.tick
            for _ in range(ahead):
                wait_next()
                tick(0.0)
                if self.move is None and not self.recording:  # not busy(), inline
                    break

    def shutdown(self) -> None:
        """End a move and its run, disable the amplifier, close the driver: FINALIZED."""
        if self._rt is not None:
            self._rt_exit()
        if self.move is not None:
            self._end_move("aborted", "target shut down")
        if self.recording:
            self.recording = False
            self._event("run_end", {"complete": True, "reason": "target shut down"})
        self.driver.disable()
        self.amp_enabled = False
        self.driver.close()
        self.lifecycle.shutdown()

    def status(self, timing: dict | None = None) -> dict:
        """A status snapshot (read from other threads; values may be one tick apart).

        ``timing``: a recent :meth:`TimingStats.summary` to use instead of computing
        one (the percentile scan is the costly part).
        """
        lc = self.lifecycle
        mv = self.move
        move = None
        if mv is not None:
            cmd = mv.start.cmd
            move = {
                "move_id": cmd.move_id,
                "run_id": mv.start.run_id,
                "t_s": (self.written - mv.start_tick) * self.period_s,
                "arrive_s": mv.arrive_s,
                "end_s": mv.end_s,
                "stopping": mv.stopping,
                "shaped": mv.shaped,
            }
        base = self.base_m
        return {
            "stage_id": self.stage_id,
            "state": lc.state.value,
            "t_s": self.t_s,
            "position_m": base if math.isfinite(base) else None,
            "hold_m": self.hold_m,
            "u_v": self.u_v,
            "amp_enabled": self.amp_enabled,
            "fault": dict(lc.fault) if lc.fault else None,
            "move": move,
            "last_move": dict(self.last_move) if self.last_move else None,
            "active": self.active.names(),
            # what a host checks a move against before sending it (host.deploy.known_limits)
            "limits_file": self.active.limits_json,
            "timing": timing if timing is not None else self.stats.summary(),
            "rate_hz": self.rate_hz,
            "virtual_clock": self.virtual,
            "samples": self.written,
            "software_version": __version__,
        }
