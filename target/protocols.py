"""What the loop, the service and the publisher need of their collaborators.

Structural types (:class:`typing.Protocol`): any object with these members will
do, whatever its class. The real ones, checked in tests/target/test_protocols.py:

- :class:`Clock`: :class:`target.clock.RealTimeClock`, :class:`target.clock.VirtualClock`.
- :data:`LoopDriver`: :class:`target.drivers.base.Driver` itself (not a protocol), the base
  of every driver of :mod:`target.drivers` (sim, zenoh_io, cia402).
- :class:`RunRecorder`: :class:`target.runfiles.recorder.Recorder` and
  :class:`target.runfiles.recorder_proc.RecorderProcess`.
- :class:`RunStore`: :class:`target.runfiles.store.RunIndex`.
- :class:`SampleRing` (the loop as the publisher follows it) and
  :class:`ServiceLoop` (the loop as the service drives it):
  :class:`target.loop.Loop` in this process, :class:`target.shm_client.LoopClient`
  when the loop runs in a process of its own.
- :class:`BatchPublisher`: a ``zenoh.Publisher``.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from target.drivers.base import Driver

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "BatchPublisher",
    "Clock",
    "LoopDriver",
    "RunRecorder",
    "RunStore",
    "SampleRing",
    "ServiceLoop",
]


@runtime_checkable
class Clock(Protocol):
    """The loop's time base: deadline ``tick`` runs at ``tick`` periods after start."""

    virtual: bool  # ticks as fast as the CPU allows (simulation)
    tick: int  # the current deadline's number

    def start(self) -> None:
        """Take now as deadline 0."""

    def now_s(self) -> float:
        """Time since the start [s]."""
        ...

    def wait_next(self) -> tuple[float, int]:
        """Wait for the next deadline: (lateness [s], deadlines skipped [count])."""
        ...


#: What the loop's thread uses of a stage each tick (``read``, ``write``, ``enable``,
#: ``disable``, ``prepare_run``, ``configure_run``, ``close``, ``sensors``). The driver
#: contract has one home, the base class every driver derives from; the loop is typed
#: against it (a structural copy here had to be kept in step with it by hand).
LoopDriver = Driver


@runtime_checkable
class RunRecorder(Protocol):
    """Writes each move's run file from the samples and events it is fed, in order."""

    def start_run(self, run_id: str, metadata: dict[str, Any]) -> None:
        """Open run ``run_id`` with its metadata."""

    def write(self, samples: np.ndarray) -> None:
        """Queue samples (:data:`common.wire.SAMPLE_DTYPE` records) of the open run."""

    def event(self, event: dict) -> None:
        """Queue one loop event of the open run."""

    def finish_run(self, *, complete: bool = True, reason: str = "") -> None:
        """Close the open run (renamed and listed once its file is written)."""

    def set_on_run_end(self, callback: Callable[[], None] | None) -> None:
        """Call ``callback()`` once a closed run is listed (None: nothing)."""

    def poll(self) -> None:
        """Run the callbacks of runs closed since the last poll."""

    def behind(self, limit: int) -> bool:
        """More than ``limit`` writes are queued [count]."""
        ...

    def status(self) -> dict:
        """The recorder's status object (``ok``, ``writing``, ``queue_depth``, ...)."""
        ...

    def failed_runs(self) -> dict[str, str]:
        """Run ids whose write failed, and why."""
        ...


@runtime_checkable
class RunStore(Protocol):
    """The runs on disk, listed and served in chunks."""

    run_dir: Path

    def list(self) -> list[dict]:
        """One entry per run (``run_id``, ``complete``, ``sha256``, ...)."""
        ...

    def read_chunk(self, run_id: str, offset: int, length: int) -> bytes:
        """Bytes ``offset`` .. ``offset + length`` of complete run ``run_id``."""
        ...

    def ack(self, run_id: str) -> None:
        """Delete run ``run_id`` (the host has it)."""


@runtime_checkable
class BatchPublisher(Protocol):
    """Where telemetry batches go (a ``zenoh.Publisher``)."""

    def put(self, payload: bytes) -> Any:
        """Publish one encoded batch."""


@runtime_checkable
class SampleRing(Protocol):
    """The loop as its publisher follows it: the sample ring and the event queue."""

    virtual: bool
    period_s: float  # loop period [s]
    clock: Any  # ``t0_monotonic_s`` (real time) is read if it has one
    ring_size: int  # samples the ring holds (a power of two)
    written: int  # samples written so far
    consumed: int  # advanced by the reader
    reader_lead: int  # virtual clock: how far the loop may run ahead [samples]
    hand_over: Callable[[], None] | None  # virtual clock: called on the loop's thread
    events: queue.SimpleQueue  # (seq, kind, payload) in sequence order

    def read_samples(self, start: int, stop: int) -> np.ndarray:
        """Samples ``start`` <= seq < ``stop`` (a copy)."""
        ...


@runtime_checkable
class ServiceLoop(SampleRing, Protocol):
    """The loop as the service drives it (commands, status, host presence).

    A :class:`target.loop.Loop` in this process is also driven through
    ``Loop.call`` and its ``mailbox`` (its commands run between two ticks); a
    ``LoopClient`` (``remote = True``) has its commands called directly.
    """

    driver: Any  # prepare_run, disable; inject_fault on the simulated stage
    rate_hz: float
    lifecycle: Any  # state, fault
    stats: Any  # summary() -> the timing percentiles of status
    active: Any  # target.loop.Active
    move: Any  # the move in progress, or None
    recording: bool
    hold_m: float
    hold_generation: int

    def status(self, timing: dict | None = None) -> dict:
        """A status snapshot."""
        ...

    def host_presence(self, host_id: str, alive: bool) -> None:
        """A host's liveliness token appeared or went."""
