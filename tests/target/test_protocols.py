"""The real collaborators of the loop, the service and the publisher satisfy target.protocols.

No static type checker is installed in the project's environment, so the check is
structural at run time: ``isinstance`` against the ``runtime_checkable`` protocols
for objects cheap to build, and for classes only built with a process behind them
(``RecorderProcess``, ``LoopClient``), every member looked up on the class or among
the attributes its ``__init__`` assigns.
"""

from __future__ import annotations

import inspect
import queue
import typing

import pytest

from target import protocols as p
from target.clock import RealTimeClock, VirtualClock
from target.drivers.cia402 import Cia402Driver
from target.drivers.sim import SimDriver
from target.drivers.zenoh_io import ZenohIODriver
from target.loop import Loop
from target.publisher import Publisher
from target.runfiles.recorder import Recorder
from target.runfiles.recorder_proc import RecorderProcess
from target.runfiles.store import RunIndex
from target.shm_client import LoopClient


def _members(proto: type) -> set[str]:
    """Names a protocol requires (annotated attributes and methods, its bases' too)."""
    names: set[str] = set()
    for base in proto.__mro__:
        if base in (typing.Protocol, typing.Generic, object):
            continue
        names |= set(inspect.get_annotations(base))
        names |= {n for n, v in vars(base).items() if callable(v) and not n.startswith("_")}
    return names


def _missing(cls: type, proto: type) -> set[str]:
    """Members of ``proto`` neither on ``cls`` nor assigned by its ``__init__``."""
    inits = [vars(c)["__init__"] for c in cls.__mro__ if "__init__" in vars(c)]
    init = "".join(inspect.getsource(f) for f in inits if inspect.isfunction(f))
    return {
        n
        for n in _members(proto)
        if not hasattr(cls, n) and f"self.{n} =" not in init and f"self.{n}:" not in init
    }


def test_clocks_are_clocks():
    assert isinstance(RealTimeClock(1e-3), p.Clock)
    assert isinstance(VirtualClock(1e-3), p.Clock)


def test_drivers_are_loop_drivers():
    assert isinstance(SimDriver(), p.LoopDriver)
    for cls in (SimDriver, ZenohIODriver, Cia402Driver):
        assert _missing(cls, p.LoopDriver) == set(), cls


@pytest.mark.parametrize("cls", [Recorder, RecorderProcess])
def test_recorders_are_run_recorders(cls):
    assert issubclass(cls, p.RunRecorder)  # methods only: checked on the class


def test_run_index_is_a_run_store(tmp_path):
    assert isinstance(RunIndex(tmp_path), p.RunStore)


def test_loops_are_what_the_service_and_the_publisher_use(sim_loop):
    loop = sim_loop()
    assert isinstance(loop, p.ServiceLoop) and isinstance(loop, p.SampleRing)
    assert _missing(Loop, p.ServiceLoop) == set()
    assert _missing(LoopClient, p.ServiceLoop) == set()


def test_a_loop_drives_the_publisher_the_protocol_describes(sim_loop):
    """The members SampleRing names are the ones the publisher reads: a drain of a
    loop's ring through an object that has only those members publishes it all."""
    loop = sim_loop()
    for _ in range(300):
        loop.clock.wait_next()
        loop.tick(0.0)

    class Ring:  # exactly SampleRing's members, forwarded to the loop
        virtual = False
        period_s = loop.period_s
        clock = None
        ring_size = loop.ring_size
        written = loop.written
        consumed = 0
        reader_lead = 0
        hand_over = None
        events: queue.SimpleQueue = queue.SimpleQueue()

        def read_samples(self, start: int, stop: int):
            return loop.read_samples(start, stop)

    class Sink:
        def __init__(self) -> None:
            self.payloads: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.payloads.append(payload)

    ring, sink = Ring(), Sink()
    assert isinstance(ring, p.SampleRing) and isinstance(sink, p.BatchPublisher)

    class Cfg:
        telemetry_batch = 50
        telemetry_batch_virtual = 1000

    pub = Publisher(ring, Cfg(), None, lambda: None, lambda _m: None)  # type: ignore[arg-type]
    pub._telemetry_pub = sink
    pub._drain()
    assert pub.published == loop.written == ring.consumed and len(sink.payloads) == 6
