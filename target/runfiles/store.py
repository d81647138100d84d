"""The target's run index: list its run files, serve them in chunks, delete them on ack.

Files in the run directory (names from :mod:`common.runformat`):

``<run_id>.mcap``       a finished run (valid MCAP with a footer)
``<run_id>.json``       its index entry: size, SHA-256, move id, tag, flags
``<run_id>.mcap.part``  a run being written, or one a crash left

Every run id that arrives in a request is checked with
:func:`common.wire.validate_run_id` and every path is checked to lie in the run
directory before the filesystem is touched.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path

from mcap.reader import make_reader

from common import runformat as rf
from common.errors import NotFoundError, ValidationError
from common.wire import validate_run_id
from target.runfiles.recorder import write_index_entry
from target.runfiles.recover import recover_file

__all__ = ["MAX_CHUNK_BYTES", "RunIndex"]

#: Largest ``length`` of one :meth:`RunIndex.read_chunk` request [bytes].
MAX_CHUNK_BYTES = 1024 * 1024


class RunIndex:
    """Index of the run files in ``run_dir`` (as the recorder leaves them).

    Parameters
    ----------
    run_dir : Path
        The recorder's run directory.
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)

    def list(self) -> list[dict]:
        """Every run, oldest first, as the ``cmd/runs`` reply lists them.

        Returns
        -------
        list of dict
            ``{"run_id", "size_bytes", "sha256", "complete", "recovered", "truncated",
            "reason", "samples", "move_id", "tag", "stage_id", "created_s"}``; only
            complete runs (closed, hashed) have a ``sha256``, the others are flagged
            ``complete: False``.
        """
        if not self.run_dir.is_dir():
            return []
        runs: dict[str, dict] = {}
        for path in self.run_dir.iterdir():
            run_id, kind = _split_name(path.name)
            if run_id is None:
                continue
            entry = runs.setdefault(run_id, {})
            entry[kind] = path
        out = [self._describe(run_id, files) for run_id, files in runs.items()]
        out = [e for e in out if e is not None]
        out.sort(key=lambda e: (e["created_s"], e["run_id"]))
        return out

    def get(self, run_id: str) -> dict:
        """Index entry of one complete run; NotFoundError when there is none."""
        entry = self._complete_entry(run_id)
        return entry

    def read_chunk(self, run_id: str, offset: int, length: int) -> bytes:
        """Bytes ``[offset, offset + length)`` of a complete run (fewer at its end).

        Parameters
        ----------
        run_id : str
            A complete run of this index.
        offset : int
            First byte, 0 <= offset <= size_bytes.
        length : int
            Bytes wanted, 1 <= length <= :data:`MAX_CHUNK_BYTES` (1 MiB).

        Raises
        ------
        ValidationError
            An unsafe run id, or offset / length out of range.
        NotFoundError
            No complete run of that id.
        """
        for name, value in (("offset", offset), ("length", length)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValidationError(f"{name} = {value!r} must be an integer", field=name)
        if not 1 <= length <= MAX_CHUNK_BYTES:
            raise ValidationError(
                f"length = {length} must be in [1, {MAX_CHUNK_BYTES}] bytes", field="length"
            )
        entry = self._complete_entry(run_id)
        path = self._path(run_id, rf.RUN_SUFFIX)
        size = path.stat().st_size
        if not 0 <= offset <= size:
            raise ValidationError(
                f"offset = {offset} must be in [0, {size}] (size of run {run_id})",
                field="offset",
            )
        if size != entry["size_bytes"]:
            raise ValidationError(
                f"run {run_id} is {size} bytes on disk but {entry['size_bytes']} in its index"
            )
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(length)

    def ack(self, run_id: str) -> None:
        """The host has the run, verified: delete the target's copy (file and entry).

        Raises
        ------
        NotFoundError
            No complete run of that id (an incomplete one is never deleted by ack).
        """
        self._complete_entry(run_id)
        self._path(run_id, rf.RUN_SUFFIX).unlink(missing_ok=True)
        self._path(run_id, rf.INDEX_SUFFIX).unlink(missing_ok=True)

    def recover_incomplete(self) -> list[str]:
        """At start-up: turn files a crash left into valid runs; return their run ids.

        A ``.part`` is rewritten by :func:`target.runfiles.recover.recover_file` into
        ``<run_id>.mcap`` marked ``recovered`` (and ``truncated``); a finished
        ``.mcap`` whose index entry is missing gets one. A ``.part`` that is not
        MCAP at all stays, listed as incomplete with the reason. Call this before
        the recorder starts writing.
        """
        if not self.run_dir.is_dir():
            return []
        recovered = []
        for path in sorted(self.run_dir.iterdir()):
            if path.name.endswith(".tmp"):
                path.unlink(missing_ok=True)  # an interrupted atomic write
                continue
            run_id, kind = _split_name(path.name)
            if run_id is None:
                continue
            if kind == "part":
                if self._recover_part(run_id, path):
                    recovered.append(run_id)
            elif kind == "mcap" and not self._path(run_id, rf.INDEX_SUFFIX).exists():
                self._rebuild_entry(run_id, path)
                recovered.append(run_id)
        return recovered

    # ------------------------------------------------------------------ helpers

    def _path(self, run_id: str, suffix: str) -> Path:
        validate_run_id(run_id)
        path = self.run_dir / f"{run_id}{suffix}"
        if path.resolve().parent != self.run_dir.resolve():
            raise ValidationError(f"run {run_id!r} resolves outside the run directory")
        return path

    def _read_entry(self, run_id: str) -> dict | None:
        path = self._path(run_id, rf.INDEX_SUFFIX)
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return entry if isinstance(entry, dict) and entry.get("run_id") == run_id else None

    def _complete_entry(self, run_id: str) -> dict:
        entry = self._read_entry(run_id)
        if not entry or not entry.get("complete") or not self._path(run_id, rf.RUN_SUFFIX).exists():
            raise NotFoundError(f"no complete run {run_id!r} on this target", field="run_id")
        return entry

    def _describe(self, run_id: str, files: dict[str, Path]) -> dict | None:
        entry = self._read_entry(run_id) if "json" in files else None
        if entry and entry.get("complete") and "mcap" in files:
            return _listing(entry)
        data = files.get("part") or files.get("mcap")
        if data is None:
            return None  # an entry whose file was acked or removed
        stat = _stat(data)
        base = entry or {}
        reason = base.get("reason") or (
            "being written, or left by a crash"
            if "part" in files
            # Transient while running: the recorder renames the file, then writes its
            # entry (start-up recovery writes a missing one). "being written" tells a
            # host to wait, not to give the run up.
            else "being written: file closed, index entry not yet written"
        )
        return _listing(
            {
                **base,
                "run_id": run_id,
                "size_bytes": stat[0],
                "sha256": None,
                "complete": False,
                "reason": reason,
                "created_s": base.get("created_s", stat[1]),
            }
        )

    def _recover_part(self, run_id: str, part: Path) -> bool:
        out = self._path(run_id, rf.RUN_SUFFIX)
        if out.exists():
            return False  # keep both for an operator: never overwrite a finished run
        old = self._read_entry(run_id) or {}
        try:
            result = recover_file(part, out)
        except (ValidationError, OSError) as err:
            write_index_entry(
                self.run_dir,
                {
                    **old,
                    "run_id": run_id,
                    "complete": False,
                    "sha256": None,
                    "reason": f"unrecoverable: {err}",
                    "created_s": old.get("created_s", _stat(part)[1]),
                },
            )
            return False
        meta = _run_metadata(out)
        entry = {
            "run_id": run_id,
            "size_bytes": result.size_bytes,
            "sha256": result.sha256,
            "complete": True,
            "recovered": True,
            "truncated": True,
            "reason": (
                f"recovered after a crash: kept {result.messages_kept} messages, "
                f"{result.samples_kept} samples ({result.stopped or 'footer reached'})"
            ),
            "samples": result.samples_kept,
            "move_id": meta.get("move_id", old.get("move_id", "")),
            "tag": meta.get("tag", old.get("tag", "")),
            "stage_id": meta.get("stage_id", old.get("stage_id", "")),
            "created_s": old.get("created_s", _stat(part)[1]),
        }
        write_index_entry(self.run_dir, entry)
        part.unlink()
        return True

    def _rebuild_entry(self, run_id: str, path: Path) -> None:
        sha = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                sha.update(block)
        meta = _run_metadata(path)
        size, mtime = _stat(path)
        write_index_entry(
            self.run_dir,
            {
                "run_id": run_id,
                "size_bytes": size,
                "sha256": sha.hexdigest(),
                "complete": True,
                "recovered": False,
                "truncated": False,
                "reason": "index entry rebuilt at start-up",
                "samples": None,
                "move_id": meta.get("move_id", ""),
                "tag": meta.get("tag", ""),
                "stage_id": meta.get("stage_id", ""),
                "created_s": mtime,
            },
        )


def _split_name(name: str) -> tuple[str | None, str]:
    for suffix, kind in (
        (rf.PART_SUFFIX, "part"),
        (rf.RUN_SUFFIX, "mcap"),
        (rf.INDEX_SUFFIX, "json"),
    ):
        if name.endswith(suffix):
            run_id = name[: -len(suffix)]
            try:
                return validate_run_id(run_id), kind
            except ValidationError:
                return None, ""
    return None, ""


def _listing(entry: dict) -> dict:
    return {
        "run_id": entry["run_id"],
        "size_bytes": int(entry.get("size_bytes") or 0),
        "sha256": entry.get("sha256") if entry.get("complete") else None,
        "complete": bool(entry.get("complete")),
        "recovered": bool(entry.get("recovered", False)),
        "truncated": bool(entry.get("truncated", False)),
        "reason": str(entry.get("reason", "")),
        "samples": entry.get("samples"),
        "move_id": str(entry.get("move_id", "")),
        "tag": str(entry.get("tag", "")),
        "stage_id": str(entry.get("stage_id", "")),
        "created_s": float(entry.get("created_s") or 0.0),
    }


def _stat(path: Path) -> tuple[int, float]:
    try:
        st = path.stat()
    except OSError:
        return 0, 0.0
    return st.st_size, st.st_mtime


def _run_metadata(path: Path) -> dict[str, str]:
    with contextlib.suppress(Exception), open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == rf.RUN_METADATA_NAME:
                return dict(record.metadata)
    return {}
