"""Rewrite a truncated or crashed MCAP run into a valid file.

A writer killed mid-run leaves a file without summary or footer, which the normal
reader cannot open. This scans every complete record in order with
:class:`mcap.stream_reader.StreamReader` (chunk CRCs checked), stops at the first
truncated or corrupt one, and writes what it kept to a new file, chunk for chunk,
with a ``lsctl.recovery`` metadata record saying what was kept and why it stopped.

Usage::

    python -m target.recover IN.mcap[.part] [--out OUT.mcap] [--json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from common import runformat as rf
from common.errors import LsctlError, ValidationError

__all__ = ["RecoveryResult", "default_out_path", "main", "recover_file"]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")
_RECORD_LIMIT_BYTES = 256 * 1024 * 1024  # a larger "record" is corruption, not data


@dataclass(frozen=True)
class RecoveryResult:
    """What :func:`recover_file` kept.

    Attributes
    ----------
    messages_kept : int
        Messages written to ``out`` (all topics).
    messages_by_topic : dict
        The same, per topic.
    samples_kept : int
        Samples in the kept ``/batch`` messages.
    source_complete : bool
        The source had a footer: nothing was lost.
    stopped : str
        Why the scan stopped before a footer ("" when it reached one).
    size_bytes, sha256 : int, str
        Of the written file.
    """

    source: str
    out: str
    messages_kept: int
    messages_by_topic: dict[str, int] = field(default_factory=dict)
    samples_kept: int = 0
    source_complete: bool = False
    stopped: str = ""
    size_bytes: int = 0
    sha256: str = ""


class _Bounded:
    """Read-only view of the first ``limit`` bytes of a binary file."""

    def __init__(self, f, limit: int) -> None:
        self._f = f
        self._left = limit

    def read(self, n: int = -1) -> bytes:
        n = self._left if n < 0 else min(n, self._left)
        data = self._f.read(n)
        self._left -= len(data)
        return data


def default_out_path(src: Path) -> Path:
    """``x.mcap.part`` -> ``x.mcap``; ``x.mcap`` -> ``x.recovered.mcap``."""
    name = src.name
    if name.endswith(rf.PART_SUFFIX):
        return src.with_name(name[: -len(rf.PART_SUFFIX)] + rf.RUN_SUFFIX)
    stem = name[: -len(rf.RUN_SUFFIX)] if name.endswith(rf.RUN_SUFFIX) else name
    return src.with_name(stem + ".recovered" + rf.RUN_SUFFIX)


def recover_file(src: Path, out: Path) -> RecoveryResult:
    """Rewrite every complete record of ``src`` into a valid MCAP file ``out``.

    Parameters
    ----------
    src : Path
        An MCAP file, possibly truncated (a writer killed mid-run).
    out : Path
        Output path; written to ``out.tmp`` first, then renamed.

    Returns
    -------
    RecoveryResult

    Raises
    ------
    ValidationError
        ``src`` does not start with the MCAP magic, or ``out`` is ``src``.
    """
    src, out = Path(src), Path(out)
    if src.resolve() == out.resolve():
        raise ValidationError(f"{src}: output must differ from the input", field="out")
    size = src.stat().st_size
    with open(src, "rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise ValidationError(f"{src}: not an MCAP file (no MCAP magic)", field="path")
        prefix, stopped = _complete_prefix(f, size)
        f.seek(0)
        tmp = out.with_name(out.name + ".tmp")
        with open(tmp, "wb") as g:
            counts, samples, complete, scan_stop = _copy(
                StreamReader(
                    _Bounded(f, prefix),
                    emit_chunks=True,
                    validate_crcs=True,
                    record_size_limit=_RECORD_LIMIT_BYTES,
                ),
                Writer(g, compression=CompressionType.ZSTD),
                src,
                stopped,
            )
            g.flush()
            os.fsync(g.fileno())
    os.replace(tmp, out)
    sha = hashlib.sha256()
    with open(out, "rb") as g:
        for block in iter(lambda: g.read(1 << 20), b""):
            sha.update(block)
    return RecoveryResult(
        source=str(src),
        out=str(out),
        messages_kept=sum(counts.values()),
        messages_by_topic=counts,
        samples_kept=samples,
        source_complete=complete,
        stopped="" if complete else scan_stop,
        size_bytes=out.stat().st_size,
        sha256=sha.hexdigest(),
    )


def _complete_prefix(f, size: int) -> tuple[int, str]:
    """Length of the file's prefix made of whole records, and why it ends there."""
    offset = len(_MAGIC)
    while offset < size:
        f.seek(offset)
        head = f.read(_RECORD_HEADER.size)
        if len(head) < _RECORD_HEADER.size:
            return offset, f"truncated record header at byte {offset}"
        opcode, length = _RECORD_HEADER.unpack(head)
        end = offset + _RECORD_HEADER.size + length
        if length > _RECORD_LIMIT_BYTES or end > size:
            return offset, f"truncated record (opcode 0x{opcode:02x}) at byte {offset}"
        offset = end
        if opcode == 0x02:  # footer: the magic follows
            return min(size, offset + len(_MAGIC)), ""
    return offset, f"file ends at byte {offset} without a footer"


def _copy(reader: StreamReader, writer: Writer, src: Path, stopped: str):
    """Copy schemas, channels, metadata and messages; flush at each source chunk."""
    counts: dict[str, int] = {}
    samples = 0
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    complete = False
    writer.start(profile=rf.PROFILE, library="lsctl-recover")

    def take(record) -> None:
        nonlocal samples
        if isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = writer.register_schema(
                    record.name, record.encoding, record.data
                )
        elif isinstance(record, Channel):
            if record.id not in channel_ids:
                channel_ids[record.id] = writer.register_channel(
                    record.topic,
                    record.message_encoding,
                    schema_ids.get(record.schema_id, 0),
                    dict(record.metadata),
                )
                topics[record.id] = record.topic
        elif isinstance(record, Message):
            new_id = channel_ids.get(record.channel_id)
            if new_id is None:
                return  # its channel record was lost: the message cannot be decoded
            writer.add_message(
                new_id, record.log_time, record.data, record.publish_time, record.sequence
            )
            topic = topics[record.channel_id]
            counts[topic] = counts.get(topic, 0) + 1
            if topic == rf.TOPIC_BATCH and len(record.data) >= 10:
                samples += struct.unpack_from("<I", record.data, 6)[0]
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))

    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                for inner in breakup_chunk(record, validate_crc=True):
                    take(inner)
                writer.flush()
            elif isinstance(record, Footer):
                complete = True
            else:
                take(record)
    except EndOfFile:
        pass  # the end of the whole-record prefix: ``stopped`` says why it ends there
    except Exception as err:  # any parse error ends the scan there
        stopped = f"corrupt record: {type(err).__name__}: {err}"
        complete = False
    if not complete:
        writer.add_metadata(
            rf.RECOVERY_METADATA_NAME,
            {
                "source": src.name,
                "messages_kept": str(sum(counts.values())),
                "samples_kept": str(samples),
                "stopped": stopped,
            },
        )
    writer.finish()
    return counts, samples, complete, stopped


def main(argv: list[str] | None = None) -> int:
    """Command line: recover one file; print a summary (or one JSON object)."""
    parser = argparse.ArgumentParser(
        prog="python -m target.recover",
        description="Rewrite a truncated MCAP run (e.g. left by a crash) into a valid file.",
    )
    parser.add_argument("src", type=Path, help="the truncated .mcap or .mcap.part file")
    parser.add_argument("--out", type=Path, default=None, help="output (default: see docs)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    out = args.out if args.out is not None else default_out_path(args.src)
    try:
        result = recover_file(args.src, out)
    except (LsctlError, OSError) as err:
        text = err.message if isinstance(err, LsctlError) else f"{args.src}: {err}"
        if args.json:
            print(json.dumps({"ok": False, "error": text}))
        else:
            print(f"error: {text}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"ok": True, **asdict(result)}))
    else:
        what = "complete, nothing lost" if result.source_complete else result.stopped
        print(
            f"kept {result.messages_kept} messages ({result.samples_kept} samples) "
            f"from {result.source} -> {result.out} ({what})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
