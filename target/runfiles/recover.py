"""Rewrite a truncated or crashed MCAP run into a valid file.

A writer killed mid-run leaves a file without summary or footer, which the normal
reader cannot open. This finds the prefix of the file made of whole records,
scans it in order with :class:`mcap.stream_reader.StreamReader` (chunks emitted
whole), stops at the first truncated or corrupt record, and writes what it kept
to a new file: each chunk is decompressed once to check its CRC and to index its
messages, then copied verbatim (no re-encoding), followed by fresh message
indexes, a ``lsctl.recovery`` metadata record saying what was kept and why it
stopped, and a complete summary and footer.

What the ``mcap`` package does here, and what is ours (CPU-time medians on a
300 s run cut at 70 %, 214,167 messages, on this machine): the scan is
``StreamReader``; decompression and the CRC check are
``stream_reader.get_chunk_data_stream``; every record written (header, chunk,
message indexes, metadata, summary, footer) is serialised by ``mcap.records``;
the output is byte for byte what the former struct-packed writer wrote, at
1.01x its time. Ours: the file layout (the offsets, the data-section and summary
CRCs), because ``mcap.writer.Writer`` cannot take a chunk that is already
compressed: recovering through it (every message re-added and recompressed)
costs 3.4x. Also ours: the loop over the message records of a decompressed
chunk, which unpacks each header in place; reading them with ``Message.read``
(an object and a payload copy each, as ``breakup_chunk`` does) costs 2.4x on
that loop and 1.6x on the whole recovery. And ours: the walk over the top-level
record headers that finds the prefix of whole records (a few per chunk, so its
cost does not show): ``StreamReader`` stops with ``EndOfFile`` only when a read
returns nothing, so a record cut short by a crash would reach its parser.

Usage::

    python -m target.runfiles.recover IN.mcap[.part] [--out OUT.mcap] [--json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import struct
import sys
import zlib
from dataclasses import asdict, dataclass, field
from io import BytesIO
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC

from common import runformat as rf
from common.errors import LsctlError, ValidationError

__all__ = ["RecoveryResult", "default_out_path", "main", "recover_file"]

_MAGIC = MCAP0_MAGIC
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQ")  # a Message's channel id, sequence, log time
_MESSAGE_HEAD_BYTES = 2 + 4 + 8 + 8  # ... and publish time: its data follows
_U32 = struct.Struct("<I")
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
                    _Bounded(f, prefix), emit_chunks=True, record_size_limit=_RECORD_LIMIT_BYTES
                ),
                g,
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
        if opcode == Opcode.FOOTER:  # the magic follows
            return min(size, offset + len(_MAGIC)), ""
    return offset, f"file ends at byte {offset} without a footer"


def _copy(reader: StreamReader, out, src: Path, stopped: str):
    """Copy records in order: chunks verbatim (validated, re-indexed), metadata, schemas."""
    writer = _ChunkCopier(out)
    writer.start()
    complete = False
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                writer.chunk(record)
            elif isinstance(record, Metadata):
                writer.metadata(record.name, dict(record.metadata))
            elif isinstance(record, Schema | Channel | Message):
                writer.loose(record)
            elif isinstance(record, DataEnd | Footer):
                complete = True
                break
    except EndOfFile:
        pass  # the end of the whole-record prefix: ``stopped`` says why it ends there
    except Exception as err:  # any parse error ends the scan there
        stopped = f"corrupt record: {type(err).__name__}: {err}"
    if not complete:
        writer.metadata(
            rf.RECOVERY_METADATA_NAME,
            {
                "source": src.name,
                "messages_kept": str(writer.message_count),
                "samples_kept": str(writer.samples),
                "stopped": stopped,
            },
        )
    writer.finish()
    return writer.messages_by_topic(), writer.samples, complete, stopped


class _ChunkCopier:
    """A minimal MCAP writer that copies whole chunk records verbatim.

    Each chunk is decompressed once to check its CRC and to index its messages
    (message index records, chunk index, statistics); its compressed bytes are
    written unchanged, so recovery costs one decompression, not a re-encode.
    Every record is serialised by :mod:`mcap.records` (``McapRecord.write``);
    only the file layout (what goes where, the offsets and CRCs) is ours.
    """

    def __init__(self, f) -> None:
        self._f = f
        self._pos = 0
        self._data_crc = 0  # CRC-32 of the data section so far (magic included)
        self._builder = RecordBuilder()
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._batch_ids: set[int] = set()  # channels of /batch (their samples are counted)
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._t0: int | None = None
        self._t1 = 0
        self.message_count = 0
        self.samples = 0

    def messages_by_topic(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for channel_id, n in self._counts.items():
            channel = self._channels.get(channel_id)
            topic = channel.topic if channel is not None else f"channel {channel_id}"
            out[topic] = out.get(topic, 0) + n
        return out

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)
        self._data_crc = zlib.crc32(data, self._data_crc)

    def _serialised(self, *records: McapRecord) -> bytes:
        for record in records:
            record.write(self._builder)
        return self._builder.end()

    def _put(self, *records: McapRecord) -> None:
        self._write(self._serialised(*records))

    def start(self) -> None:
        self._write(MCAP0_MAGIC)
        self._put(Header(profile=rf.PROFILE, library="lsctl-recover"))

    def metadata(self, name: str, values: dict[str, str]) -> None:
        start = self._pos
        self._put(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(
            MetadataIndex(offset=start, length=self._pos - start, name=name)
        )

    def loose(self, record: Schema | Channel | Message) -> None:
        """A schema, channel or message outside any chunk (kept, not indexed)."""
        if isinstance(record, Schema | Channel):
            self._remember(record)
        else:
            self._put(record)
            self._count(record.channel_id, record.log_time, record.data)

    def _count(self, channel_id: int, log_time: int, data: bytes) -> None:
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self.message_count += 1
        self._t0 = log_time if self._t0 is None else min(self._t0, log_time)
        self._t1 = max(self._t1, log_time)
        if channel_id in self._batch_ids and len(data) >= 10:
            self.samples += _U32.unpack_from(data, 6)[0]

    def _remember(self, record: Schema | Channel) -> None:
        """A schema or channel for the summary (the first of each id)."""
        if isinstance(record, Schema):
            self._schemas.setdefault(record.id, record)
            return
        self._channels.setdefault(record.id, record)
        if record.topic == rf.TOPIC_BATCH:
            self._batch_ids.add(record.id)

    def chunk(self, chunk: Chunk) -> None:
        index = self._index_records(chunk)
        start = self._pos
        self._put(chunk)  # its compressed bytes unchanged
        chunk_length = self._pos - start
        offsets: dict[int, int] = {}
        for channel_id, entries in index.items():
            offsets[channel_id] = self._pos
            self._put(MessageIndex(channel_id=channel_id, records=entries))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._pos - start - chunk_length,
                compression=chunk.compression,
                compressed_size=len(chunk.data),
                uncompressed_size=chunk.uncompressed_size,
            )
        )

    def _index_records(self, chunk: Chunk) -> dict[int, list[tuple[int, int]]]:
        """Schemas and channels of a chunk remembered; its messages indexed and counted.

        The chunk is decompressed and its CRC checked by
        :func:`mcap.stream_reader.get_chunk_data_stream`; its schemas and channels are
        read by :mod:`mcap.records`. Only the per-message loop is ours: each message
        record's header (channel id, sequence, log time) is unpacked in place, where
        ``Message.read`` would build an object and copy the payload of every one
        (see the module docstring). A corrupt chunk raises :class:`ValidationError`.
        """
        if chunk.compression not in ("zstd", "lz4", ""):
            raise ValidationError(f"chunk compression {chunk.compression!r} is not supported")
        try:
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
            view = memoryview(stream.read(size))
        except CRCValidationError as err:
            raise ValidationError("chunk CRC mismatch (corrupt chunk)") from err
        except (EndOfFile, zstandard.ZstdError, RuntimeError) as err:  # lz4 raises RuntimeError
            raise ValidationError(f"chunk does not decompress: {err}") from err
        if size != chunk.uncompressed_size or len(view) != size:
            raise ValidationError(f"chunk holds {size} bytes, not {chunk.uncompressed_size}")
        index: dict[int, list[tuple[int, int]]] = {}
        head = _RECORD_HEADER
        message_head = _MESSAGE_HEAD
        pos = 0
        while pos < size:
            opcode, length = head.unpack_from(view, pos)
            at = pos + head.size
            if at + length > size:
                raise ValidationError("chunk record runs past the end of its chunk")
            if opcode == Opcode.MESSAGE:
                channel_id, _seq, log_time = message_head.unpack_from(view, at)
                index.setdefault(channel_id, []).append((log_time, pos))
                self._count(channel_id, log_time, view[at + _MESSAGE_HEAD_BYTES : at + length])
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                record = (Schema if opcode == Opcode.SCHEMA else Channel).read(
                    ReadDataStream(BytesIO(view[at : at + length]))
                )
                self._remember(record)
            pos = at + length
        return index

    def finish(self) -> None:
        # The data section's CRC: every byte before the Data End record.
        self._put(DataEnd(data_section_crc=self._data_crc))
        summary_start = self._pos
        crc = 0
        groups = []
        statistics = Statistics(
            message_count=self.message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t0 or 0,
            message_end_time=self._t1,
            channel_message_counts=dict(self._counts),
        )
        for opcode, records in (
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [statistics]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ):
            if not records:
                continue
            data = self._serialised(*records)
            groups.append((opcode, self._pos, len(data)))
            crc = zlib.crc32(data, crc)
            self._write(data)
        offsets_start = self._pos
        data = self._serialised(
            *(
                SummaryOffset(group_opcode=op, group_start=at, group_length=n)
                for op, at, n in groups
            )
        )
        crc = zlib.crc32(data, crc)
        self._write(data)
        # The footer's CRC also covers its own fields up to the CRC (the spec; as mcap).
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start)
        crc = zlib.crc32(footer_head, crc)
        self._put(
            Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=crc)
        )
        self._write(MCAP0_MAGIC)


def main(argv: list[str] | None = None) -> int:
    """Command line: recover one file; print a summary (or one JSON object)."""
    parser = argparse.ArgumentParser(
        prog="python -m target.runfiles.recover",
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
