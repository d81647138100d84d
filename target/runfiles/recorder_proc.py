"""The recorder in its own process, behind :class:`target.runfiles.recorder.Recorder`.

The recorder does a lot of Python work per sample (one JSON message per tick
for the viewable channel, MCAP record building). In the loop's process that
work competes for the GIL with the 1 kHz loop and shows up as wake-up
lateness; in a child process it runs on the other core with its own
interpreter. The parent side only sends commands down a pipe (samples as raw
:data:`SAMPLE_DTYPE` bytes), which also gives back-pressure: a full pipe
blocks the publisher thread, never the loop.

The child closes an open run when the pipe closes, so a target killed with
SIGKILL still leaves a complete (not truncated) file of everything it sent;
if the child dies too, the start-up recovery rewrites what is on disk. The
child ignores SIGINT and SIGTERM: the parent decides when it ends. It never
outlives the parent for long: a watchdog thread sees the parent go (its
parent pid changes) and then stops sending reports nobody reads (a full
report pipe would block the child's exit forever), lets the main loop close
the run with what the command pipe still holds, and ends the child after
``_ORPHAN_GRACE_S`` whatever it is doing (a run left open is recovered at
the next start).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.wire import SAMPLE_DTYPE
from target.runfiles.chunks import DEFAULT_ZSTD_LEVEL

__all__ = ["LOCK_NAME", "RecorderProcess", "lock_run_dir"]

_STATUS_PERIOD_S = 0.05
_PIPE_BYTES = 1 << 20  # Linux's default pipe-max-size
# GIL hand-over in the child: its pipe reader must not wait 5 ms (Python's default)
# behind the writer thread while the target's publisher waits on a full pipe.
_CHILD_SWITCH_INTERVAL_S = 0.0005
# A child whose parent is gone: how often it looks, and how long it may take to close
# the open run before it ends itself [s].
_PARENT_CHECK_S = 0.2
_ORPHAN_GRACE_S = 60.0


class RecorderProcess:
    """A :class:`target.runfiles.recorder.Recorder` running in a spawned child process.

    Parameters
    ----------
    run_dir : Path
        Directory of the run files.
    fsync : bool
        Passed to the recorder (fsync at each flush).
    flush_interval_s : float
        Passed to the recorder (longest span of samples held in memory) [s].
    report_thread : bool
        Read the child's reports (status, closed runs) on a thread of their own, as
        they come (the virtual clock: a run closed is told within a millisecond).
        False (real time): they are read by whoever asks for :meth:`status` or
        :meth:`behind` (the publisher, in its quiet window after a tick), so no
        thread of this process takes the GIL at a moment of the child's choosing.
    zstd_level : int
        Passed to the recorder (the zstd level of the file's chunks).
    """

    def __init__(
        self,
        run_dir: Path,
        *,
        fsync: bool = True,
        flush_interval_s: float = 1.0,
        report_thread: bool = False,
        zstd_level: int = DEFAULT_ZSTD_LEVEL,
    ):
        ctx = multiprocessing.get_context("spawn")  # never fork a process with Zenoh in it
        cmd_r, self._cmd = ctx.Pipe(duplex=False)
        _grow_pipe(self._cmd.fileno())
        self._status_q = ctx.Queue()
        # Commands the child is done with, in shared memory (no lock: one writer each):
        # [0] by its reader thread (not queued: dropped or refused), [1] by its writer
        # thread (handled). What back-pressure reads (:meth:`behind`), without waiting
        # for a report.
        self._done = ctx.RawArray("Q", 2)
        self._proc = ctx.Process(
            target=_child_main,
            args=(
                cmd_r,
                self._status_q,
                str(run_dir),
                bool(fsync),
                float(flush_interval_s),
                os.getpid(),
                int(zstd_level),
                self._done,
            ),
            name="lsctl-recorder",
            daemon=False,
        )
        self._proc.start()
        cmd_r.close()
        self.run_dir = Path(run_dir)
        self._lock = threading.Lock()
        self._sent = 0
        self._on_run_end: Callable[[], None] | None = None
        self._closed = False
        self._status: dict[str, Any] = {
            "ok": True,
            "error": None,
            "run_dir": str(self.run_dir),
            "writing": False,
            "run_id": None,
            "queue_depth": 0,
            "processed": 0,
        }
        self._reports: threading.Thread | None = None
        if report_thread:
            self._reports = threading.Thread(
                target=self._read_reports, name="lsctl-recorder-reports", daemon=True
            )
            self._reports.start()

    def _send(self, item: tuple, raw: Any = None) -> None:
        """Send one command (and ``raw``, a buffer sent as it is, after it)."""
        with self._lock:
            if self._closed:
                return
            try:
                self._cmd.send(item)
                if raw is not None:
                    self._cmd.send_bytes(raw)
                self._sent += 1
            except (OSError, ValueError) as err:
                self._status.update(ok=False, error=f"recorder process gone: {err}")

    def start_run(self, run_id: str, metadata: dict[str, Any], **kwargs: Any) -> None:
        """Begin a run (see ``Recorder.start_run``)."""
        self._send(("start", run_id, dict(metadata), kwargs))

    def write(self, samples: np.ndarray) -> None:
        """Send a batch of samples (:data:`SAMPLE_DTYPE`).

        A ``("samples",)`` command, then the records' bytes as they are in memory
        (``send_bytes``: not pickled, not copied first; a 1000-sample batch is 92 kB).
        """
        if not len(samples):
            return
        self._send(("samples",), np.ascontiguousarray(samples, dtype=SAMPLE_DTYPE).view(np.uint8))

    def event(self, event: dict) -> None:
        """Send one ``/events`` message."""
        self._send(("event", dict(event)))

    def finish_run(self, *, complete: bool = True, reason: str = "") -> None:
        """Close the run (see ``Recorder.finish_run``)."""
        self._send(("finish", bool(complete), str(reason)))

    def set_on_run_end(self, callback: Callable[[], None] | None) -> None:
        """Call ``callback()`` each time the child reports a run closed and listed (from
        the report thread, or from the thread that read the report: see ``report_thread``)."""
        self._on_run_end = callback

    def _take(self, report: dict) -> None:
        """Keep a report of the child; tell of a run closed since the last one."""
        st = self._status
        before = _runs_ended(st)
        st.update(report)
        callback = self._on_run_end
        if callback is not None and _runs_ended(st) > before:
            with contextlib.suppress(Exception):  # a failing hook must not stop reports
                callback()

    def _read_reports(self) -> None:
        """The report thread: take each report as it comes."""
        while True:
            try:
                report = self._status_q.get(timeout=0.2)
            except queue.Empty:
                if self._closed and not self._proc.is_alive():
                    return
                continue
            except (OSError, ValueError, EOFError):
                return
            self._take(report)

    def poll(self) -> None:
        """Take the child's reports that came since the last call (without a report
        thread; the publisher calls this every ``telemetry_period_s``)."""
        self._take_waiting()

    def _take_waiting(self) -> None:
        """Without a report thread: take the reports that came since the last call."""
        if self._reports is not None:
            return
        with contextlib.suppress(queue.Empty, OSError, ValueError):
            while True:
                self._take(self._status_q.get_nowait())

    def behind(self, limit: int) -> bool:
        """True while more than ``limit`` commands wait to be written (sent to the child
        and not yet handled by its writer: in the pipe or in the child recorder's queue).

        Read from the counters the child keeps in shared memory, as they are now: a
        report (every 50 ms) counted commands handed over, not written, and waiting for
        the next one held the virtual clock's publisher back while the child idled.
        """
        done = self._done
        return self._sent - int(done[0]) - int(done[1]) > limit

    def _backlog_bound(self) -> int:
        known = self._status
        return self._sent - int(known.get("processed", 0)) + int(known.get("child_queue_depth", 0))

    def status(self) -> dict:
        """The child recorder's last reported status; ``queue_depth`` counts commands
        sent but not yet handled by the child, plus the child recorder's own queue."""
        self._take_waiting()
        out = dict(self._status)
        in_flight = self._sent - int(out.get("processed", 0))
        out["queue_depth"] = int(out.get("child_queue_depth", 0)) + max(0, in_flight)
        if not self._proc.is_alive() and not self._closed:
            out.update(ok=False, error=f"recorder process exited ({self._proc.exitcode})")
        out["pid"] = self._proc.pid
        return out

    def failed_runs(self) -> dict[str, str]:
        """``{run_id: reason}`` of the runs whose writing failed (as the child reported)."""
        return dict(self.status().get("failed_runs") or {})

    def close(self, timeout_s: float = 30.0) -> None:
        """Let the child write out everything, close an open run, exit. Idempotent."""
        with self._lock:
            if self._closed:
                return
            with contextlib.suppress(OSError, ValueError):
                self._cmd.send(("close",))
            self._closed = True
            self._cmd.close()
        # Reports are read while waiting: the child's exit waits for its last ones to
        # be written into the report pipe, which a full pipe would hold up.
        deadline = time.monotonic() + timeout_s
        while self._proc.is_alive() and time.monotonic() < deadline:
            self._take_waiting()
            self._proc.join(0.05)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        if self._reports is not None:
            self._reports.join(5)  # the child's last report read
        else:
            self.status()

    def __enter__(self) -> RecorderProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _runs_ended(status: dict) -> int:
    return int(status.get("runs_completed", 0)) + int(status.get("runs_failed", 0))


def _grow_pipe(fd: int, size_bytes: int = _PIPE_BYTES) -> None:
    """Make the command pipe hold ``size_bytes`` (Linux ``F_SETPIPE_SZ``; best effort).

    The default 64 KiB is less than one virtual-clock batch (1000 samples, 92 kB):
    the sender would block whenever the child is not reading at that instant.
    """
    import fcntl

    with contextlib.suppress(OSError, AttributeError):
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size_bytes)


#: Held (flock) by the process writing a run directory; a target starting on the
#: same directory waits for it before recovering runs (a recorder child of a
#: killed target may still be closing its last run).
LOCK_NAME = ".recorder.lock"


def lock_run_dir(run_dir: Path, timeout_s: float = 30.0):
    """Take the run directory's writer lock; returns the open lock file (close = release).

    Raises
    ------
    LsctlTimeoutError
        Another process held it for ``timeout_s`` [s].
    """
    import fcntl

    from common.errors import LsctlTimeoutError

    Path(run_dir).mkdir(parents=True, exist_ok=True)
    f = open(Path(run_dir) / LOCK_NAME, "a+b")  # noqa: SIM115 - returned to the caller
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            return f
        except BlockingIOError:
            if time.monotonic() > deadline:
                f.close()
                raise LsctlTimeoutError(
                    f"run directory {run_dir} is still being written by another process "
                    f"after {timeout_s} s",
                    field="data_dir",
                ) from None
            time.sleep(0.02)


def _watch_parent(parent_pid: int, gone: threading.Event, status_q: Any) -> None:
    """The child's watchdog thread: once the parent is gone (this process's parent pid is
    no longer ``parent_pid``), reports stop (:data:`gone`), the report queue no longer
    holds up the exit, and after ``_ORPHAN_GRACE_S`` the process ends."""
    while os.getppid() == parent_pid:
        time.sleep(_PARENT_CHECK_S)
    gone.set()
    with contextlib.suppress(Exception):
        status_q.cancel_join_thread()  # its pipe may be full: nobody reads it any more
    time.sleep(_ORPHAN_GRACE_S)
    os._exit(70)  # still closing the run: the next start recovers it


def _child_main(
    cmd_r,
    status_q,
    run_dir: str,
    fsync: bool,
    flush_interval_s: float,
    parent_pid: int = 0,
    zstd_level: int = DEFAULT_ZSTD_LEVEL,
    done: Any = None,
) -> None:
    """The child: forward every command to a Recorder; report status ~20 times a second.

    Before it reads the first command it writes a run into memory
    (:func:`target.runfiles.recorder.warm_up`): the target's first move does not wait
    for the imports and first calls of a run's start."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    sys.setswitchinterval(_CHILD_SWITCH_INTERVAL_S)
    gone = threading.Event()
    threading.Thread(
        target=_watch_parent,
        args=(parent_pid or os.getppid(), gone, status_q),
        name="lsctl-recorder-parent",
        daemon=True,
    ).start()
    from target.runfiles.recorder import Recorder, warm_up

    lock = lock_run_dir(Path(run_dir))  # released when this process exits
    with contextlib.suppress(Exception):  # a failure here shows at the first run instead
        warm_up(zstd_level)

    processed = 0
    last_report = 0.0

    def report() -> None:
        if gone.is_set():
            return  # nobody reads them
        st = rec.status()
        st["child_queue_depth"] = st.pop("queue_depth", 0)
        st["processed"] = processed
        st["failed_runs"] = rec.failed_runs()
        status_q.put(st)

    def handled() -> None:  # the writer thread: one more command done with
        if done is not None:
            done[1] += 1

    # A closed run is reported from the writer thread at once, not at the next period.
    rec = Recorder(
        Path(run_dir),
        fsync=fsync,
        flush_interval_s=flush_interval_s,
        share_gil=False,
        on_run_end=report,
        on_handled=handled,
        zstd_level=zstd_level,
    )
    try:
        while True:
            if not cmd_r.poll(_STATUS_PERIOD_S):
                if gone.is_set():
                    break  # the parent is gone and nothing is left to read
                report()
                last_report = time.monotonic()
                continue
            try:
                item = cmd_r.recv()
            except (EOFError, OSError):
                gone.set()  # no "close" first: the target died (nobody reads reports)
                break  # close the open run with what it sent
            kind = item[0]
            if kind == "close":
                break
            # Counted before it is handed over: from here the recorder's queue_depth
            # (or, for a finish, its writing flag) covers it, so a report from the
            # writer thread never shows it in neither place.
            processed += 1
            queued = rec.queued
            try:
                if kind == "samples":  # a buffer of its own: handed over, not copied
                    raw = cmd_r.recv_bytes()
                    rec.write(np.frombuffer(raw, dtype=SAMPLE_DTYPE), copy=False)
                elif kind == "event":
                    rec.event(item[1])
                elif kind == "start":
                    rec.start_run(item[1], item[2], **item[3])
                elif kind == "finish":
                    rec.finish_run(complete=item[1], reason=item[2])
            except Exception as err:  # report, keep serving
                status_q.put({"ok": False, "error": f"{type(err).__name__}: {err}"})
            if rec.queued == queued and done is not None:  # dropped or refused: done with
                done[0] += 1
            now = time.monotonic()
            if kind in ("start", "finish") or now - last_report >= _STATUS_PERIOD_S:
                report()
                last_report = now
    finally:
        rec.close()
        with contextlib.suppress(Exception):
            report()
            if gone.is_set():
                status_q.cancel_join_thread()
            status_q.close()
            status_q.join_thread()
        lock.close()
