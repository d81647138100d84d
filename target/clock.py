"""Sleep policies of the loop: real time on absolute deadlines, or a virtual clock.

Both clocks give the loop the same interface, so the loop runs the identical
code path under either:

- :class:`RealTimeClock`: deadline ``k`` is ``t0 + k * period`` on the
  monotonic clock (absolute, so no drift accumulates). It sleeps until
  ``spin_s`` (~200 µs) before the deadline, then spins; the kernel's timer
  slack (~50 µs) makes a plain sleep late by that much. A tick whose deadline
  has already passed when the loop comes to wait for it is counted as an
  overrun and skipped: the clock moves to the next future deadline, never
  catching up in a burst. Its :attr:`RealTimeClock.prime` hook, if set, runs
  once when the sleep ends and at least ``prime_margin_s`` remain before the
  deadline: the loop computes the next tick's reference there and reads what the
  tick will read, so the tick starts at the deadline with warm caches.
- :class:`VirtualClock`: every deadline is "now"; time advances exactly one
  period per tick, lateness is 0, as fast as the CPU allows.

:func:`apply_rt_policy` asks for SCHED_FIFO and CPU pinning for the calling
thread, and reports what it got instead of failing when not permitted.
"""

from __future__ import annotations

import gc
import os
import threading
import time
from collections.abc import Callable

from common.os_threads import thread_ids

__all__ = ["RealTimeClock", "VirtualClock", "apply_rt_policy", "freeze_gc"]


class RealTimeClock:
    """Absolute deadlines on the monotonic clock, sleep then spin.

    Parameters
    ----------
    period_s : float
        Loop period [s].
    spin_s : float
        How long before each deadline to stop sleeping and spin [s].
    """

    virtual = False

    def __init__(
        self, period_s: float, spin_s: float = 200e-6, prime_margin_s: float = 100e-6
    ) -> None:
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self.prime_margin_s = float(prime_margin_s)
        #: Called (no arguments) between the sleep and the spin, before a deadline at
        #: least ``prime_margin_s`` [s] away; None: nothing.
        self.prime: Callable[[], None] | None = None
        self.tick = 0
        self._t0 = 0.0

    def start(self) -> None:
        """Take the current time as deadline 0 (tick 0 runs at once)."""
        self._t0 = time.monotonic()
        self.tick = 0

    @property
    def t0_monotonic_s(self) -> float:
        """``time.monotonic()`` at deadline 0 [s]: a process on the same machine adds a
        sample's ``t_s`` to it to get the sample's age."""
        return self._t0

    def now_s(self) -> float:
        """Time since :meth:`start` on the monotonic clock [s]."""
        return time.monotonic() - self._t0

    def wait_next(self) -> tuple[float, int]:
        """Block until the next deadline.

        Returns
        -------
        late_s : float
            How late the wake-up was after the deadline [s] (≥ 0).
        skipped : int
            Deadlines that had already passed and were skipped (overruns).
        """
        period = self.period_s
        k = self.tick + 1
        deadline = self._t0 + k * period
        now = time.monotonic()
        skipped = 0
        if now > deadline:
            skipped = int((now - deadline) / period) + 1
            k += skipped
            deadline = self._t0 + k * period
        self.tick = k
        sleep_s = deadline - now - self.spin_s
        if sleep_s > 0:
            time.sleep(sleep_s)
        prime = self.prime
        if prime is not None and deadline - time.monotonic() > self.prime_margin_s:
            prime()
        now = time.monotonic()
        while now < deadline:
            now = time.monotonic()
        return now - deadline, skipped


class VirtualClock:
    """A clock that advances one period per tick without waiting.

    Parameters
    ----------
    period_s : float
        Loop period [s]: the virtual time step.
    """

    virtual = True

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self.tick = 0

    def start(self) -> None:
        """Set virtual time to 0."""
        self.tick = 0

    def now_s(self) -> float:
        """Virtual time [s]: ticks times the period."""
        return self.tick * self.period_s

    def wait_next(self) -> tuple[float, int]:
        """Advance one period at once; never late, never skips."""
        self.tick += 1
        return 0.0, 0


def apply_rt_policy(
    priority: int | None = None,
    cpus: list[int] | None = None,
    helper_priority: int | None = None,
) -> dict:
    """Ask for SCHED_FIFO at ``priority`` and pin the calling thread to ``cpus``.

    Parameters
    ----------
    priority : int, optional
        SCHED_FIFO priority (1-99) of the calling thread; None leaves the scheduler alone.
    cpus : list of int, optional
        CPU numbers to pin the calling thread to; None leaves the affinity alone.
    helper_priority : int, optional
        SCHED_FIFO priority for every other thread of the process that exists now
        (publisher, recorder, Zenoh's). The loop shares the GIL with them: a helper
        preempted by an ordinary process while holding the GIL would hold up the
        loop for a whole time slice.

    Returns
    -------
    dict
        ``{"sched_fifo": bool, "priority", "cpus", "helpers", "notes": [str, ...]}``;
        a request that was not permitted is reported in ``notes``, not raised.
    """
    report: dict = {"sched_fifo": False, "priority": None, "cpus": None, "helpers": 0, "notes": []}
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            report["sched_fifo"] = True
            report["priority"] = int(priority)
        except (PermissionError, OSError, AttributeError) as err:
            report["notes"].append(f"SCHED_FIFO priority {priority} not permitted: {err}")
    if report["sched_fifo"] and helper_priority is not None:
        me = threading.get_native_id()
        for tid in thread_ids():
            if tid == me:
                continue
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(helper_priority)))
                report["helpers"] += 1
            except OSError as err:
                report["notes"].append(f"helper thread {tid}: {err}")
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            report["cpus"] = sorted(os.sched_getaffinity(0))
        except (PermissionError, OSError, AttributeError) as err:
            report["notes"].append(f"pinning to CPUs {cpus} not permitted: {err}")
    return report


def freeze_gc() -> None:
    """Collect once, then move every object alive after start-up out of the collector's
    view, so the collector's pauses in the loop stay short (it allocates little)."""
    gc.collect()
    gc.freeze()
