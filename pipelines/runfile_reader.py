"""Fast reading of lsctl MCAP run files: summary, metadata and the ``/batch`` samples.

The footer, the summary section (schemas, channels, chunk indexes, metadata
indexes), the metadata records, and only the chunks that hold ``/batch`` or
``/events`` are read (MCAP spec, mcap.dev/spec). Any malformed input raises
:class:`common.errors.ValidationError` (or a ``struct`` / ``zstd`` / ``mcap``
error, which the loader wraps).

What the ``mcap`` package does here, and what is ours (CPU-time medians of a
20-minute 1 kHz run, 131 MB, 1.2 M samples, 2,825 chunks, on this machine):
schemas, channels, metadata indexes, metadata and chunk records are read by
``mcap.records`` (``Schema.read`` ... ``Chunk.read``), at 0.8-0.9x the time of
the former struct code. Three things stay ours:

- The chunk indexes (thousands in a long run) are unpacked in place, only the
  fields used: ``McapReader.get_summary``, which builds every record through a
  stream, takes 2.2x as long (7.4 against 16.2 ms).
- The walk over a decompressed chunk's records, which picks out ``/batch`` and
  ``/events`` by channel id without building the others: ``iter_messages``
  builds a ``Message`` for each record, the per-tick ``/samples`` ones too, and
  takes 1.4x as long (CPU 402 against 569 ms; wall 0.92 against 1.29 s). The
  threshold for keeping hand code was 1.5x, but this is the whole of a run's load,
  whose target (bench mcap_load, one hour in <= 2 s) and benchmark results are
  to stay as they are.
- Decompression and the CRC check, the same zstandard/lz4/crc32 calls as
  ``stream_reader.get_chunk_data_stream``, written out: that function returns a
  stream whose bytes cost one more copy to take back out (1.25x the CPU time of a
  load).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO

import numpy as np
import pandas as pd
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Metadata, MetadataIndex, Schema
from mcap.writer import MCAP0_MAGIC

from common import runformat as rf
from common.errors import ValidationError
from common.wire import BATCH_MAGIC, SAMPLE_DTYPE, SAMPLE_FIELDS, WIRE_VERSION

__all__ = ["Summary", "read_batches", "read_metadata", "read_summary"]

_MAGIC = MCAP0_MAGIC
_RECORD = struct.Struct("<BQ")
_FOOTER = struct.Struct("<QQI")  # summary start, summary offset start, summary crc
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")  # start, end, offset, length, len(offsets map)
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_MESSAGE_HEAD = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_GROUP = 16  # chunks read and decompressed per pool task (~1.3 MB of /batch samples)
# mcap's opcodes, as plain ints for the per-record loops
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL = int(Opcode.FOOTER), int(Opcode.SCHEMA), int(Opcode.CHANNEL)
_OP_MESSAGE, _OP_CHUNK_INDEX = int(Opcode.MESSAGE), int(Opcode.CHUNK_INDEX)
_OP_METADATA, _OP_METADATA_INDEX = int(Opcode.METADATA), int(Opcode.METADATA_INDEX)
_BATCH_HEADER = struct.Struct("<4sHI")  # as common.wire.encode_batch


@dataclass(frozen=True)
class SchemaRef:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRef:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


@dataclass(frozen=True)
class ChunkRef:
    chunk_start_offset: int
    chunk_length: int
    message_start_time: int
    message_index_offsets: dict[int, int]
    uncompressed_size: int


@dataclass
class Summary:
    """What the summary section of a run file says (the fields the loaders use)."""

    schemas: dict[int, SchemaRef] = field(default_factory=dict)
    channels: dict[int, ChannelRef] = field(default_factory=dict)
    chunk_indexes: list[ChunkRef] = field(default_factory=list)
    metadata_indexes: list[tuple[int, int, str]] = field(default_factory=list)


def read_summary(f) -> Summary:
    """Parse the footer and summary section of an open MCAP file.

    Raises
    ------
    ValidationError
        No MCAP magic at either end, no footer (a truncated file) or no summary.
    """
    fd = f.fileno()
    size = os.fstat(fd).st_size
    tail_len = _RECORD.size + _FOOTER.size + len(_MAGIC)
    if size < len(_MAGIC) + tail_len or os.pread(fd, len(_MAGIC), 0) != _MAGIC:
        raise ValidationError("not an MCAP file (no MCAP magic at the start)")
    tail = os.pread(fd, tail_len, size - tail_len)
    opcode, length = _RECORD.unpack_from(tail, 0)
    if tail[-len(_MAGIC) :] != _MAGIC or opcode != _OP_FOOTER or length != _FOOTER.size:
        raise ValidationError("no MCAP footer at the end: the file is truncated")
    summary_start, _offsets_start, _crc = _FOOTER.unpack_from(tail, _RECORD.size)
    if summary_start == 0:
        raise ValidationError("MCAP file has no summary section")
    end = size - tail_len
    if not len(_MAGIC) <= summary_start <= end:
        raise ValidationError(f"summary start {summary_start} lies outside the file")
    data = memoryview(os.pread(fd, end - summary_start, summary_start))
    out = Summary()
    pos = 0
    while pos < len(data):
        opcode, length = _RECORD.unpack_from(data, pos)
        pos += _RECORD.size
        body = data[pos : pos + length]
        if len(body) != length:
            raise ValidationError("summary record runs past the footer")
        pos += length
        if opcode == _OP_SCHEMA:
            schema = Schema.read(_stream(body))
            out.schemas[schema.id] = SchemaRef(
                schema.id, schema.name, schema.encoding, bytes(schema.data)
            )
        elif opcode == _OP_CHANNEL:
            ch = Channel.read(_stream(body))
            out.channels[ch.id] = ChannelRef(ch.id, ch.schema_id, ch.topic, ch.message_encoding)
        elif opcode == _OP_CHUNK_INDEX:
            # Thousands of these in a long run: the fields used, unpacked in place
            # (ChunkIndex.read builds each field through a stream; module docstring).
            t0, _t1, offset, chunk_len, map_len = _CHUNK_INDEX_HEAD.unpack_from(body, 0)
            at = _CHUNK_INDEX_HEAD.size
            offsets = {cid: off for cid, off in struct.iter_unpack("<HQ", body[at : at + map_len])}
            at += map_len + 8  # message index length
            (compression_len,) = _U32.unpack_from(body, at)
            _compressed, uncompressed = struct.unpack_from("<QQ", body, at + 4 + compression_len)
            out.chunk_indexes.append(ChunkRef(offset, chunk_len, t0, offsets, uncompressed))
        elif opcode == _OP_METADATA_INDEX:
            index = MetadataIndex.read(_stream(body))
            out.metadata_indexes.append((index.offset, index.length, index.name))
    return out


def read_metadata(f, summary: Summary) -> dict[str, dict[str, str]]:
    """Every metadata record, by name (a later record of the same name wins)."""
    out: dict[str, dict[str, str]] = {}
    fd = f.fileno()
    for offset, length, name in summary.metadata_indexes:
        raw = memoryview(os.pread(fd, length, offset))
        if len(raw) != length or raw[0] != _OP_METADATA:
            raise ValidationError(f"no metadata record {name!r} at byte {offset}")
        record = Metadata.read(_stream(raw[_RECORD.size :]))
        out[record.name] = dict(record.metadata)
    return out


def _stream(body: memoryview) -> ReadDataStream:
    """A record's body as mcap's readers take it."""
    return ReadDataStream(BytesIO(body))


def read_batches(f, summary: Summary) -> tuple[pd.DataFrame, list[dict]]:
    """Samples of every ``/batch`` message, read chunk by chunk.

    Only the chunks whose message index names ``/batch`` or ``/events`` are read;
    groups of chunks are read (``os.pread``) and decompressed on a small thread
    pool (zstd and crc32 release the GIL). The payload bodies of a group are
    joined, decoded by one ``np.frombuffer`` and written, while still in cache,
    straight into the final column arrays (sized from the chunks' uncompressed
    sizes, an upper bound, and trimmed at the end).
    """
    from concurrent.futures import ThreadPoolExecutor

    ids = {ch.id: ch.topic for ch in summary.channels.values()}
    batch_id = next(i for i, topic in ids.items() if topic == rf.TOPIC_BATCH)
    event_ids = {i for i, topic in ids.items() if topic == rf.TOPIC_EVENTS}
    wanted = {batch_id, *event_ids}
    chunks = [
        index
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        if not index.message_index_offsets or wanted & set(index.message_index_offsets)
    ]
    capacity = sum(c.uncompressed_size for c in chunks) // SAMPLE_DTYPE.itemsize
    out = _Columns(capacity)
    events: list[dict] = []
    bodies: list[memoryview] = []
    pending_bytes = 0
    groups = [chunks[i : i + _GROUP] for i in range(0, len(chunks), _GROUP)]
    with ThreadPoolExecutor(max_workers=2) as pool:
        for datas in _prefetched(pool, f.fileno(), groups):
            for data in datas:
                for channel_id, body in _messages(data, wanted):
                    if channel_id == batch_id:
                        _check_batch(body, out.count + pending_bytes // SAMPLE_DTYPE.itemsize)
                        bodies.append(body[_BATCH_HEADER.size :])
                        pending_bytes += len(body) - _BATCH_HEADER.size
                    else:
                        events.append(json.loads(bytes(body)))
            out.extend(bodies)
            bodies, pending_bytes = [], 0
    if out.count == 0:
        return pd.DataFrame(
            {n: pd.Series(dtype=SAMPLE_DTYPE.fields[n][0]) for n in SAMPLE_FIELDS}
        ), events
    return out.frame(), events


class _Columns:
    """Final column arrays (one contiguous array per field), filled block by block."""

    def __init__(self, capacity: int) -> None:
        self.columns = {
            n: np.empty(capacity, dtype=SAMPLE_DTYPE.fields[n][0]) for n in SAMPLE_FIELDS
        }
        self.count = 0

    def extend(self, bodies: list[memoryview]) -> None:
        if not bodies:
            return
        samples = np.frombuffer(b"".join(bodies), dtype=SAMPLE_DTYPE)
        start, stop = self.count, self.count + len(samples)
        if stop > len(self.columns["seq"]):
            raise ValidationError("more samples than the chunks' sizes allow (corrupt index)")
        for name, column in self.columns.items():
            column[start:stop] = samples[name]
        self.count = stop

    def frame(self) -> pd.DataFrame:
        # copy=False keeps each column as its own block: no consolidation copy.
        return pd.DataFrame({n: c[: self.count] for n, c in self.columns.items()}, copy=False)


def _prefetched(pool, fd: int, groups, depth: int = 4):
    """Decompressed chunk groups in file order, at most ``depth`` groups in flight."""
    from collections import deque

    pending: deque = deque()
    for group in groups:
        pending.append(pool.submit(_read_group, fd, group))
        if len(pending) >= depth:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def _read_group(fd: int, group) -> list[memoryview]:
    out = []
    for index in group:
        raw = os.pread(fd, index.chunk_length, index.chunk_start_offset)
        if len(raw) != index.chunk_length:
            raise ValidationError(f"chunk at byte {index.chunk_start_offset} is truncated")
        out.append(_decompress((index.chunk_start_offset, raw)))
    return out


def _decompress(item: tuple[int, bytes]) -> memoryview:
    """The decompressed records of one chunk record, its size and CRC checked.

    The chunk record is parsed by ``mcap.records.Chunk.read``; decompression and the
    CRC check are ``get_chunk_data_stream``'s, written out (module docstring). zstd
    and crc32 release the GIL, so the pool's two threads decompress side by side.
    """
    offset, raw = item
    opcode, length = _RECORD.unpack_from(raw, 0)
    if opcode != Opcode.CHUNK or _RECORD.size + length > len(raw):
        raise ValidationError(f"no chunk record at byte {offset}")
    try:
        chunk = Chunk.read(ReadDataStream(BytesIO(memoryview(raw)[_RECORD.size :])))
    except EndOfFile as err:
        raise ValidationError(f"chunk record at byte {offset} is cut short") from err
    size, body = chunk.uncompressed_size, chunk.data
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(body, max_output_size=size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(body)
    elif chunk.compression == "":
        data = body
    else:
        raise ValidationError(f"chunk compression {chunk.compression!r} is not supported")
    crc = chunk.uncompressed_crc
    if len(data) != size or (crc != 0 and zlib.crc32(data) != crc):
        raise ValidationError(f"chunk at byte {offset} fails its CRC / size check (corrupt)")
    return memoryview(data)


def _messages(data: memoryview, wanted: set[int]):
    """``(channel_id, data)`` of each message record of a chunk on a wanted channel."""
    pos, end = 0, len(data)
    while pos < end:
        opcode, length = _RECORD.unpack_from(data, pos)
        pos += _RECORD.size
        if pos + length > end:
            raise ValidationError("chunk record runs past the end of its chunk")
        if opcode == _OP_MESSAGE:
            (channel_id,) = _U16.unpack_from(data, pos)
            if channel_id in wanted:
                yield channel_id, data[pos + _MESSAGE_HEAD : pos + length]
        pos += length


def _check_batch(body: memoryview, before: int) -> int:
    """Sample count of one /batch payload, its header and length checked."""
    if len(body) < _BATCH_HEADER.size:
        raise ValidationError(f"/batch message after sample {before} is shorter than its header")
    magic, version, count = _BATCH_HEADER.unpack_from(body, 0)
    if magic != BATCH_MAGIC or version > WIRE_VERSION:
        raise ValidationError(
            f"/batch message after sample {before} has magic {magic!r} version {version}"
        )
    if len(body) != _BATCH_HEADER.size + count * SAMPLE_DTYPE.itemsize:
        raise ValidationError(
            f"/batch message after sample {before}: {count} samples but {len(body)} bytes"
        )
    return count
