"""The run recorder: one MCAP file per run, written by one background thread.

Every public call only validates its arguments and enqueues; the writer thread
owns the file. The format is :mod:`common.runformat`. Each chunk is closed and
written once it holds ``0.8 * flush_interval_s`` of samples (or, when samples
stop arriving, after ``flush_interval_s`` of wall time), so a process killed with
SIGKILL loses at most the last ``flush_interval_s`` of samples: the ``.part`` file
it leaves is turned into a valid run by :mod:`target.runfiles.recover`. A flush is also
fsynced unless the last fsync is less than ``0.5 * flush_interval_s`` of wall time
old (in real time: every flush; with a virtual clock: about twice a second).

The ``/batch`` messages of an interval go in one chunk and its ``/samples``
messages in the next, so a loader of ``/batch`` never decompresses the viewable
channel. ``/samples`` is protobuf (:mod:`common.sample_pb`): one message per
sample, yet built a batch at a time as one numpy array, records and all.

A run is written to ``<run_id>.mcap.part``; only once it is closed is it renamed
to ``<run_id>.mcap`` and its SHA-256 (hashed while writing) stored in the sidecar
index entry ``<run_id>.json``. An I/O failure (disk full, unwritable directory)
never raises into the caller: it is reported by :meth:`Recorder.status`, the run
is dropped as incomplete and later calls are still accepted.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import queue
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import Writer

from common import runformat as rf
from common import sample_pb
from common.errors import ValidationError
from common.strict_json import strict_json
from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS, encode_batch, validate_run_id
from target.runfiles import chunks

__all__ = ["VIRTUAL_CLOCK_ZSTD_LEVEL", "Recorder", "warm_up", "write_index_entry"]

#: zstd level of run files recorded on the virtual clock (real time: the package's 3).
#: On the seed move's chunks (medians, CPU time of the recorder's writer per sample):
#: level 3 2.2-3.5 us, 1 1.6-1.8 us, -1 1.35-1.45 us, at 2.08, 1.85 and 1.77 times
#: smaller than raw.
VIRTUAL_CLOCK_ZSTD_LEVEL = -1

_FLUSH_FILL = 0.8  # close a chunk at this fraction of flush_interval_s: margin for queueing
# fsync a flush unless the last fsync is younger than this fraction of flush_interval_s of
# wall time: in real time every flush (they are 0.8 s apart); with a virtual clock, whose
# flushes come every few ms, about twice a second (each is written to the OS at once all
# the same: a crash of the process loses nothing flushed, a power cut < 1 s of wall time).
_SYNC_GAP = 0.5
_SLICE = 100  # samples encoded per slice (~15 us); the GIL is offered between slices
_SLICE_ALONE = 1000  # the same in a process of its own: no GIL to offer
# Log times are computed per slice of this many samples (a non-finite t_s at a slice's
# start takes the last good time): kept from the per-message writer, for identical files.
_TIME_SLICE = 50


class _HashingFile:
    """Write-through file wrapper that hashes every byte written (SHA-256)."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "xb")  # noqa: SIM115 - closed by _Run.close
        self.sha256 = hashlib.sha256()
        self.size_bytes = 0

    def write(self, data: bytes) -> int:
        self._file.write(data)
        self.sha256.update(data)
        self.size_bytes += len(data)
        return len(data)

    def tell(self) -> int:
        return self.size_bytes

    def flush(self) -> None:
        self._file.flush()

    def sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


@dataclass
class _Run:
    """State of the run being written (owned by the writer thread)."""

    run_id: str
    metadata: dict[str, str]
    part_path: Path
    final_path: Path
    created_s: float
    origin_ns: int | None
    file: _HashingFile | None = None
    writer: Writer | None = None
    channels: dict[str, int] = field(default_factory=dict)
    pending: list[np.ndarray] = field(default_factory=list)
    pending_t0_s: float = 0.0
    last_t_s: float = 0.0
    last_flush_wall_s: float = 0.0
    last_sync_wall_s: float = -math.inf
    samples: int = 0
    batch_seq: int = 0
    sample_seq: int = 0
    event_seq: int = 0

    def log_time_ns(self, t_s: float) -> int:
        if not np.isfinite(t_s):
            t_s = self.last_t_s
        if self.origin_ns is None:  # first timed record: anchor t_s to the wall clock
            self.origin_ns = max(0, time.time_ns() - round(t_s * 1e9))
        return max(0, self.origin_ns + round(t_s * 1e9))


class Recorder:
    """Record runs to MCAP files in ``run_dir`` from one background writer thread.

    Parameters
    ----------
    run_dir : Path
        Directory of the run files (created if missing).
    flush_interval_s : float
        Longest span of samples [s] held in memory before it is written and fsynced;
        what a crash can lose at most.
    max_queue : int
        Sample batches that may wait for the writer; beyond that, batches are
        dropped (counted in ``status()["dropped_samples"]``), never blocking the caller.
    fsync : bool
        fsync the file after each flush, and the closed file, its directory and its
        index entry when a run ends (survives a power cut, not only a crash); False:
        none of these (the virtual clock's default: a simulation).
    share_gil : bool
        True in the real-time loop's process: ``/samples`` is encoded in small
        slices with the GIL offered between them. False in a process of its own
        (:mod:`target.runfiles.recorder_proc`), where that only costs time.
    on_run_end : callable, optional
        Called on the writer thread once a :meth:`finish_run` has been handled (the
        run closed, or its closing failed), when :meth:`status` already shows it:
        :mod:`target.runfiles.recorder_proc` reports it at once.
    on_handled : callable, optional
        Called on the writer thread after each command it took from its queue (a
        batch, an event, a run's start or end) has been handled:
        :mod:`target.runfiles.recorder_proc` counts them for the target's back-pressure.
    zstd_level : int
        zstd level of the file's chunks (:class:`target.runfiles.chunks.LevelWriter`):
        3, the ``mcap`` package's, by default; the virtual clock's target uses
        :data:`VIRTUAL_CLOCK_ZSTD_LEVEL`, where compression is most of the recorder's
        CPU time.
    """

    def __init__(
        self,
        run_dir: Path,
        *,
        flush_interval_s: float = 1.0,
        max_queue: int = 4096,
        fsync: bool = True,
        share_gil: bool = True,
        on_run_end: Callable[[], None] | None = None,
        on_handled: Callable[[], None] | None = None,
        zstd_level: int = chunks.DEFAULT_ZSTD_LEVEL,
        _per_message: bool = False,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValidationError(
                f"flush_interval_s = {flush_interval_s} must be > 0", field="flush_interval_s"
            )
        self.run_dir = Path(run_dir)
        self.flush_interval_s = float(flush_interval_s)
        self._max_queue = int(max_queue)
        self._fsync = bool(fsync)
        # In the loop's process: encode in small slices and offer the GIL between them.
        # In a process of its own (target.runfiles.recorder_proc): nobody to offer it to.
        self._share_gil = bool(share_gil)
        # The straightforward /samples path (the protobuf runtime's SerializeToString and
        # one Writer.add_message per sample): the baseline of benchmarks and tests.
        self._per_message = bool(_per_message)
        self._on_run_end = on_run_end
        self._on_handled = on_handled
        #: Commands put on the writer's queue so far (the caller's thread counts them).
        self.queued = 0
        self._zstd_level = int(zstd_level)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._close_lock = threading.Lock()
        # Status, written by the writer thread only.
        self._error: str | None = None
        self._run_id: str | None = None
        self._dropped_samples = 0
        self._samples_written = 0
        self._runs_completed = 0
        self._runs_failed = 0
        # Why recent runs failed, kept in memory: a full disk cannot take their index entry.
        self._failed: dict[str, str] = {}
        self._thread = threading.Thread(target=self._main, name="lsctl-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ caller side

    def start_run(
        self, run_id: str, metadata: dict[str, Any], *, time_origin_ns: int | None = None
    ) -> None:
        """Begin a run; a run still open is first closed as incomplete.

        Parameters
        ----------
        run_id : str
            Safe file name (:func:`common.wire.validate_run_id`).
        metadata : dict
            ``lsctl.run`` metadata (:data:`common.runformat.RUN_METADATA_KEYS`); values
            are strings (numbers and booleans are converted, None becomes "").
        time_origin_ns : int, optional
            Unix time [ns] of sample time ``t_s = 0``; MCAP log times are
            ``time_origin_ns + t_s * 1e9``. Default: anchored to the wall clock at
            the first sample (pass it for bit-identical files from identical input).

        Raises
        ------
        ValidationError
            An unsafe run id or a metadata value that is not a scalar.
        """
        validate_run_id(run_id)
        meta = _as_metadata(metadata)
        meta["run_id"] = run_id
        meta.setdefault("format_version", str(rf.FORMAT_VERSION))
        self._put(("start", run_id, meta, time_origin_ns))

    def write(self, samples: np.ndarray, *, copy: bool = True) -> None:
        """Enqueue a batch of samples (:data:`common.wire.SAMPLE_DTYPE`, copied).

        Never blocks: when the writer is ``max_queue`` batches behind, the batch is dropped.
        ``copy=False``: the caller hands the array over and never changes it again (the
        recorder's process, whose batches come out of its pipe).
        """
        if not isinstance(samples, np.ndarray) or samples.dtype != SAMPLE_DTYPE:
            raise ValidationError(
                f"samples must be an array of SAMPLE_DTYPE, got "
                f"{getattr(samples, 'dtype', type(samples).__name__)}",
                field="samples",
            )
        if len(samples) == 0:
            return
        if self._closed or self._queue.qsize() >= self._max_queue:
            self._dropped_samples += len(samples)
            return
        self._queue.put(("samples", np.array(samples, copy=copy).reshape(-1)))
        self.queued += 1

    def event(self, event: dict) -> None:
        """Enqueue one ``/events`` message: ``{"t_s": float, "type": str, ...}``.

        Raises
        ------
        ValidationError
            ``type`` is not a string or ``t_s`` not a finite number.
        """
        if not isinstance(event, dict) or not isinstance(event.get("type"), str):
            raise ValidationError("event must be a dict with a string 'type'", field="type")
        t_s = event.get("t_s")
        if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not np.isfinite(t_s):
            raise ValidationError(f"event t_s = {t_s!r} must be a finite number", field="t_s")
        # Values are never refused: NaN/Inf become null, unknown objects their str().
        data = json.dumps(
            strict_json(event), separators=(",", ":"), allow_nan=False, default=str
        ).encode()
        self._put(("event", float(t_s), data))

    def finish_run(self, *, complete: bool = True, reason: str = "") -> None:
        """Close the run: rename it to ``<run_id>.mcap`` and write its index entry.

        ``complete=False`` (with a ``reason``) marks a recording that ended early
        (a fault, an abort); the file is still closed and listed with its SHA-256.
        """
        self._put(("finish", bool(complete), str(reason)))

    def set_on_run_end(self, callback: Callable[[], None] | None) -> None:
        """Call ``callback()`` (from the writer thread) each time a run is closed and listed;
        replaces the ``on_run_end`` given at construction."""
        self._on_run_end = callback

    def poll(self) -> None:
        """Nothing to take in: the writer thread calls ``on_run_end`` itself (the same
        call as ``RecorderProcess.poll``)."""

    def behind(self, limit: int) -> bool:
        """True while more than ``limit`` commands (sample batches, events) wait to be written."""
        return self._queue.qsize() > limit

    def status(self) -> dict:
        """``{"ok", "error", "run_dir", "writing", "run_id", "queue_depth", "free_bytes",
        "dropped_samples", "samples_written", "runs_completed", "runs_failed"}``."""
        try:
            free_bytes: int | None = shutil.disk_usage(self.run_dir).free
        except OSError:
            free_bytes = None
        return {
            "ok": self._error is None,
            "error": self._error,
            "run_dir": str(self.run_dir),
            "writing": self._run_id is not None,
            "run_id": self._run_id,
            "queue_depth": self._queue.qsize(),
            "free_bytes": free_bytes,
            "dropped_samples": self._dropped_samples,
            "samples_written": self._samples_written,
            "runs_completed": self._runs_completed,
            "runs_failed": self._runs_failed,
        }

    def failed_runs(self) -> dict[str, str]:
        """``{run_id: reason}`` of the (last 100) runs whose writing failed."""
        return dict(self._failed)

    def close(self, timeout_s: float = 30.0) -> None:
        """Write out everything queued, close an open run as incomplete, join. Idempotent."""
        with self._close_lock:
            if not self._closed:
                self._closed = True
                self._queue.put(("close",))
        self._thread.join(timeout_s)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _put(self, item: tuple) -> None:
        if not self._closed:
            self._queue.put(item)
            self.queued += 1

    # ------------------------------------------------------------------ writer thread

    def _main(self) -> None:
        run: _Run | None = None
        while True:
            try:
                item = self._queue.get(timeout=self._idle_timeout_s(run))
            except queue.Empty:
                run = self._guard(run, self._flush_if_idle, run)
                continue
            kind = item[0]
            if kind == "samples":
                run = self._guard(run, self._on_samples, run, item[1])
            elif kind == "event":
                run = self._guard(run, self._on_event, run, item[1], item[2])
            elif kind == "start":
                if run is not None:
                    self._guard(run, self._finish, run, False, f"superseded by run {item[1]}")
                run = self._start(*item[1:])
            elif kind == "finish":
                if run is not None:
                    self._guard(run, self._finish, run, item[1], item[2])
                    self._run_id = None
                    self._run_ended()
                run = None
            elif kind == "close":
                if run is not None:
                    self._guard(run, self._finish, run, False, "recorder closed")
                self._run_id = None
                return
            self._run_id = run.run_id if run is not None else None
            if self._on_handled is not None:
                with contextlib.suppress(Exception):  # a failing hook must not stop the writer
                    self._on_handled()

    def _run_ended(self) -> None:
        if self._on_run_end is not None:
            with contextlib.suppress(Exception):  # a failing hook must not stop the writer
                self._on_run_end()

    def _idle_timeout_s(self, run: _Run | None) -> float | None:
        if run is None or not run.pending:
            return None if run is None else self.flush_interval_s
        waited_s = time.monotonic() - run.last_flush_wall_s
        return max(0.0, self.flush_interval_s - waited_s)

    def _guard(self, run: _Run | None, fn, *args) -> _Run | None:
        """Run one writer step; an error drops the run as incomplete, never the thread."""
        if run is None:
            return None
        try:
            fn(*args)
            return run
        except Exception as err:  # the writer thread must survive anything
            self._fail(run, err)
            return None

    def _start(self, run_id: str, metadata: dict[str, str], origin_ns: int | None) -> _Run | None:
        run = _Run(
            run_id=run_id,
            metadata=metadata,
            part_path=self.run_dir / f"{run_id}{rf.PART_SUFFIX}",
            final_path=self.run_dir / f"{run_id}{rf.RUN_SUFFIX}",
            created_s=time.time(),
            origin_ns=origin_ns,
            last_flush_wall_s=time.monotonic(),
        )
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            if run.final_path.exists():
                raise FileExistsError(f"run {run_id} already exists: {run.final_path}")
            run.file = _HashingFile(run.part_path)
            run.writer = _open_writer(run, self._zstd_level)
            run.file.flush()
        except Exception as err:
            self._fail(run, err)
            return None
        self._error = None
        return run

    def _on_samples(self, run: _Run, samples: np.ndarray) -> None:
        assert run.writer is not None
        t0_s = float(samples["t_s"][0])
        log_ns = run.log_time_ns(t0_s)
        run.writer.add_message(
            run.channels[rf.TOPIC_BATCH],
            log_time=log_ns,
            data=encode_batch(samples),
            publish_time=log_ns,
            sequence=run.batch_seq,
        )
        run.batch_seq += 1
        if not run.pending:
            run.pending_t0_s = t0_s
        run.pending.append(samples)
        run.samples += len(samples)
        run.last_t_s = float(samples["t_s"][-1])
        if run.last_t_s - run.pending_t0_s >= _FLUSH_FILL * self.flush_interval_s:
            self._flush(run)

    def _on_event(self, run: _Run, t_s: float, data: bytes) -> None:
        assert run.writer is not None
        log_ns = run.log_time_ns(t_s)
        run.writer.add_message(
            run.channels[rf.TOPIC_EVENTS],
            log_time=log_ns,
            data=data,
            publish_time=log_ns,
            sequence=run.event_seq,
        )
        run.event_seq += 1

    def _flush_if_idle(self, run: _Run) -> None:
        if run.pending and time.monotonic() - run.last_flush_wall_s >= self.flush_interval_s:
            self._flush(run)

    def _flush(self, run: _Run) -> None:
        """Write the interval's /batch chunk, then its /samples chunk, then fsync."""
        assert run.writer is not None and run.file is not None
        run.writer.flush()  # the /batch (and /events) chunk
        if self._per_message:
            add, encode = chunks.add_messages_each, _samples_protobuf_each
        else:
            add, encode = chunks.add_messages, sample_pb.encode_payloads
        samples_id = run.channels[rf.TOPIC_SAMPLES]
        step = _SLICE if self._share_gil else _SLICE_ALONE
        pending = np.concatenate(run.pending)  # slices of `step`, not of the batches' size
        for start in range(0, len(pending), step):
            part = pending[start : start + step]
            times_ns = _log_times_ns(run, part["t_s"])
            add(run.writer, samples_id, run.sample_seq, times_ns, encode(part))
            run.sample_seq += len(part)
            if self._share_gil:
                time.sleep(0)  # offer the GIL to the real-time loop between slices
        run.writer.flush()  # the /samples chunk
        now = time.monotonic()
        if self._fsync and now - run.last_sync_wall_s >= _SYNC_GAP * self.flush_interval_s:
            run.file.sync()
            run.last_sync_wall_s = now
        self._samples_written += len(pending)
        run.pending.clear()
        run.last_flush_wall_s = time.monotonic()

    def _finish(self, run: _Run, complete: bool, reason: str) -> None:
        assert run.writer is not None and run.file is not None
        if run.pending:
            self._flush(run)
        run.writer.add_metadata(
            rf.RUN_END_METADATA_NAME,
            {"complete": "true" if complete else "false", "reason": reason},
        )
        run.writer.finish()
        if self._fsync:
            run.file.sync()
        run.file.close()
        os.replace(run.part_path, run.final_path)
        if self._fsync:
            _fsync_dir(self.run_dir)
        entry = {
            "run_id": run.run_id,
            "size_bytes": run.file.size_bytes,
            "sha256": run.file.sha256.hexdigest(),
            "complete": True,
            "recovered": False,
            "truncated": not complete,
            "reason": reason,
            "samples": run.samples,
            "move_id": run.metadata.get("move_id", ""),
            "tag": run.metadata.get("tag", ""),
            "stage_id": run.metadata.get("stage_id", ""),
            "created_s": run.created_s,
        }
        write_index_entry(self.run_dir, entry, fsync=self._fsync)
        self._runs_completed += 1

    def _fail(self, run: _Run, err: BaseException) -> None:
        """Drop the run as incomplete: close what can be closed, keep the ``.part``."""
        text = f"run {run.run_id}: {type(err).__name__}: {err}"
        self._error = text
        self._runs_failed += 1
        self._failed[run.run_id] = text
        while len(self._failed) > 100:
            self._failed.pop(next(iter(self._failed)))
        if run.file is not None:
            with contextlib.suppress(Exception):
                run.file.close()
        if run.final_path.exists():  # never overwrite the entry of a finished run
            return
        with contextlib.suppress(Exception):
            entry = {
                "run_id": run.run_id,
                "size_bytes": run.file.size_bytes if run.file else 0,
                "sha256": None,
                "complete": False,
                "recovered": False,
                "truncated": True,
                "reason": text,
                "samples": run.samples,
                "move_id": run.metadata.get("move_id", ""),
                "tag": run.metadata.get("tag", ""),
                "stage_id": run.metadata.get("stage_id", ""),
                "created_s": run.created_s,
            }
            write_index_entry(self.run_dir, entry, fsync=self._fsync)


def warm_up(zstd_level: int = chunks.DEFAULT_ZSTD_LEVEL) -> None:
    """Do once what a process's first run would otherwise do when it starts.

    A run into memory, never to disk: the ``lsctl.Sample`` schema (the protobuf
    descriptor modules' import, 0.3-0.9 s of CPU on the loaded 2-core VM), the MCAP
    writer, zstd at ``zstd_level`` and the bulk encoders. The recorder's process calls
    it at its start, so the first move of a target does not wait for that.
    """
    import io

    samples = np.zeros(2, SAMPLE_DTYPE)
    writer = chunks.LevelWriter(io.BytesIO(), zstd_level=zstd_level, enable_data_crcs=True)
    writer.start(profile=rf.PROFILE, library="lsctl")
    schema_id = writer.register_schema(
        rf.SAMPLE_SCHEMA_NAME, rf.PROTOBUF_ENCODING, sample_pb.descriptor_set()
    )
    channel_id = writer.register_channel(rf.TOPIC_SAMPLES, rf.PROTOBUF_ENCODING, schema_id)
    writer.add_message(channel_id, log_time=0, data=encode_batch(samples), publish_time=0)
    times = np.arange(len(samples), dtype=np.int64)
    chunks.add_messages(writer, channel_id, 1, times, sample_pb.encode_payloads(samples))
    writer.finish()


def write_index_entry(run_dir: Path, entry: dict, *, fsync: bool = True) -> Path:
    """Atomically write the sidecar index entry ``<run_id>.json`` of a run.

    Parameters
    ----------
    run_dir : Path
        Directory of the run files.
    entry : dict
        At least ``run_id``; as listed by :meth:`target.runfiles.store.RunIndex.list`.
    fsync : bool
        Sync the entry to disk before it replaces the old one (survives a power
        cut; atomic against a crash of the process either way).

    Returns
    -------
    Path
        The entry's path.
    """
    run_id = validate_run_id(entry["run_id"])
    path = Path(run_dir) / f"{run_id}{rf.INDEX_SUFFIX}"
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(entry, f, indent=1, sort_keys=True)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def _open_writer(run: _Run, zstd_level: int = chunks.DEFAULT_ZSTD_LEVEL) -> Writer:
    assert run.file is not None
    # enable_data_crcs: the Data End record carries the CRC-32 of the whole data
    # section (mcap leaves it 0 by default), so a reader can check the file as a whole.
    writer = chunks.LevelWriter(
        run.file,
        zstd_level=zstd_level,
        chunk_size=4 * 1024 * 1024,
        enable_data_crcs=True,
    )
    writer.start(profile=rf.PROFILE, library="lsctl")
    writer.add_metadata(rf.RUN_METADATA_NAME, run.metadata)
    # topic: schema name, schema encoding, schema data, message encoding
    schemas = {
        rf.TOPIC_SAMPLES: (
            rf.SAMPLE_SCHEMA_NAME,
            rf.PROTOBUF_ENCODING,
            sample_pb.descriptor_set(),
            rf.PROTOBUF_ENCODING,
        ),
        rf.TOPIC_BATCH: (
            rf.BATCH_SCHEMA_NAME,
            rf.BATCH_SCHEMA_ENCODING,
            rf.schema_bytes(rf.BATCH_SCHEMA),
            rf.BATCH_MESSAGE_ENCODING,
        ),
        rf.TOPIC_EVENTS: (
            rf.EVENT_SCHEMA_NAME,
            rf.JSON_SCHEMA_ENCODING,
            rf.schema_bytes(rf.EVENT_SCHEMA),
            rf.JSON_ENCODING,
        ),
        rf.TOPIC_RUN: (
            rf.RUN_INFO_SCHEMA_NAME,
            rf.JSON_SCHEMA_ENCODING,
            rf.schema_bytes(rf.RUN_INFO_SCHEMA),
            rf.JSON_ENCODING,
        ),
    }
    for topic, (name, encoding, data, message_encoding) in schemas.items():
        schema_id = writer.register_schema(name, encoding, data)
        run.channels[topic] = writer.register_channel(topic, message_encoding, schema_id)
    info = {**run.metadata, "sample_fields": list(SAMPLE_FIELDS)}
    log_ns = run.origin_ns if run.origin_ns is not None else time.time_ns()
    writer.add_message(
        run.channels[rf.TOPIC_RUN],
        log_time=log_ns,
        data=json.dumps(info, separators=(",", ":")).encode(),
        publish_time=log_ns,
    )
    # The schemas, channels and /run go out at once, so a crash keeps them.
    writer.flush()
    return writer


def _as_metadata(metadata: dict[str, Any]) -> dict[str, str]:
    if not isinstance(metadata, dict):
        raise ValidationError("metadata must be a dict of strings", field="metadata")
    out: dict[str, str] = {}
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise ValidationError(f"metadata key {key!r} must be a string", field="metadata")
        if value is None:
            out[key] = ""
        elif isinstance(value, bool):
            out[key] = "true" if value else "false"
        elif isinstance(value, str | int | float):
            out[key] = str(value)
        else:
            raise ValidationError(
                f"metadata[{key!r}] is a {type(value).__name__}; give a string (YAML/JSON text)",
                field=f"metadata.{key}",
            )
    return out


def _log_times_ns(run: _Run, t_s: np.ndarray) -> np.ndarray:
    """Log times [ns] (int64) of samples at ``t_s``, in slices of :data:`_TIME_SLICE`.

    Each slice's samples are timed from their own ``t_s``; a non-finite ``t_s`` takes
    its slice's first (or 0 if that one is not finite either), and a slice's first
    sample, if not finite, the run's last good time (:meth:`_Run.log_time_ns`). All
    slices at once, with numpy: the same values as slice by slice (tested).
    """
    n = len(t_s)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    run.log_time_ns(float(t_s[0]))  # anchors the origin if needed
    assert run.origin_ns is not None
    t = np.asarray(t_s, dtype=np.float64)
    heads = t[::_TIME_SLICE]
    good_heads = np.isfinite(heads)
    fill = np.repeat(np.where(good_heads, heads, 0.0), _TIME_SLICE)[:n]
    t = np.where(np.isfinite(t), t, fill)
    times = np.round(t * 1e9).astype(np.int64) + run.origin_ns
    if not good_heads.all():
        times[::_TIME_SLICE][~good_heads] = run.log_time_ns(math.nan)
    return np.maximum(times, 0)


def _samples_protobuf_each(samples: np.ndarray) -> list[bytes]:
    """``/samples`` payloads by the protobuf runtime, one message at a time (the baseline
    path; the same bytes as :func:`common.sample_pb.encode_payloads`)."""
    cls = sample_pb.message_class()
    out = []
    for row in samples.tolist():
        msg = cls()
        for name, value in zip(SAMPLE_FIELDS, row, strict=True):
            setattr(msg, name, value)
        out.append(msg.SerializeToString())
    return out


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
