"""The host's command path at a real-time priority, when the system permits it.

A ``POST /moves`` reaches the target's loop through the host's event-loop thread
(HTTP, validation, the tracker, ``session.get``) and Zenoh's threads of the host
(the query goes out on its ``tx`` thread). The target's own Zenoh threads run at
SCHED_FIFO (``rt_helper_priority``, 1); the host's ran as ordinary processes, and
on a loaded machine they waited for a CPU: over 100 moves in ``bench_host`` (load
3-4 on 2 cores) the event-loop thread spent 4.1 s runnable but not running
against 2.9 s running, and the slow requests' time between the request's arrival
and the query was mostly that wait (``/proc/thread-self/schedstat``, host/trace.py).

:func:`apply_command_priority` puts the calling thread (the event loop's), every
thread Zenoh has started and the telemetry worker at SCHED_FIFO ``priority`` with
``SCHED_RESET_ON_FORK``: a thread any of them starts later (``asyncio.to_thread``'s
workers, which compute a move's metrics, hash pulled chunks, write reports, run tune
jobs) is an ordinary one again. Batch work never runs above ordinary processes;
the threads that do wait on sockets and queues almost all the time. A thread
already started by Python (the default executor's workers) is left alone.
"""

from __future__ import annotations

import os
import threading

from common.os_threads import thread_ids

__all__ = ["apply_command_priority"]

#: OS thread names left at their policy (jemalloc's purge thread is no command path).
_SKIP_NAMES = ("jemalloc_bg_thd",)


def apply_command_priority(priority: int | None, keep: tuple[int, ...] = ()) -> dict:
    """SCHED_FIFO ``priority`` for the calling thread, Zenoh's threads and ``keep``.

    Parameters
    ----------
    priority : int or None
        SCHED_FIFO priority (1-99); None changes nothing.
    keep : tuple of int
        Native ids of Python threads to raise too (the telemetry worker); every
        other Python thread stays as it is.

    Returns
    -------
    dict
        ``{"sched_fifo": bool, "priority", "threads": n raised, "notes": [str]}``; a
        policy not permitted is reported in ``notes``, not raised.
    """
    report: dict = {"sched_fifo": False, "priority": None, "threads": 0, "notes": []}
    if priority is None:
        return report
    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        report["notes"].append("SCHED_FIFO is not available on this system")
        return report
    policy |= getattr(os, "SCHED_RESET_ON_FORK", 0)
    param = os.sched_param(int(priority))
    try:
        os.sched_setscheduler(0, policy, param)
    except OSError as err:  # PermissionError without CAP_SYS_NICE / RLIMIT_RTPRIO
        report["notes"].append(f"SCHED_FIFO priority {priority} not permitted: {err}")
        return report
    report["sched_fifo"] = True
    report["priority"] = int(priority)
    report["threads"] = 1
    me = threading.get_native_id()
    python_threads = {t.native_id for t in threading.enumerate()} - set(keep)
    for tid in thread_ids():
        if tid == me or tid in python_threads or _name(tid) in _SKIP_NAMES:
            continue
        try:
            os.sched_setscheduler(tid, policy, param)
            report["threads"] += 1
        except OSError as err:  # the thread ended meanwhile, or not permitted
            report["notes"].append(f"thread {tid}: {err}")
    return report


def _name(tid: int) -> str:
    try:
        with open(f"/proc/self/task/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return ""
