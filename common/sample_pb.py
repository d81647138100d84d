"""The protobuf form of one sample: the ``/samples`` channel of a run (Foxglove plots it).

Message ``lsctl.Sample`` (proto2) has one field per :data:`common.wire.SAMPLE_FIELDS`
entry, numbered from 1 in that order, each of a fixed-width type: ``fixed64``
for ``seq``, ``double`` for the float64 fields, ``float`` for ``tet_us`` and
``late_us``, ``fixed32`` for ``flags``. With every field set, protobuf's
encoding of a sample is always the same 105 bytes: a one-byte tag, then the
value little-endian, per field, in field order. So a whole batch is encoded (and
decoded) as one numpy structured array (:data:`PAYLOAD_DTYPE`) with no Python
per sample; the bytes equal the protobuf runtime's ``SerializeToString()``
(tested), and any protobuf reader (Foxglove, ``mcap-protobuf-support``) parses
them with the schema from :func:`descriptor_set`.

Unlike JSON, protobuf keeps NaN and ±Inf as they are.

numpy only at import; :func:`descriptor_set` and :func:`message_class` import
``google.protobuf`` when first called.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from common.runformat import SAMPLE_SCHEMA_NAME
from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS

__all__ = [
    "MESSAGE_NAME",
    "PAYLOAD_BYTES",
    "PAYLOAD_DTYPE",
    "decode_payloads",
    "descriptor_set",
    "encode_payloads",
    "message_class",
]

#: Full name of the message (the MCAP schema name, as the run format defines it).
MESSAGE_NAME = SAMPLE_SCHEMA_NAME
_PACKAGE, _NAME = MESSAGE_NAME.split(".")

# numpy type of the sample field -> (protobuf wire type, FieldDescriptorProto type name)
_PROTO_TYPES = {
    "<u8": (1, "TYPE_FIXED64"),
    "<f8": (1, "TYPE_DOUBLE"),
    "<f4": (5, "TYPE_FLOAT"),
    "<u4": (5, "TYPE_FIXED32"),
}


def _field_types() -> list[tuple[str, str, int, str]]:
    """``(name, numpy type, tag byte, protobuf type)`` per field, field numbers from 1."""
    out = []
    for number, name in enumerate(SAMPLE_FIELDS, start=1):
        np_type = SAMPLE_DTYPE.fields[name][0].str
        if np_type not in _PROTO_TYPES:
            raise TypeError(f"sample field {name!r} has type {np_type}, no fixed-width protobuf")
        if number > 15:
            raise TypeError("more than 15 sample fields: tags no longer fit in one byte")
        wire_type, proto_type = _PROTO_TYPES[np_type]
        out.append((name, np_type, (number << 3) | wire_type, proto_type))
    return out


_FIELDS = _field_types()
#: One encoded sample: a tag byte before each field's little-endian value (packed).
PAYLOAD_DTYPE = np.dtype(
    [
        part
        for name, np_type, _tag, _pt in _FIELDS
        for part in ((f"{name}__tag", "u1"), (name, np_type))
    ]
)
#: Bytes of one encoded sample.
PAYLOAD_BYTES = PAYLOAD_DTYPE.itemsize
_TAGS = {f"{name}__tag": tag for name, _np_type, tag, _pt in _FIELDS}


def encode_payloads(samples: np.ndarray) -> np.ndarray:
    """The protobuf encoding of each sample, as :data:`PAYLOAD_DTYPE` records.

    Parameters
    ----------
    samples : ndarray of SAMPLE_DTYPE
        Samples (any values, NaN included).

    Returns
    -------
    ndarray of PAYLOAD_DTYPE
        ``out[k].tobytes()`` is sample k's ``lsctl.Sample`` message.
    """
    out = np.empty(len(samples), dtype=PAYLOAD_DTYPE)
    for tag_name, tag in _TAGS.items():
        out[tag_name] = tag
    for name in SAMPLE_FIELDS:
        out[name] = samples[name]
    return out


def decode_payloads(payloads: list[bytes]) -> np.ndarray:
    """Samples from ``lsctl.Sample`` messages written by :func:`encode_payloads`.

    Messages in another valid protobuf form (other field order, missing fields,
    as another writer may produce) are parsed with the protobuf runtime instead.

    Parameters
    ----------
    payloads : list of bytes
        One message each.

    Returns
    -------
    ndarray of SAMPLE_DTYPE

    Raises
    ------
    ValueError
        A message that is not a valid ``lsctl.Sample``.
    """
    n = len(payloads)
    out = np.empty(n, dtype=SAMPLE_DTYPE)
    if n == 0:
        return out
    if all(len(p) == PAYLOAD_BYTES for p in payloads):
        records = np.frombuffer(b"".join(payloads), dtype=PAYLOAD_DTYPE)
        if all(bool((records[t] == tag).all()) for t, tag in _TAGS.items()):
            for name in SAMPLE_FIELDS:
                out[name] = records[name]
            return out
    cls = message_class()
    from google.protobuf.message import DecodeError

    for k, data in enumerate(payloads):
        msg = cls()
        try:
            msg.ParseFromString(data)
        except DecodeError as err:
            raise ValueError(f"/samples message {k} is not an {MESSAGE_NAME}: {err}") from err
        out[k] = tuple(getattr(msg, name) for name in SAMPLE_FIELDS)
    return out


@functools.cache
def descriptor_set() -> bytes:
    """The MCAP schema data of ``lsctl.Sample``: a serialized ``FileDescriptorSet``."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet()
    f = fds.file.add(name="lsctl/sample.proto", package=_PACKAGE, syntax="proto2")
    msg = f.message_type.add(name=_NAME)
    for number, (name, _np_type, _tag, proto_type) in enumerate(_FIELDS, start=1):
        msg.field.add(
            name=name,
            number=number,
            label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
            type=getattr(descriptor_pb2.FieldDescriptorProto, proto_type),
        )
    return fds.SerializeToString(deterministic=True)


@functools.cache
def message_class() -> Any:
    """The protobuf runtime's message class of ``lsctl.Sample`` (built from the schema)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(descriptor_set()).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(MESSAGE_NAME))
