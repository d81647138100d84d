"""Wire codecs and key expressions (common/wire.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common import wire
from common.errors import LsctlError, NotFoundError, UnstableError, ValidationError


def _samples(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    out = np.zeros(n, dtype=wire.SAMPLE_DTYPE)
    out["seq"] = np.arange(n) + 10
    out["t_s"] = out["seq"] * 1e-3
    for name in ("ref_raw_m", "ref_m", "base_m", "accel_v", "u_v", "err_m", "tip_m"):
        out[name] = rng.normal(size=n)
    out["flags"] = wire.FLAG_BITS["moving"] | wire.FLAG_BITS["shaped"]
    out["base_true_m"] = np.nan
    return out


def test_batch_roundtrip_is_bit_exact():
    samples = _samples(50)
    decoded = wire.decode_batch(wire.encode_batch(samples))
    assert decoded.tobytes() == samples.tobytes()
    assert decoded.dtype == wire.SAMPLE_DTYPE


def test_empty_batch_roundtrips():
    assert len(wire.decode_batch(wire.encode_batch(_samples(0)))) == 0


@pytest.mark.parametrize(
    "payload, fragment",
    [
        (b"", "shorter than its header"),
        (b"XXXX" + b"\x01\x00" + b"\x00\x00\x00\x00", "magic"),
        (b"LSTB" + b"\x09\x00" + b"\x00\x00\x00\x00", "newer"),
        (b"LSTB" + b"\x01\x00" + b"\x02\x00\x00\x00" + b"\x00" * 10, "must be"),
    ],
)
def test_bad_batches_raise_validation_error(payload, fragment):
    with pytest.raises(ValidationError, match=fragment):
        wire.decode_batch(payload)


def test_encode_batch_refuses_other_dtypes():
    with pytest.raises(ValidationError):
        wire.encode_batch(np.zeros(3))


def test_keys_follow_the_design():
    # docs/wire.md#key-expressions: lsctl/<id>/telemetry, status, cmd/<verb>, runs/**, alive
    assert wire.telemetry_key("s1") == "lsctl/s1/telemetry"
    assert wire.status_key("s1") == "lsctl/s1/status"
    assert wire.cmd_key("s1", "move") == "lsctl/s1/cmd/move"
    assert wire.runs_prefix("s1") == "lsctl/s1/runs/**"
    assert wire.run_key("s1", "r-1") == "lsctl/s1/runs/r-1"
    assert wire.alive_key("s1") == "lsctl/s1/alive"
    assert wire.alive_key() == "lsctl/*/alive"
    assert wire.stage_id_from_key("lsctl/s1/cmd/move") == "s1"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "..", "-x", "a b", "x" * 64, "a?"])
def test_stage_ids_that_would_escape_a_key_chunk_are_refused(bad):
    with pytest.raises(ValidationError, match="stage id"):
        wire.validate_stage_id(bad)


@pytest.mark.parametrize("bad", ["../etc", "a/../b", "a..b", "/abs", "", "x" * 128])
def test_run_ids_that_could_reach_other_files_are_refused(bad):
    with pytest.raises(ValidationError, match="run id"):
        wire.validate_run_id(bad)


def test_unknown_verb_is_refused():
    with pytest.raises(ValidationError, match="unknown command verb"):
        wire.cmd_key("s1", "format-disk")


def test_reply_roundtrip_ok_and_error():
    assert wire.decode_reply(wire.encode_reply_ok({"a": 1})) == {"a": 1}
    with pytest.raises(NotFoundError, match="no run"):
        wire.decode_reply(wire.encode_reply_error(NotFoundError("no run x")))
    err = UnstableError("unstable", poles=[1.5 + 0.1j, 0.2])
    with pytest.raises(UnstableError) as info:
        wire.decode_reply(wire.encode_reply_error(err))
    assert info.value.poles == [1.5 + 0.1j, 0.2 + 0j]


def test_unknown_error_type_becomes_base_error():
    with pytest.raises(LsctlError, match="boom"):
        wire.decode_reply(b'{"ok": false, "error": {"type": "Weird", "message": "boom"}}')


@pytest.mark.parametrize("payload", [b"{", b"\xff\xfe", b"NaN", b'{"x": NaN}', b"[1]"])
def test_malformed_json_and_replies_raise_validation_error(payload):
    with pytest.raises(ValidationError):
        wire.decode_reply(payload)


def test_encode_json_refuses_nan():
    with pytest.raises(ValueError):
        wire.encode_json({"x": float("nan")})
