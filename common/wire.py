"""The wire between target and host: key expressions, encodings and payload codecs.

docs/wire.md is the contract (every key, who declares it, every payload's schema,
the batch layout byte by byte); this module is its implementation. Key
expressions for stage id ``<id>``::

    lsctl/<id>/telemetry        telemetry batches (:data:`ENCODING_BATCH`, :func:`encode_batch`)
    lsctl/<id>/status           status publications, ~10 Hz: the ``cmd/status`` reply envelope
    lsctl/<id>/cmd/**           one command queryable; a query runs a verb only on the
                                concrete key lsctl/<id>/cmd/<verb> (JSON in, JSON reply)
    lsctl/<id>/runs/**          run file chunks (query payload JSON {"offset", "length"},
                                reply raw bytes, :data:`ENCODING_OCTETS`)
    lsctl/<id>/alive            liveliness token of the target
    lsctl-host/<host_id>/alive  liveliness token of a host (the target's watchdog)

A telemetry batch is ``MAGIC | version u16 | count u32`` followed by ``count``
records of :data:`SAMPLE_DTYPE` (little-endian, packed). The same records form
the compact batch channel of the MCAP run files.
"""

from __future__ import annotations

import json
import re
import struct
from typing import Any

import numpy as np
import orjson

from common.errors import LsctlError, ValidationError, error_from_dict
from common.strict_json import strict_json

__all__ = [
    "BATCH_MAGIC",
    "CMD_VERBS",
    "ENCODING_BATCH",
    "ENCODING_JSON",
    "ENCODING_OCTETS",
    "FLAG_BITS",
    "SAMPLE_DTYPE",
    "SAMPLE_FIELDS",
    "WIRE_VERSION",
    "alive_key",
    "cmd_key",
    "cmd_prefix",
    "concrete_key",
    "decode_batch",
    "decode_json",
    "decode_reply",
    "decode_status",
    "encode_batch",
    "encode_json",
    "encode_json_lenient",
    "encode_reply_error",
    "encode_reply_ok",
    "encode_status",
    "host_alive_key",
    "is_concrete",
    "run_key",
    "runs_prefix",
    "sim_fault_key",
    "stage_id_from_key",
    "status_key",
    "telemetry_key",
    "validate_stage_id",
    "verb_from_key",
]

WIRE_VERSION = 1
BATCH_MAGIC = b"LSTB"
_HEADER = struct.Struct("<4sHI")

#: Zenoh encoding of every JSON payload (commands, replies, status).
ENCODING_JSON = "application/json"
#: Zenoh encoding of a telemetry batch (:func:`encode_batch`), version in the schema part.
ENCODING_BATCH = f"application/x-lsctl-batch;v={WIRE_VERSION}"
#: Zenoh encoding of a run-file chunk (raw bytes of the ``.mcap`` file).
ENCODING_OCTETS = "application/octet-stream"

#: One telemetry sample; SI units in the names. ``tip_m`` and ``base_true_m`` are
#: ground truth from the simulator only (NaN from real hardware).
SAMPLE_DTYPE = np.dtype(
    [
        ("seq", "<u8"),
        ("t_s", "<f8"),
        ("ref_raw_m", "<f8"),
        ("ref_m", "<f8"),
        ("base_m", "<f8"),
        ("accel_v", "<f8"),
        ("u_v", "<f8"),
        ("err_m", "<f8"),
        ("tet_us", "<f4"),
        ("late_us", "<f4"),
        ("flags", "<u4"),
        ("tip_m", "<f8"),
        ("base_true_m", "<f8"),
    ]
)
SAMPLE_FIELDS: tuple[str, ...] = tuple(SAMPLE_DTYPE.names or ())

#: Bits of the ``flags`` sample field.
FLAG_BITS = {
    "moving": 1 << 0,  # a move's reference is being played
    "shaped": 1 << 1,  # the reference passes through an input shaper
    "saturated": 1 << 2,  # the controller output was clipped
    "fault": 1 << 3,  # the safety layer has tripped; output is 0
    "amp_enabled": 1 << 4,
    "overrun": 1 << 5,  # the tick before this one was late and skipped
    "recording": 1 << 6,
}

#: Verbs answered on ``lsctl/<id>/cmd/<verb>``.
CMD_VERBS = ("status", "deploy", "move", "stop", "estop", "reset", "runs", "ack")

_STAGE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")
_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,126}$")


def validate_stage_id(stage_id: str) -> str:
    """Return ``stage_id`` if it is a safe single key chunk, else raise ValidationError."""
    if not isinstance(stage_id, str) or not _STAGE_ID.match(stage_id):
        raise ValidationError(
            f"stage id {stage_id!r} must be 1-63 characters of A-Z a-z 0-9 _ . - "
            "and start with a letter or digit",
            field="stage_id",
        )
    return stage_id


def validate_run_id(run_id: str) -> str:
    """Return ``run_id`` if it is a safe file and key name, else raise ValidationError."""
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id) or ".." in run_id:
        raise ValidationError(
            f"run id {run_id!r} must be 1-127 characters of A-Z a-z 0-9 _ . - "
            "(no '..'), starting with a letter or digit",
            field="run_id",
        )
    return run_id


__all__.append("validate_run_id")


def telemetry_key(stage_id: str) -> str:
    """Key expression of the telemetry batches of one stage."""
    return f"lsctl/{validate_stage_id(stage_id)}/telemetry"


def status_key(stage_id: str) -> str:
    """Key expression of the status publications of one stage."""
    return f"lsctl/{validate_stage_id(stage_id)}/status"


def cmd_key(stage_id: str, verb: str) -> str:
    """Key expression of one command queryable."""
    if verb not in CMD_VERBS:
        raise ValidationError(f"unknown command verb {verb!r}; known: {', '.join(CMD_VERBS)}")
    return f"lsctl/{validate_stage_id(stage_id)}/cmd/{verb}"


def cmd_prefix(stage_id: str) -> str:
    """Key expression of the one command queryable of a stage (every verb, and any key
    under ``cmd/``, so that an unknown verb or a wildcard is answered, not ignored)."""
    return f"lsctl/{validate_stage_id(stage_id)}/cmd/**"


def is_concrete(key_expr: str) -> bool:
    """Whether ``key_expr`` names exactly one key: no ``*``, ``**`` or ``$*`` in it."""
    return "*" not in str(key_expr)


def verb_from_key(stage_id: str, key_expr: str) -> str:
    """The verb a command query names, or ValidationError (field ``key_expr``).

    A command runs only on a concrete key ``lsctl/<stage_id>/cmd/<verb>`` with a verb
    of :data:`CMD_VERBS`; a wildcard (``*``, ``**``, ``$*``) in any chunk, the stage
    chunk included, or a key naming no verb is refused, and the message lists the
    concrete keys that run a command.
    """
    key = str(key_expr)
    prefix = f"lsctl/{validate_stage_id(stage_id)}/cmd/"
    verb = key[len(prefix) :] if key.startswith(prefix) else ""
    if is_concrete(key) and verb in CMD_VERBS:
        return verb
    why = "is not a concrete key" if not is_concrete(key) else "names no command verb"
    keys = ", ".join(f"{prefix}{v}" for v in CMD_VERBS)
    raise ValidationError(
        f"key expression {key!r} {why}: nothing was run; commands run only on one of "
        f"the concrete keys {keys}",
        field="key_expr",
    )


def concrete_key(key_expr: str) -> str:
    """A concrete key that ``key_expr`` matches: each ``*`` chunk as ``_``, each ``$*``
    removed (it matches the empty string), each ``**`` chunk left out (it matches no
    chunk). What a refused wildcard query is answered on when none of the queryable's
    own keys matches it."""
    chunks = []
    for chunk in str(key_expr).split("/"):
        if chunk == "**":
            continue
        chunks.append("_" if chunk == "*" else (chunk.replace("$*", "") or "_"))
    return "/".join(chunks) or "_"


def runs_prefix(stage_id: str) -> str:
    """Key expression matching every run of one stage."""
    return f"lsctl/{validate_stage_id(stage_id)}/runs/**"


def run_key(stage_id: str, run_id: str) -> str:
    """Key expression of one run file's chunks."""
    return f"lsctl/{validate_stage_id(stage_id)}/runs/{validate_run_id(run_id)}"


def sim_fault_key(stage_id: str) -> str:
    """Key expression of the simulated stage's sensor-fault injection (tests only).

    Served only by a target on the ``sim`` driver started with ``LSCTL_SIM_FAULTS=1``;
    payload ``{"kind": "encoder-glitch"|"accel-stuck"|"nan"|"over-speed"|"clear",
    "counts"?: int}``, reply as a command's.
    """
    return f"lsctl/{validate_stage_id(stage_id)}/sim/fault"


def alive_key(stage_id: str = "*") -> str:
    """Liveliness key of a target; ``"*"`` gives the pattern matching all targets."""
    if stage_id != "*":
        validate_stage_id(stage_id)
    return f"lsctl/{stage_id}/alive"


def host_alive_key(host_id: str = "*") -> str:
    """Liveliness key of a host; ``"*"`` gives the pattern matching all hosts."""
    if host_id != "*":
        validate_stage_id(host_id)
    return f"lsctl-host/{host_id}/alive"


def stage_id_from_key(key: str) -> str:
    """Stage id from any ``lsctl/<id>/...`` key expression."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != "lsctl":
        raise ValidationError(f"key {key!r} is not an lsctl stage key")
    return validate_stage_id(parts[1])


def encode_batch(samples: np.ndarray) -> bytes:
    """Encode an array of :data:`SAMPLE_DTYPE` records as one telemetry payload."""
    if samples.dtype != SAMPLE_DTYPE:
        raise ValidationError(f"samples must have SAMPLE_DTYPE, got {samples.dtype}")
    return _HEADER.pack(BATCH_MAGIC, WIRE_VERSION, len(samples)) + samples.tobytes()


def decode_batch(payload: bytes | bytearray | memoryview) -> np.ndarray:
    """Decode a telemetry payload into a (read-only) array of :data:`SAMPLE_DTYPE`.

    Raises
    ------
    ValidationError
        On a wrong magic, a newer version or a length that does not match the count.
    """
    buf = memoryview(payload).cast("B")
    if len(buf) < _HEADER.size:
        raise ValidationError(f"telemetry batch of {len(buf)} bytes is shorter than its header")
    magic, version, count = _HEADER.unpack_from(buf)
    if magic != BATCH_MAGIC:
        raise ValidationError(f"telemetry batch has magic {magic!r}, expected {BATCH_MAGIC!r}")
    if version > WIRE_VERSION:
        raise ValidationError(
            f"telemetry batch version {version} is newer than this reader's {WIRE_VERSION}"
        )
    expected = _HEADER.size + count * SAMPLE_DTYPE.itemsize
    if len(buf) != expected:
        raise ValidationError(
            f"telemetry batch of {count} samples must be {expected} bytes, got {len(buf)}"
        )
    return np.frombuffer(buf, dtype=SAMPLE_DTYPE, offset=_HEADER.size, count=count)


def encode_json(obj: Any) -> bytes:
    """Compact UTF-8 JSON (NaN refused: it is not JSON)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_json_lenient(obj: Any) -> bytes:
    """Compact UTF-8 JSON with non-finite floats as ``null`` (status, command replies).

    ``orjson``: about 15x faster than :mod:`json` on a status object, and the
    encoder holds the GIL for the whole call, so on the target its speed is the
    1 kHz loop's wake-up lateness. Numpy scalars and arrays are encoded as numbers
    and lists.
    """
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS)
    except TypeError:  # a type orjson does not know (e.g. a tuple key): the slow path
        return json.dumps(strict_json(obj), separators=(",", ":")).encode()


def decode_json(payload: bytes | bytearray | memoryview | str) -> Any:
    """Parse a JSON payload (``orjson``: NaN and Infinity are refused, as JSON says);
    malformed input raises ValidationError."""
    raw = payload if isinstance(payload, bytes | str) else bytes(payload)
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError as err:
        word = _constant_at(err.doc, err.pos)
        why = f"{word} is not allowed in JSON (char {err.pos})" if word else str(err)
        raise ValidationError(f"payload is not valid JSON: {why}") from err


def _constant_at(doc: str, pos: int) -> str:
    """``NaN``/``Infinity``/``-Infinity`` if the text at ``pos`` starts with one."""
    for word in ("-Infinity", "NaN", "Infinity"):
        if doc.startswith(word, pos) or doc.startswith(word, max(pos - 1, 0)):
            return word
    return ""


def encode_reply_ok(result: dict | None = None) -> bytes:
    """Command reply on success: ``{"ok": true, "result": {...}}``."""
    return encode_json_lenient({"ok": True, "result": result or {}})


def encode_status(status: dict) -> bytes:
    """A status publication: the same envelope as the ``cmd/status`` reply."""
    return encode_reply_ok(status)


def decode_status(payload: bytes | bytearray | memoryview) -> dict:
    """The status object of a publication (:func:`encode_status`)."""
    return decode_reply(payload)


def encode_reply_error(err: LsctlError) -> bytes:
    """Command reply on failure: ``{"ok": false, "error": {"type", "message", "field"}}``."""
    return encode_json_lenient({"ok": False, "error": err.to_dict()})


def decode_reply(payload: bytes | bytearray | memoryview) -> dict:
    """Result of a command reply; an error reply is raised as the matching LsctlError."""
    data = decode_json(payload)
    if not isinstance(data, dict) or "ok" not in data:
        raise ValidationError("command reply must be an object with 'ok'")
    if data["ok"]:
        result = data.get("result", {})
        return result if isinstance(result, dict) else {"value": result}
    raise error_from_dict(data.get("error") or {})


# --------------------------------------------------------------------------- remote I/O
# A remote I/O node (an EtherCAT-style slave, a microcontroller running zenoh-pico,
# or ``python -m target.io_node``) holds the encoder, accelerometer and amplifier.
# The target's ``zenoh-io`` driver publishes one command per tick on
# ``lsctl-io/<node>/cmd``; the node applies it for one period and answers on
# ``lsctl-io/<node>/sensors`` with the sensors of the next tick (seq + 1), so the
# target clocks the node. Fixed little-endian layouts (a C struct on a device):
#   command: magic "LSIC" | version u16 | seq u64 | u_v f64 | flags u8 | rate_hz f64
#   sensors: magic "LSIS" | version u16 | seq u64 | base_m, accel_v, tip_m,
#            base_true_m f64 | ok u8 | reason length u8 | reason UTF-8

IO_WIRE_VERSION = 1
#: Command flags: step one period and answer seq + 1; answer the current sensors
#: with seq (no step); the amplifier is enabled.
IO_STEP = 1
IO_SYNC = 2
IO_ENABLE = 4
_IO_CMD = struct.Struct("<4sHQdBd")
_IO_SENS = struct.Struct("<4sHQddddBB")
_IO_CMD_MAGIC = b"LSIC"
_IO_SENS_MAGIC = b"LSIS"


def io_command_key(node_id: str) -> str:
    """Key expression of the amplifier commands sent to one remote I/O node."""
    return f"lsctl-io/{validate_stage_id(node_id)}/cmd"


def io_sensors_key(node_id: str) -> str:
    """Key expression of the sensor samples one remote I/O node publishes."""
    return f"lsctl-io/{validate_stage_id(node_id)}/sensors"


def encode_io_command(seq: int, u_v: float, flags: int, sample_rate_hz: float) -> bytes:
    """One command: sequence number, amplifier voltage [V], flags, loop rate [Hz]."""
    return _IO_CMD.pack(_IO_CMD_MAGIC, IO_WIRE_VERSION, seq, u_v, flags, sample_rate_hz)


def decode_io_command(payload: bytes | bytearray | memoryview) -> tuple[int, float, int, float]:
    """``(seq, u_v, flags, sample_rate_hz)`` of a command; malformed: ValidationError."""
    buf = bytes(payload)
    if len(buf) != _IO_CMD.size:
        raise ValidationError(f"io command must be {_IO_CMD.size} bytes, got {len(buf)}")
    magic, version, seq, u_v, flags, rate = _IO_CMD.unpack(buf)
    if magic != _IO_CMD_MAGIC or version > IO_WIRE_VERSION:
        raise ValidationError(f"io command has magic {magic!r} version {version}")
    return seq, u_v, flags, rate


def encode_io_sensors(
    seq: int,
    base_m: float,
    accel_v: float,
    tip_m: float,
    base_true_m: float,
    ok: bool,
    reason: str = "",
) -> bytes:
    """One sensor sample (positions [m], accelerometer [V], health and its reason)."""
    text = reason.encode("utf-8")[:255]
    head = _IO_SENS.pack(
        _IO_SENS_MAGIC, IO_WIRE_VERSION, seq, base_m, accel_v, tip_m, base_true_m, ok, len(text)
    )
    return head + text


def decode_io_sensors(
    payload: bytes | bytearray | memoryview,
) -> tuple[int, float, float, float, float, bool, str]:
    """``(seq, base_m, accel_v, tip_m, base_true_m, ok, reason)``; malformed: ValidationError."""
    buf = bytes(payload)
    if len(buf) < _IO_SENS.size:
        raise ValidationError(f"io sensors of {len(buf)} bytes is shorter than its header")
    magic, version, seq, base_m, accel_v, tip_m, base_true_m, ok, n = _IO_SENS.unpack_from(buf)
    if magic != _IO_SENS_MAGIC or version > IO_WIRE_VERSION or len(buf) != _IO_SENS.size + n:
        raise ValidationError(f"io sensors malformed: magic {magic!r} version {version}")
    reason = buf[_IO_SENS.size :].decode("utf-8", errors="replace")
    return seq, base_m, accel_v, tip_m, base_true_m, bool(ok), reason


__all__ += [
    "IO_ENABLE",
    "IO_STEP",
    "IO_SYNC",
    "IO_WIRE_VERSION",
    "decode_io_command",
    "decode_io_sensors",
    "encode_io_command",
    "encode_io_sensors",
    "io_command_key",
    "io_sensors_key",
]
