"""The protobuf form of a sample (``/samples``), against the protobuf runtime itself.

Reference: ``google.protobuf`` (upb), given only :func:`common.sample_pb.descriptor_set`
(the schema bytes Foxglove gets from the MCAP file), serializes and parses the messages.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from google.protobuf import descriptor_pb2

from common import sample_pb
from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS
from tests._runfiles import make_samples


def _runtime_bytes(row: tuple) -> bytes:
    msg = sample_pb.message_class()()
    for name, value in zip(SAMPLE_FIELDS, row, strict=True):
        setattr(msg, name, value)
    return msg.SerializeToString()


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_schema_describes_every_sample_field_in_order_with_its_width():
    fds = descriptor_pb2.FileDescriptorSet.FromString(sample_pb.descriptor_set())
    (file,) = fds.file
    (msg,) = file.message_type
    assert f"{file.package}.{msg.name}" == sample_pb.MESSAGE_NAME == "lsctl.Sample"
    assert [f.name for f in msg.field] == list(SAMPLE_FIELDS)
    assert [f.number for f in msg.field] == list(range(1, len(SAMPLE_FIELDS) + 1))
    t = descriptor_pb2.FieldDescriptorProto
    want = {"<u8": t.TYPE_FIXED64, "<f8": t.TYPE_DOUBLE, "<f4": t.TYPE_FLOAT, "<u4": t.TYPE_FIXED32}
    assert [f.type for f in msg.field] == [
        want[SAMPLE_DTYPE.fields[name][0].str] for name in SAMPLE_FIELDS
    ]
    # 13 one-byte tags + 10 eight-byte + 3 four-byte values
    assert sample_pb.PAYLOAD_BYTES == 13 + 10 * 8 + 3 * 4 == 105


def test_encoding_equals_the_protobuf_runtime_byte_for_byte():
    samples = make_samples(400, seed=5)  # NaN, Inf, many decades, float32 fields
    samples["seq"][-1] = 2**64 - 1
    samples["flags"][-1] = 2**32 - 1
    samples["u_v"][1] = -0.0
    payloads = sample_pb.encode_payloads(samples)
    for row, payload in zip(samples.tolist(), payloads, strict=True):
        assert payload.tobytes() == _runtime_bytes(row)


def test_the_protobuf_runtime_parses_every_value_back_bit_exact():
    samples = make_samples(300, seed=6)
    cls = sample_pb.message_class()
    for k, payload in enumerate(sample_pb.encode_payloads(samples)):
        msg = cls.FromString(payload.tobytes())
        for name in SAMPLE_FIELDS:
            want = samples[name][k]
            got = np.array(getattr(msg, name), dtype=want.dtype)
            assert got.tobytes() == want.tobytes(), (k, name)


def test_decode_round_trips_bit_exact():
    samples = make_samples(1000, seed=7)
    payloads = [row.tobytes() for row in sample_pb.encode_payloads(samples)]
    assert _same_bits(sample_pb.decode_payloads(payloads), samples)
    assert len(sample_pb.decode_payloads([])) == 0


def test_decode_takes_other_valid_forms_through_the_runtime():
    """Another writer may skip fields (proto2: absent reads as 0) or order them differently."""
    cls = sample_pb.message_class()
    sparse = cls(seq=5, t_s=0.25, base_m=-1.5).SerializeToString()
    reordered = cls(flags=3).SerializeToString() + cls(t_s=2.0, seq=9).SerializeToString()
    got = sample_pb.decode_payloads([sparse, reordered])
    assert got["seq"].tolist() == [5, 9]
    assert got["t_s"].tolist() == [0.25, 2.0]
    assert got["base_m"].tolist() == [-1.5, 0.0]
    assert got["flags"].tolist() == [0, 3]
    assert not math.isnan(got["u_v"][0])


def test_decode_refuses_bytes_that_are_not_a_sample():
    good = sample_pb.encode_payloads(make_samples(2))[0].tobytes()
    with pytest.raises(ValueError, match=r"message 1 is not an lsctl\.Sample"):
        sample_pb.decode_payloads([good, good[:50]])  # truncated in a fixed64
    wrong_tag = bytes([0x0A]) + good[1:]  # field 1 as length-delimited
    with pytest.raises(ValueError, match="message 0"):
        sample_pb.decode_payloads([wrong_tag])
