"""The MCAP run-file format, defined once: topics, encodings, schemas, metadata keys.

Constants only (no I/O): the target's recorder writes this format and the
pipelines' loaders read it. One file per run, ``<run_id>.mcap``:

==========  ==========================  ==========================================
topic       message encoding / schema   content
==========  ==========================  ==========================================
/samples    protobuf / ``lsctl.Sample`` one message per tick (Foxglove plots it)
/batch      lsctl.batch.v1 /            :func:`common.wire.encode_batch` payloads
            ``lsctl.SampleBatch``       (fast loading)
/events     json / ``lsctl.Event``      ``{"t_s", "type", ...}``
/run        json / ``lsctl.RunInfo``    one message at the start: the metadata
==========  ==========================  ==========================================

A metadata record named :data:`RUN_METADATA_NAME` (a string map with the keys of
:data:`RUN_METADATA_KEYS`) is written at the start; :data:`RUN_END_METADATA_NAME`
at the end (``complete``, ``reason``); a recovered file also carries
:data:`RECOVERY_METADATA_NAME`. Message log times are nanoseconds:
``time_origin_ns + round(t_s * 1e9)``. ``/samples`` is defined in
:mod:`common.sample_pb`; like ``/batch`` it keeps every value bit-exact, NaN
included.

Format history: version 1 wrote ``/samples`` as JSON (a jsonschema
``lsctl.Sample``, non-finite values as ``null``); readers still accept it.
Version 2 writes protobuf.
"""

from __future__ import annotations

import json

from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS, WIRE_VERSION

__all__ = [
    "BATCH_MESSAGE_ENCODING",
    "BATCH_SCHEMA",
    "BATCH_SCHEMA_ENCODING",
    "BATCH_SCHEMA_NAME",
    "EVENT_SCHEMA",
    "EVENT_SCHEMA_NAME",
    "FORMAT_VERSION",
    "INDEX_SUFFIX",
    "JSON_ENCODING",
    "JSON_SCHEMA_ENCODING",
    "PART_SUFFIX",
    "PROFILE",
    "PROTOBUF_ENCODING",
    "RECOVERY_METADATA_NAME",
    "RUN_END_METADATA_NAME",
    "RUN_INFO_SCHEMA",
    "RUN_INFO_SCHEMA_NAME",
    "RUN_METADATA_KEYS",
    "RUN_METADATA_NAME",
    "RUN_SUFFIX",
    "SAMPLE_SCHEMA_NAME",
    "TOPIC_BATCH",
    "TOPIC_EVENTS",
    "TOPIC_RUN",
    "TOPIC_SAMPLES",
    "schema_bytes",
]

#: Version of this run format (stored in the ``lsctl.run`` metadata as ``format_version``).
FORMAT_VERSION = 2
#: MCAP header profile (free-form; names the writer's convention).
PROFILE = "lsctl"

RUN_SUFFIX = ".mcap"  # a finished run
PART_SUFFIX = ".mcap.part"  # a run being written, or left by a crash
INDEX_SUFFIX = ".json"  # sidecar index entry of a finished run (size, sha256, ...)

TOPIC_SAMPLES = "/samples"
TOPIC_BATCH = "/batch"
TOPIC_EVENTS = "/events"
TOPIC_RUN = "/run"

JSON_ENCODING = "json"
JSON_SCHEMA_ENCODING = "jsonschema"
#: Schema and message encoding of ``/samples`` (a ``FileDescriptorSet`` schema).
PROTOBUF_ENCODING = "protobuf"
BATCH_MESSAGE_ENCODING = f"lsctl.batch.v{WIRE_VERSION}"
#: The batch schema's data is JSON describing the record layout (not a JSON schema).
BATCH_SCHEMA_ENCODING = "lsctl.dtype"

#: Schema name of ``/samples``: the protobuf message of :mod:`common.sample_pb`.
SAMPLE_SCHEMA_NAME = "lsctl.Sample"
BATCH_SCHEMA_NAME = "lsctl.SampleBatch"
EVENT_SCHEMA_NAME = "lsctl.Event"
RUN_INFO_SCHEMA_NAME = "lsctl.RunInfo"

RUN_METADATA_NAME = "lsctl.run"
RUN_END_METADATA_NAME = "lsctl.run_end"
RECOVERY_METADATA_NAME = "lsctl.recovery"

#: Keys of the ``lsctl.run`` metadata record (all values are strings; ``plant``,
#: ``controller`` and ``shaper`` hold YAML, ``move`` holds JSON; empty when unknown).
RUN_METADATA_KEYS: tuple[str, ...] = (
    "run_id",
    "stage_id",
    "move_id",
    "tag",
    "sample_rate_hz",
    "software_version",
    "tip_mass_kg",
    "plant",
    "controller",
    "shaper",
    "move",
    "format_version",
)

#: JSON schema of one ``/events`` message.
EVENT_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": EVENT_SCHEMA_NAME,
    "description": "A run event: move start/end, fault, deploy, run end.",
    "type": "object",
    "properties": {"t_s": {"type": "number"}, "type": {"type": "string", "minLength": 1}},
    "required": ["t_s", "type"],
    "additionalProperties": True,
}

#: JSON schema of the ``/run`` message: the metadata record plus the sample fields.
RUN_INFO_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": RUN_INFO_SCHEMA_NAME,
    "description": "The run's metadata (as in the lsctl.run metadata record).",
    "type": "object",
    "properties": {
        **{key: {"type": "string"} for key in RUN_METADATA_KEYS},
        "sample_fields": {"type": "array", "items": {"type": "string"}},
    },
    "required": ["run_id", "sample_fields"],
    "additionalProperties": {"type": "string"},
}

#: Layout of a ``/batch`` payload (the schema data of ``lsctl.SampleBatch``).
BATCH_SCHEMA: dict = {
    "title": BATCH_SCHEMA_NAME,
    "header": "<4sHI: magic b'LSTB', wire version, sample count",
    "wire_version": WIRE_VERSION,
    "dtype": [[name, SAMPLE_DTYPE.fields[name][0].str] for name in SAMPLE_FIELDS],
}


def schema_bytes(schema: dict) -> bytes:
    """Schema data as stored in the MCAP ``Schema`` record (compact UTF-8 JSON)."""
    return json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()
