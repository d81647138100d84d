"""Many MCAP messages of one channel added to an open ``mcap.writer.Writer`` at once.

``Writer.add_message`` builds each Message record field by field in Python; a
run's ``/samples`` channel adds 1000 of them per simulated second.
:func:`add_messages` builds the records of a whole batch with numpy (MCAP record:
opcode u8, length u64; Message: channel_id u16, sequence u32, log_time u64,
publish_time u64, data) and appends them to the writer's chunk in one write,
updating the chunk's message index and the file's statistics exactly as
``add_message`` does, so the file written is byte for byte the one the
per-message path writes (tested).

Why this stays by hand: the ``mcap`` package has no call that adds many messages
at once. Adding a recorder's batches of 50 ``/samples`` messages one
``add_message`` at a time (:func:`add_messages_each`, the same payloads) took
1.9x the CPU time of :func:`add_messages` (66 against 34 ms for 10,000 messages
into a zstd writer, medians of 7, interleaved) and 2.1-3.6x the wall time on
this machine. Everything else is the package's: the writer, its chunks,
compression, summary and footer, the opcodes, and the message index records'
framing (``RecordBuilder``).

The writer's chunk state is private to ``mcap`` (checked for ``mcap`` 1.x); if
it is not found, :func:`add_messages` falls back to ``add_message`` per message.

:class:`LevelWriter` is the package's ``Writer`` with zstd chunks compressed at a
level of the caller's choice through one reused ``ZstdCompressor`` (the package
calls ``zstandard.compress`` at its default level 3, building a compressor per
chunk). zstd dominates a virtual-clock run's recording: level 3 took 37 % of the
recorder's CPU time (py-spy, the seed's shaped move); on that move's chunks, level 1
compressed in 0.34-0.58x the time of level 3, at 1.85 against 2.08 times smaller.
At level 3 the file is byte for byte ``Writer``'s (tested).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

__all__ = [
    "DEFAULT_ZSTD_LEVEL",
    "MESSAGE_HEADER_BYTES",
    "LevelWriter",
    "add_messages",
    "add_messages_each",
    "message_records",
]

#: The zstd level of the ``mcap`` package's writer (``zstandard.compress``'s default).
DEFAULT_ZSTD_LEVEL = 3

#: Bytes of a Message record before its data: opcode, record length, channel id,
#: sequence, log time, publish time.
MESSAGE_HEADER_BYTES = 1 + 8 + 2 + 4 + 8 + 8
_HEADER_DTYPE = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel_id", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
    ]
)
assert _HEADER_DTYPE.itemsize == MESSAGE_HEADER_BYTES


def message_records(
    channel_id: int,
    first_sequence: int,
    log_times_ns: np.ndarray,
    data: Sequence[bytes] | np.ndarray,
) -> tuple[bytes, np.ndarray]:
    """The MCAP Message records of ``data`` (publish time = log time), concatenated.

    Parameters
    ----------
    channel_id : int
        Channel of every message.
    first_sequence : int
        Sequence number of the first message; the next ones count up (mod 2**32).
    log_times_ns : ndarray of int
        Log time [ns] of each message (also its publish time), >= 0.
    data : sequence of bytes, or ndarray
        Message payloads, one per log time: bytes each, or the rows of a
        structured array (each row's bytes one payload, e.g.
        :func:`common.sample_pb.encode_payloads`): then the records are one
        array, built with no Python per message.

    Returns
    -------
    records : bytes
        The records back to back.
    record_bytes : ndarray of int64
        Length [bytes] of each record, header included.
    """
    n = len(data)
    if len(log_times_ns) != n:
        raise ValueError(f"{len(log_times_ns)} log times for {n} messages")
    h = MESSAGE_HEADER_BYTES
    fixed = isinstance(data, np.ndarray)
    head = np.empty(n, dtype=_HEADER_DTYPE)
    if fixed:
        data_bytes = np.full(n, data.dtype.itemsize, dtype=np.int64)
    else:
        data_bytes = np.fromiter(map(len, data), dtype=np.int64, count=n)
    head["opcode"] = int(Opcode.MESSAGE)
    head["length"] = data_bytes + (h - 9)
    head["channel_id"] = channel_id
    head["sequence"] = (first_sequence + np.arange(n, dtype=np.uint64)) & 0xFFFFFFFF
    times = np.asarray(log_times_ns, dtype=np.int64).astype(np.uint64)
    head["log_time"] = times
    head["publish_time"] = times
    if fixed:
        # Headers and payloads side by side as bytes: two block copies (a structured
        # array of header and payload fields took twice as long, field by field).
        size = data.dtype.itemsize
        out = np.empty((n, h + size), dtype=np.uint8)
        out[:, :h] = head.view(np.uint8).reshape(n, h)
        out[:, h:] = np.ascontiguousarray(data).view(np.uint8).reshape(n, size)
        return out.tobytes(), data_bytes + h
    raw = head.tobytes()
    parts: list[bytes] = [b""] * (2 * n)
    parts[0::2] = [raw[i : i + h] for i in range(0, n * h, h)]
    parts[1::2] = data
    return b"".join(parts), data_bytes + h


def add_messages_each(
    writer: Writer,
    channel_id: int,
    first_sequence: int,
    log_times_ns: Sequence[int],
    data: Sequence[bytes],
) -> None:
    """Reference path: one ``Writer.add_message`` per message (what :func:`add_messages` does)."""
    for k, (log_ns, payload) in enumerate(zip(log_times_ns, data, strict=True)):
        writer.add_message(
            channel_id,
            log_time=int(log_ns),
            data=payload,
            publish_time=int(log_ns),
            sequence=(first_sequence + k) & 0xFFFFFFFF,
        )


def add_messages(
    writer: Writer,
    channel_id: int,
    first_sequence: int,
    log_times_ns: np.ndarray,
    data: Sequence[bytes] | np.ndarray,
) -> None:
    """Add messages to the writer's open chunk as ``add_message`` would, in one write.

    Parameters
    ----------
    writer : mcap.writer.Writer
        A started, chunked writer.
    channel_id : int
        Registered channel of every message.
    first_sequence : int
        Sequence number of the first message; the next ones count up.
    log_times_ns : ndarray of int
        Log time [ns] of each message (also its publish time), >= 0.
    data : sequence of bytes, or ndarray
        Message payloads (as :func:`message_records` takes them).

    Notes
    -----
    A chunk is closed after the message that takes it past the writer's
    ``chunk_size``, as ``add_message`` does.
    """
    n = len(data)
    if n == 0:
        return
    state = _writer_state(writer)
    if state is None:
        if isinstance(data, np.ndarray):
            data = [row.tobytes() for row in data]
        add_messages_each(writer, channel_id, first_sequence, np.asarray(log_times_ns), data)
        return
    builder, stats, chunk_size, finalize = state
    times = np.asarray(log_times_ns, dtype=np.int64)
    records, record_bytes = message_records(channel_id, first_sequence, times, data)
    ends = np.cumsum(record_bytes)
    done = 0  # messages appended
    done_bytes = 0
    while done < n:
        base = builder.count
        # The first message after which the chunk is past chunk_size closes it.
        over = np.flatnonzero(base + (ends[done:] - done_bytes) > chunk_size)
        stop = n if over.size == 0 else done + int(over[0]) + 1
        stop_bytes = int(ends[stop - 1])
        part_times = times[done:stop]
        offsets = base + np.concatenate(([0], ends[done : stop - 1] - done_bytes))
        _note_messages(builder, stats, channel_id, part_times, offsets)
        builder.record_writer.write(records[done_bytes:stop_bytes])
        done, done_bytes = stop, stop_bytes
        if builder.count > chunk_size:
            finalize()


class _PackedMessageIndex(MessageIndex):
    """A MessageIndex whose entries are kept as arrays and written in one piece.

    Entries added one at a time (``records``, by ``add_message``) are merged in by
    their offset, which is the order they were added in.
    """

    def __init__(self, channel_id: int) -> None:
        super().__init__(channel_id=channel_id, records=[])
        self.packed: list[np.ndarray] = []  # (k, 2) uint64: log time, offset

    def write(self, stream) -> None:
        parts = list(self.packed)
        if self.records:
            parts.append(np.asarray(self.records, dtype=np.uint64).reshape(-1, 2))
        entries = np.concatenate(parts) if parts else np.empty((0, 2), np.uint64)
        if len(parts) > 1:
            entries = entries[np.argsort(entries[:, 1], kind="stable")]
        body = entries.astype("<u8").tobytes()
        # MessageIndex.write's framing, with the entries written in one piece
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(body))
        stream.write(body)
        stream.finish_record()


def _note_messages(builder, stats, channel_id: int, times: np.ndarray, offsets: np.ndarray) -> None:
    """Message index entries, chunk time range and file statistics of appended messages."""
    t_min, t_max = int(times.min()), int(times.max())
    if builder.num_messages == 0:
        builder.message_start_time = t_min
    else:
        builder.message_start_time = min(builder.message_start_time, t_min)
    builder.message_end_time = max(builder.message_end_time, t_max)
    index = builder.message_indices.get(channel_id)
    entries = np.stack([times.astype(np.uint64), offsets.astype(np.uint64)], axis=1)
    if isinstance(index, _PackedMessageIndex):
        index.packed.append(entries)
    elif index:  # started by add_message: keep its kind
        index.records.extend(map(tuple, entries.tolist()))
    else:
        index = builder.message_indices[channel_id] = _PackedMessageIndex(channel_id)
        index.packed.append(entries)
    builder.num_messages += len(times)
    if stats.message_count == 0:
        stats.message_start_time = t_min
    else:
        stats.message_start_time = min(stats.message_start_time, t_min)
    stats.message_end_time = max(stats.message_end_time, t_max)
    stats.channel_message_counts[channel_id] += len(times)
    stats.message_count += len(times)


def _writer_state(writer: Writer):
    """``(chunk builder, statistics, chunk_size, finalize_chunk)`` of a chunked writer, or None."""
    builder = getattr(writer, "_Writer__chunk_builder", None)
    stats = getattr(writer, "_Writer__statistics", None)
    chunk_size = getattr(writer, "_Writer__chunk_size", None)
    finalize = getattr(writer, "_Writer__finalize_chunk", None)
    if builder is None or stats is None or chunk_size is None or finalize is None:
        return None
    needed = ("record_writer", "message_indices", "num_messages", "message_start_time")
    if not all(hasattr(builder, name) for name in needed):
        return None
    if not hasattr(stats, "channel_message_counts"):
        return None
    return builder, stats, int(chunk_size), finalize


# The private attributes of mcap 1.x's Writer that LevelWriter's chunk closing uses.
_CHUNK_STATE = (
    "chunk_builder",
    "statistics",
    "enable_crcs",
    "record_builder",
    "stream",
    "index_types",
    "chunk_indices",
)


class LevelWriter(Writer):
    """An ``mcap.writer.Writer`` with zstd chunks at compression level ``zstd_level``.

    Parameters
    ----------
    output : file-like
        As ``Writer``'s.
    zstd_level : int
        zstd compression level of every chunk (negative: zstd's fast levels).
    **kwargs
        ``Writer``'s other parameters (``compression`` is zstd).

    Notes
    -----
    A chunk is closed exactly as ``Writer`` closes it (the same records in the same
    order: Chunk, then its Message Index records), only its data compressed with a
    ``zstandard.ZstdCompressor(level=zstd_level)`` made once. If the package's chunk
    state is not where mcap 1.x keeps it, the package's own closing is used (level 3).
    """

    def __init__(self, output, *, zstd_level: int = DEFAULT_ZSTD_LEVEL, **kwargs) -> None:
        super().__init__(output, compression=CompressionType.ZSTD, **kwargs)
        self.zstd_level = int(zstd_level)
        self._zstd = zstandard.ZstdCompressor(level=self.zstd_level)
        self._own_chunks = all(hasattr(self, f"_Writer__{name}") for name in _CHUNK_STATE) and (
            hasattr(self, "_Writer__flush")
        )

    def _Writer__finalize_chunk(self) -> None:  # noqa: N802 - overrides Writer.__finalize_chunk
        if not self._own_chunks:
            super()._Writer__finalize_chunk()
            return
        builder = self._Writer__chunk_builder
        if not builder or builder.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1
        chunk_data = builder.end()
        compressed = self._zstd.compress(chunk_data)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=builder.message_start_time,
            message_end_time=builder.message_end_time,
            uncompressed_crc=zlib.crc32(chunk_data) if self._Writer__enable_crcs else 0,
            uncompressed_size=len(chunk_data),
        )
        records = self._Writer__record_builder
        stream = self._Writer__stream
        self._Writer__flush()
        chunk_start = stream.tell()
        chunk.write(records)
        chunk_index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=chunk_start,
            chunk_length=records.count,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(compressed),
            uncompressed_size=chunk.uncompressed_size,
        )
        self._Writer__flush()
        index_start = stream.tell()
        if self._Writer__index_types & IndexType.MESSAGE:
            for channel_id, index in builder.message_indices.items():
                chunk_index.message_index_offsets[channel_id] = index_start + records.count
                index.write(records)
        chunk_index.message_index_length = records.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(chunk_index)
        builder.reset()
