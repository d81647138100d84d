"""Rewrite a truncated or crashed MCAP run into a valid file.

A writer killed mid-run leaves a file without summary or footer, which the normal
reader cannot open. This finds the prefix of the file made of whole records,
scans it in order with :class:`mcap.stream_reader.StreamReader` (chunks emitted
whole), stops at the first truncated or corrupt record, and writes what it kept
to a new file: each chunk is decompressed once to check its CRC and to index its
messages, then copied verbatim (no re-encoding), followed by fresh message
indexes, a ``lsctl.recovery`` metadata record saying what was kept and why it
stopped, and a complete summary and footer.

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
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from common import runformat as rf
from common.errors import LsctlError, ValidationError

__all__ = ["RecoveryResult", "default_out_path", "main", "recover_file"]

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MESSAGE_HEAD = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
# MCAP opcodes (mcap.dev/spec)
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX, _OP_CHUNK_INDEX = 0x05, 0x06, 0x07, 0x08
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX = 0x0B, 0x0C, 0x0D
_OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0E, 0x0F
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
        if opcode == 0x02:  # footer: the magic follows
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


def _rec(opcode: int, body: bytes) -> bytes:
    return _RECORD_HEADER.pack(opcode, len(body)) + body


def _str(text: str) -> bytes:
    raw = text.encode("utf-8")
    return _U32.pack(len(raw)) + raw


def _str_map(values: dict[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in values.items())
    return _U32.pack(len(body)) + body


class _ChunkCopier:
    """A minimal MCAP writer that copies whole chunk records verbatim.

    Each chunk is decompressed once to check its CRC and to index its messages
    (message index records, chunk index, statistics); its compressed bytes are
    written unchanged, so recovery costs one decompression, not a re-encode.
    """

    def __init__(self, f) -> None:
        self._f = f
        self._pos = 0
        self._data_crc = 0  # CRC-32 of the data section so far (magic included)
        self._schemas: dict[int, bytes] = {}
        self._channels: dict[int, bytes] = {}
        self._topics: dict[int, str] = {}
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._t0: int | None = None
        self._t1 = 0
        self.message_count = 0
        self.samples = 0

    def messages_by_topic(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for channel_id, n in self._counts.items():
            topic = self._topics.get(channel_id, f"channel {channel_id}")
            out[topic] = out.get(topic, 0) + n
        return out

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)
        self._data_crc = zlib.crc32(data, self._data_crc)

    def start(self) -> None:
        self._write(_MAGIC)
        self._write(_rec(_OP_HEADER, _str(rf.PROFILE) + _str("lsctl-recover")))

    def metadata(self, name: str, values: dict[str, str]) -> None:
        record = _rec(_OP_METADATA, _str(name) + _str_map(values))
        index = struct.pack("<QQ", self._pos, len(record)) + _str(name)
        self._metadata_indexes.append(_rec(_OP_METADATA_INDEX, index))
        self._write(record)

    def loose(self, record) -> None:
        """A schema, channel or message outside any chunk (kept, not indexed)."""
        if isinstance(record, Schema):
            self._schema(record.id, record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            self._channel(record.id, record.schema_id, record.topic, record.message_encoding)
        else:
            body = struct.pack(
                "<HIQQ", record.channel_id, record.sequence, record.log_time, record.publish_time
            )
            self._write(_rec(_OP_MESSAGE, body + bytes(record.data)))
            self._count(record.channel_id, record.log_time, bytes(record.data))

    def _schema(self, sid: int, name: str, encoding: str, data: bytes) -> bytes:
        body = _U16.pack(sid) + _str(name) + _str(encoding) + _U32.pack(len(data)) + data
        self._schemas.setdefault(sid, _rec(_OP_SCHEMA, body))
        return body

    def _channel(self, cid: int, sid: int, topic: str, encoding: str) -> None:
        body = struct.pack("<HH", cid, sid) + _str(topic) + _str(encoding) + _U32.pack(0)
        self._channels.setdefault(cid, _rec(_OP_CHANNEL, body))
        self._topics.setdefault(cid, topic)

    def _count(self, channel_id: int, log_time: int, data) -> None:
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self.message_count += 1
        self._t0 = log_time if self._t0 is None else min(self._t0, log_time)
        self._t1 = max(self._t1, log_time)
        if self._topics.get(channel_id) == rf.TOPIC_BATCH and len(data) >= 10:
            self.samples += _U32.unpack_from(data, 6)[0]

    def chunk(self, chunk: Chunk) -> None:
        records = _decompress(chunk)
        index = self._index_records(records)
        start = self._pos
        head = struct.pack(
            "<QQQI",
            chunk.message_start_time,
            chunk.message_end_time,
            chunk.uncompressed_size,
            chunk.uncompressed_crc,
        )
        body = head + _str(chunk.compression) + _U64.pack(len(chunk.data)) + bytes(chunk.data)
        self._write(_rec(_OP_CHUNK, body))
        chunk_length = self._pos - start
        offsets: dict[int, int] = {}
        for channel_id, entries in index.items():
            offsets[channel_id] = self._pos
            packed = b"".join(struct.pack("<QQ", t, o) for t, o in entries)
            self._write(
                _rec(_OP_MESSAGE_INDEX, _U16.pack(channel_id) + _U32.pack(len(packed)) + packed)
            )
        offsets_map = b"".join(struct.pack("<HQ", c, o) for c, o in offsets.items())
        entry = (
            struct.pack(
                "<QQQQ", chunk.message_start_time, chunk.message_end_time, start, chunk_length
            )
            + _U32.pack(len(offsets_map))
            + offsets_map
            + _U64.pack(self._pos - start - chunk_length)
            + _str(chunk.compression)
            + struct.pack("<QQ", len(chunk.data), chunk.uncompressed_size)
        )
        self._chunk_indexes.append(_rec(_OP_CHUNK_INDEX, entry))

    def _index_records(self, data: bytes) -> dict[int, list[tuple[int, int]]]:
        """Schemas and channels of a chunk remembered; its messages indexed and counted."""
        view = memoryview(data)
        index: dict[int, list[tuple[int, int]]] = {}
        pos, end = 0, len(view)
        while pos < end:
            opcode, length = _RECORD_HEADER.unpack_from(view, pos)
            body = view[pos + _RECORD_HEADER.size : pos + _RECORD_HEADER.size + length]
            if len(body) != length:
                raise ValidationError("chunk record runs past the end of its chunk")
            if opcode == _OP_MESSAGE:
                channel_id, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
                index.setdefault(channel_id, []).append((log_time, pos))
                self._count(channel_id, log_time, body[_MESSAGE_HEAD:])
            elif opcode == _OP_SCHEMA:
                (sid,) = _U16.unpack_from(body, 0)
                name, at = _unstr(body, 2)
                encoding, at = _unstr(body, at)
                (n,) = _U32.unpack_from(body, at)
                self._schema(sid, name, encoding, bytes(body[at + 4 : at + 4 + n]))
            elif opcode == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, at = _unstr(body, 4)
                encoding, _ = _unstr(body, at)
                self._channel(cid, sid, topic, encoding)
            pos += _RECORD_HEADER.size + length
        return index

    def finish(self) -> None:
        # The data section's CRC: every byte before the Data End record.
        self._write(_rec(_OP_DATA_END, _U32.pack(self._data_crc)))
        summary_start = self._pos
        crc = 0
        groups = []
        counts_map = b"".join(struct.pack("<HQ", c, n) for c, n in self._counts.items())
        statistics = _rec(
            _OP_STATISTICS,
            struct.pack(
                "<QHIIIIQQ",
                self.message_count,
                len(self._schemas),
                len(self._channels),
                0,
                len(self._metadata_indexes),
                len(self._chunk_indexes),
                self._t0 or 0,
                self._t1,
            )
            + _U32.pack(len(counts_map))
            + counts_map,
        )
        for opcode, records in (
            (_OP_SCHEMA, list(self._schemas.values())),
            (_OP_CHANNEL, list(self._channels.values())),
            (_OP_STATISTICS, [statistics]),
            (_OP_CHUNK_INDEX, self._chunk_indexes),
            (_OP_METADATA_INDEX, self._metadata_indexes),
        ):
            if not records:
                continue
            data = b"".join(records)
            groups.append((opcode, self._pos, len(data)))
            crc = zlib.crc32(data, crc)
            self._write(data)
        offsets_start = self._pos
        for opcode, start, length in groups:
            data = _rec(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", opcode, start, length))
            crc = zlib.crc32(data, crc)
            self._write(data)
        crc = zlib.crc32(struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, offsets_start), crc)
        self._write(_rec(_OP_FOOTER, struct.pack("<QQI", summary_start, offsets_start, crc)))
        self._write(_MAGIC)


def _unstr(buf: memoryview, at: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, at)
    at += _U32.size
    if at + n > len(buf):
        raise ValidationError("string runs past its record")
    return bytes(buf[at : at + n]).decode("utf-8"), at + n


def _decompress(chunk: Chunk) -> bytes:
    """A chunk's records, its size and CRC checked (a corrupt chunk raises)."""
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size
        )
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = bytes(chunk.data)
    else:
        raise ValidationError(f"chunk compression {chunk.compression!r} is not supported")
    if len(data) != chunk.uncompressed_size:
        raise ValidationError(f"chunk holds {len(data)} bytes, not {chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValidationError("chunk CRC mismatch (corrupt chunk)")
    return data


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
