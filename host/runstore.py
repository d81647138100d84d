"""The host's run store: finished runs pulled from targets, verified, listed, served.

Layout under ``root``::

    runs/<run_id>.mcap          the run file, byte for byte the target's
    runs/<run_id>.json          what the host knows of it: target listing, stage,
                                sha256, pull time, move metrics once computed
    reports/<run_id>/report.html, report.json, *.png
                                the pipeline's report of that run, when it made one

A pull reads ``lsctl/<id>/runs/<run_id>`` in chunks of at most 1 MiB into a
temporary file, checks the whole file's SHA-256 against the target's listing,
fsyncs, renames it into place and only then sends ``ack`` (the target may then
delete its copy). Every run id from a request is validated by
:func:`common.wire.validate_run_id` before a path is built from it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from common import wire
from common.errors import (
    LsctlError,
    LsctlTimeoutError,
    NotFoundError,
    StateError,
    ValidationError,
)
from host.zenoh_client import ZenohClient

__all__ = ["CHUNK_BYTES", "REPORT_FILES", "SYNC_WAIT_S", "RunStore"]

log = logging.getLogger("lsctl.host.runs")

#: How long a sync waits for a run still being written when the target came (back)
#: online, e.g. a move that went on while the host could not reach the target [s].
SYNC_WAIT_S = 600.0

#: Largest chunk asked for in one query [bytes] (the wire's limit).
CHUNK_BYTES = 1 << 20

#: Report files served by ``GET /runs/{id}/report[.json]``.
REPORT_FILES = {"html": "report.html", "json": "report.json"}


class RunStore:
    """Runs on the host's disk, and their transfer from targets.

    Parameters
    ----------
    root : Path
        Directory of the store (``runs/`` and ``reports/`` are made under it).
    zenoh : ZenohClient or None
        The session to pull with (None: a read-only store).
    """

    def __init__(self, root: Path, zenoh: ZenohClient | None = None) -> None:
        self.root = Path(root)
        self.runs_dir = self.root / "runs"
        self.reports_dir = self.root / "reports"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.reports_dir.mkdir(parents=True, exist_ok=True)
        self.zenoh = zenoh
        self._locks: dict[str, asyncio.Lock] = {}

    # ------------------------------------------------------------------ reading

    def mcap_path(self, run_id: str) -> Path:
        """Path of a stored run file.

        Raises
        ------
        ValidationError
            ``run_id`` is not a valid run id.
        NotFoundError
            The run is not in the store.
        """
        path = self.runs_dir / f"{wire.validate_run_id(run_id)}.mcap"
        if not path.is_file() or not (self.runs_dir / f"{run_id}.json").is_file():
            raise NotFoundError(f"run {run_id!r} is not in the host's run store", field="run_id")
        return path

    def has(self, run_id: str) -> bool:
        """True when the run is stored (and verified)."""
        try:
            self.mcap_path(run_id)
        except LsctlError:
            return False
        return True

    def info(self, run_id: str) -> dict[str, Any]:
        """What the store knows of a run, with ``report`` naming the report files."""
        self.mcap_path(run_id)
        data = json.loads((self.runs_dir / f"{run_id}.json").read_text())
        data["report"] = self._report_files(run_id)
        return data

    def list(self) -> list[dict[str, Any]]:
        """Every stored run's info, newest first."""
        out = []
        for meta in self.runs_dir.glob("*.json"):
            try:
                out.append(self.info(meta.stem))
            except (LsctlError, OSError, ValueError):
                continue
        out.sort(key=lambda r: r.get("pulled_s", 0.0), reverse=True)
        return out

    def report_path(self, run_id: str, which: str = "html") -> Path:
        """Path of a report file of a run (``which``: ``html`` or ``json``).

        Raises
        ------
        NotFoundError
            The pipeline has made no such report for this run.
        """
        wire.validate_run_id(run_id)
        if which not in REPORT_FILES:
            raise ValidationError(f"report format {which!r} is not html or json", field="format")
        path = self.reports_dir / run_id / REPORT_FILES[which]
        if not path.is_file():
            raise NotFoundError(
                f"run {run_id!r} has no {REPORT_FILES[which]} yet (the pipeline makes it)",
                field="run_id",
            )
        return path

    def _report_files(self, run_id: str) -> list[str]:
        folder = self.reports_dir / run_id
        return sorted(n for n in REPORT_FILES.values() if (folder / n).is_file())

    def update(self, run_id: str, **fields: Any) -> None:
        """Merge ``fields`` (e.g. ``metrics``) into a stored run's info (blocking: fsync)."""
        self.mcap_path(run_id)
        meta = self.runs_dir / f"{run_id}.json"
        data = json.loads(meta.read_text())
        data.update(fields)
        _atomic_write(meta, json.dumps(data, indent=1, allow_nan=False).encode())

    # ------------------------------------------------------------------ transfer

    async def target_runs(self, stage: str) -> list[dict[str, Any]]:
        """The target's run listing (``cmd/runs``)."""
        if self.zenoh is None:
            raise LsctlError("this run store has no Zenoh session")
        result = await self.zenoh.command(stage, "runs", {})
        runs = result.get("runs", [])
        return [r for r in runs if isinstance(r, dict) and "run_id" in r]

    async def pull(self, stage: str, run_id: str, wait_s: float = 20.0) -> dict[str, Any]:
        """Copy one run from ``stage`` into the store (waiting until it is complete).

        Parameters
        ----------
        stage : str
            Stage id of the target holding the run.
        run_id : str
            The run.
        wait_s : float
            How long to wait for the target to list the run complete [s].

        Returns
        -------
        dict
            The stored run's info.

        Raises
        ------
        NotFoundError
            The target does not list the run (and the store does not have it).
        LsctlTimeoutError
            The run did not become complete within ``wait_s``.
        LsctlError
            The SHA-256 of the copy does not match the target's, twice.
        """
        wire.validate_run_id(run_id)
        lock = self._locks.setdefault(run_id, asyncio.Lock())
        async with lock:
            if self.has(run_id):
                return self.info(run_id)
            entry = await self._wait_complete(stage, run_id, wait_s)
            for attempt in range(2):
                try:
                    await self._copy(stage, entry)
                    break
                except _HashMismatchError as err:
                    log.warning("run %s: %s (attempt %d)", run_id, err, attempt + 1)
                    if attempt == 1:
                        raise LsctlError(str(err), field="sha256") from err
            with contextlib.suppress(LsctlError):
                await self.zenoh.command(stage, "ack", {"run_id": run_id})  # type: ignore[union-attr]
            return self.info(run_id)

    async def sync(self, stage: str) -> list[str]:
        """Pull every complete run ``stage`` lists that the store lacks, and (waiting up to
        :data:`SYNC_WAIT_S`) every run it is still writing; return their ids."""
        pulled = []
        writing: list[str] = []
        for entry in await self.target_runs(stage):
            run_id = str(entry["run_id"])
            if not entry.get("complete") or not entry.get("sha256"):
                if str(entry.get("reason") or "").startswith("being written"):
                    writing.append(run_id)  # a move still running when the target came back
                continue
            if self.has(run_id):
                with contextlib.suppress(LsctlError):  # our earlier ack was lost
                    await self.zenoh.command(stage, "ack", {"run_id": run_id})  # type: ignore[union-attr]
                continue
            try:
                await self.pull(stage, run_id, wait_s=1.0)
                pulled.append(run_id)
            except LsctlError as err:
                log.warning("sync of run %s from %s failed: %s", run_id, stage, err)
        writing = [r for r in writing if not self.has(r)]
        results = await asyncio.gather(
            *(self.pull(stage, r, wait_s=SYNC_WAIT_S) for r in writing), return_exceptions=True
        )
        for run_id, result in zip(writing, results, strict=True):
            if isinstance(result, BaseException):
                log.warning("sync of run %s from %s failed: %s", run_id, stage, result)
            else:
                pulled.append(run_id)
        return pulled

    async def _wait_complete(self, stage: str, run_id: str, wait_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + wait_s
        delay_s = 0.05
        while True:
            listing = {r["run_id"]: r for r in await self.target_runs(stage)}
            entry = listing.get(run_id)
            if entry is None:
                # The recorder thread may not have opened the file yet (a busy machine, a
                # virtual-clock move shorter than the writer's queue): wait for it too.
                if time.monotonic() >= deadline:
                    raise NotFoundError(
                        f"target {stage!r} does not list run {run_id!r}", field="run_id"
                    )
                await asyncio.sleep(delay_s)
                delay_s = min(delay_s * 2, 0.5)
                continue
            if entry.get("complete") and entry.get("sha256"):
                return entry
            reason = str(entry.get("reason") or "")
            if reason and not reason.startswith("being written"):
                # Closed as not complete (an aborted or failed move): it stays on the target.
                raise StateError(
                    f"run {run_id!r} on {stage!r} is not complete ({reason}); it stays "
                    "on the target",
                    field="run_id",
                )
            if time.monotonic() >= deadline:
                raise LsctlTimeoutError(
                    f"run {run_id!r} on {stage!r} not complete within {wait_s:g} s"
                )
            await asyncio.sleep(delay_s)
            delay_s = min(delay_s * 2, 0.5)

    async def _copy(self, stage: str, entry: dict[str, Any]) -> None:
        run_id = str(entry["run_id"])
        size = int(entry.get("size_bytes", 0))
        want = str(entry["sha256"]).lower()
        key = wire.run_key(stage, run_id)
        digest = hashlib.sha256()
        fd, tmp = tempfile.mkstemp(dir=self.runs_dir, prefix=".pull-", suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                offset = 0
                while offset < size:
                    length = min(CHUNK_BYTES, size - offset)
                    chunk = await self.zenoh.query(  # type: ignore[union-attr]
                        key, wire.encode_json({"offset": offset, "length": length}), 10.0
                    )
                    if not chunk:
                        raise LsctlError(f"run {run_id!r}: empty chunk at offset {offset}")
                    _check_chunk(chunk, run_id, offset)
                    # Disk writes and hashing off the event loop (a chunk is up to 1 MiB).
                    await asyncio.to_thread(_write_and_hash, f, digest, chunk)
                    offset += len(chunk)
                await asyncio.to_thread(_flush_and_sync, f)
            got = digest.hexdigest()
            if got != want:
                raise _HashMismatchError(
                    f"run {run_id!r}: SHA-256 of the copy {got} != the target's {want}"
                )
            os.replace(tmp, self.runs_dir / f"{run_id}.mcap")
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        info = {
            **{k: v for k, v in entry.items() if isinstance(k, str)},
            "run_id": run_id,
            "stage_id": stage,
            "size_bytes": offset,
            "sha256": got,
            "pulled_s": time.time(),
            "metrics": None,
        }
        await asyncio.to_thread(
            _atomic_write,
            self.runs_dir / f"{run_id}.json",
            json.dumps(info, indent=1, allow_nan=False).encode(),
        )


class _HashMismatchError(Exception):
    pass


def _check_chunk(chunk: bytes, run_id: str, offset: int) -> None:
    # A target that answers a chunk query with a JSON error reply instead of bytes.
    if chunk[:1] == b"{" and b'"ok":false' in chunk[:64].replace(b" ", b""):
        wire.decode_reply(chunk)  # raises the target's error
        raise LsctlError(f"run {run_id!r}: error reply at offset {offset}")


def _write_and_hash(f: Any, digest: Any, chunk: bytes) -> None:
    f.write(chunk)
    digest.update(chunk)


def _flush_and_sync(f: Any) -> None:
    f.flush()
    os.fsync(f.fileno())


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
