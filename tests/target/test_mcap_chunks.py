"""Bulk /samples messages: the same file, byte for byte, as one ``Writer.add_message`` each.

Reference: ``mcap.writer.Writer.add_message`` (the library's own record builder)
writing the same messages, and ``mcap.reader`` reading them back.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from common import sample_pb
from target.runfiles import chunks
from target.runfiles.recorder import Recorder
from tests._runfiles import METADATA, make_samples

ORIGIN_NS = 1_700_000_000_000_000_000


def _payloads(n: int, seed: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [
        b'{"v":%r}' % float(x) * int(k)
        for x, k in zip(rng.standard_normal(n), rng.integers(1, 9, n), strict=True)
    ]


def _write(add, *, chunk_size: int) -> bytes:
    """Two channels; /a gets single messages and batches, /b batches between them."""
    out = io.BytesIO()
    w = Writer(out, compression=CompressionType.ZSTD, chunk_size=chunk_size)
    w.start(profile="p", library="t")
    sid = w.register_schema("s", "jsonschema", b"{}")
    a = w.register_channel("/a", "json", sid)
    b = w.register_channel("/b", "json", sid)
    w.add_message(a, log_time=ORIGIN_NS - 5, data=b"{}", publish_time=ORIGIN_NS - 5, sequence=9)
    seq = 0
    for k in range(6):
        n = 40 + 17 * k
        times = ORIGIN_NS + np.arange(n, dtype=np.int64) * 1_000_000 + k * 10**9
        add(w, b if k % 3 else a, seq, times[::-1] if k == 4 else times, _payloads(n, k))
        seq += n
        if k == 2:
            w.flush()
    w.finish()
    return out.getvalue()


@pytest.mark.parametrize("chunk_size", [4 * 1024 * 1024, 3000])
def test_bulk_file_is_byte_identical_to_add_message_each(chunk_size):
    """Also when chunks fill mid-batch (3000 B) and log times run backwards."""
    want = _write(chunks.add_messages_each, chunk_size=chunk_size)
    got = _write(chunks.add_messages, chunk_size=chunk_size)
    assert got == want
    messages = [
        (c.topic, m.sequence, m.log_time, m.publish_time, m.data)
        for _, c, m in make_reader(io.BytesIO(got)).iter_messages(log_time_order=False)
    ]
    assert len(messages) == 1 + sum(40 + 17 * k for k in range(6))
    summary = make_reader(io.BytesIO(got)).get_summary()
    assert summary.statistics.message_count == len(messages)
    if chunk_size == 3000:
        assert summary.statistics.chunk_count > 10


def test_message_records_layout_matches_the_library():
    """One record = opcode, length u64, channel u16, sequence u32, log and publish u64, data."""
    times = np.array([5, 2**40], dtype=np.int64)
    records, lengths = chunks.message_records(3, 2**32 - 1, times, [b"xy", b""])
    from mcap.data_stream import RecordBuilder
    from mcap.records import Message

    ref = RecordBuilder()
    Message(channel_id=3, log_time=5, data=b"xy", publish_time=5, sequence=2**32 - 1).write(ref)
    Message(channel_id=3, log_time=2**40, data=b"", publish_time=2**40, sequence=0).write(ref)
    assert records == ref.end()
    assert lengths.tolist() == [31 + 2, 31]


def test_without_the_writer_internals_it_falls_back_to_add_message():
    class Plain:
        def __init__(self):
            self.calls = []

        def add_message(self, *args, **kwargs):
            self.calls.append((args, kwargs))

    plain = Plain()
    chunks.add_messages(plain, 1, 7, np.array([1, 2]), [b"a", b"b"])
    assert [c[1]["sequence"] for c in plain.calls] == [7, 8]


def _read(path):
    with open(path, "rb") as f:
        return [
            (c.topic, m.sequence, m.log_time, m.publish_time, m.data)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def test_recorder_file_is_byte_identical_to_the_per_message_recorder(tmp_path):
    """The straightforward path as reference: the protobuf runtime's SerializeToString and
    one ``Writer.add_message`` per /samples message. Same file, byte for byte."""
    samples = make_samples(2500)  # NaN/Inf values, float32 fields, many decades
    files = []
    for per_message in (True, False):
        run_dir = tmp_path / str(per_message)
        with Recorder(run_dir, fsync=False, _per_message=per_message) as rec:
            rec.start_run("r-bulk", METADATA, time_origin_ns=ORIGIN_NS)
            rec.event({"t_s": 0.5, "type": "move_start"})
            for i in range(0, len(samples), 70):
                rec.write(samples[i : i + 70])
            rec.finish_run()
        files.append(run_dir / "r-bulk.mcap")
    old, new = (_read(path) for path in files)
    assert len(old) == len(new) > len(samples)
    assert sum(1 for m in new if m[0] == "/samples") == len(samples)
    assert old == new  # message by message first: a readable diff if this fails
    assert files[0].read_bytes() == files[1].read_bytes()


def test_fixed_size_payload_array_gives_the_same_file_as_bytes_each():
    """Rows of a structured array (``common.sample_pb``) as payloads, also across chunks."""
    samples = make_samples(900, seed=4)
    payloads = sample_pb.encode_payloads(samples)
    times = ORIGIN_NS + np.arange(len(samples), dtype=np.int64) * 1_000_000
    files = []
    for add, data in (
        (chunks.add_messages_each, [row.tobytes() for row in payloads]),
        (chunks.add_messages, payloads),
    ):
        out = io.BytesIO()
        w = Writer(out, compression=CompressionType.ZSTD, chunk_size=20_000)
        w.start(profile="p", library="t")
        ch = w.register_channel("/s", "protobuf", w.register_schema("s", "protobuf", b""))
        add(w, ch, 3, times[:500], data[:500])
        add(w, ch, 503, times[500:], data[500:])
        w.finish()
        files.append(out.getvalue())
    assert files[0] == files[1]
    with io.BytesIO(files[1]) as f:
        summary = make_reader(f).get_summary()
        assert len(summary.chunk_indexes) > 3  # chunks filled mid-batch
        got = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert got == [row.tobytes() for row in payloads]


def _write_level(writer_cls, **kwargs) -> bytes:
    """A file of single messages and bulk batches over several chunks, CRCs on."""
    samples = make_samples(1200, seed=5)
    payloads = sample_pb.encode_payloads(samples)
    times = ORIGIN_NS + np.arange(len(samples), dtype=np.int64) * 1_000_000
    out = io.BytesIO()
    w = writer_cls(out, chunk_size=30_000, enable_data_crcs=True, **kwargs)
    w.start(profile="p", library="t")
    ch = w.register_channel("/s", "protobuf", w.register_schema("s", "protobuf", b""))
    w.add_message(ch, log_time=ORIGIN_NS, data=b"first", publish_time=ORIGIN_NS, sequence=0)
    chunks.add_messages(w, ch, 1, times[:700], payloads[:700])
    w.flush()
    chunks.add_messages(w, ch, 701, times[700:], payloads[700:])
    w.finish()
    return out.getvalue()


def test_level_writer_at_level_3_writes_the_library_writers_file():
    """The reference is mcap's own Writer (zstd at zstandard.compress's default level 3)."""
    want = _write_level(Writer, compression=CompressionType.ZSTD)
    assert _write_level(chunks.LevelWriter, zstd_level=chunks.DEFAULT_ZSTD_LEVEL) == want


@pytest.mark.parametrize("level", [1, -1, 9])
def test_level_writer_files_read_back_with_the_library_reader(level):
    """Another level: other compressed bytes, the same messages; chunk CRCs checked."""
    want = _write_level(Writer, compression=CompressionType.ZSTD)
    got = _write_level(chunks.LevelWriter, zstd_level=level)
    assert got != want

    def messages(data):
        reader = make_reader(io.BytesIO(data), validate_crcs=True)
        return [(m.sequence, m.log_time, m.data) for _, _, m in reader.iter_messages()]

    assert messages(got) == messages(want)
    summary = make_reader(io.BytesIO(got)).get_summary()
    assert summary.statistics.chunk_count > 3
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
