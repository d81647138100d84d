"""Garbage on every command queryable of a real-time target: an error reply each time,
the loop's timing untouched.

A real ``python -m target`` on its real-time 1 kHz clock; this process sends, on
every verb of ``common.wire.CMD_VERBS`` and on the run-file queryable
``lsctl/<id>/runs/<run_id>``: random bytes, invalid UTF-8, JSON that is not an
object, every truncation of a valid payload, a 10 000-deep nesting, a 2 MiB body, and
(run files) unsafe or unknown run ids and out-of-range offsets. Each query must get
exactly one reply, and it must be an error naming a type and a message (never
silence, never a result). Payloads that are only whitespace are left out: an empty
payload is the documented ``{}``.

The loop's timing is compared with a quiet control window just after (at least 2 s,
twice the fuzz time): the overruns during the fuzz are no more than the control's
rate over the same time (+2 for the machine's other load), and the lateness p99
stays within 2× its value before the fuzz + 100 µs, or a quarter period (250 µs).
The target is ACTIVE afterwards, the estop/stop/reset garbage did nothing, and the
run used for the run-file cases is intact.
"""

from __future__ import annotations

import hashlib
import json
import random
import time

import pytest

from common.wire import CMD_VERBS, cmd_key, decode_json, run_key
from tests.target.conftest import fetch_run

pytestmark = pytest.mark.slow

SEED = 20031213
#: Lateness p99 allowed whatever the baseline [µs]: a quarter of the 1 ms period.
LATE_P99_MAX_US = 250.0


def _valid_payloads(run_id: str) -> dict[str, bytes]:
    """A valid payload per verb: what the truncations are cut from."""
    generic = json.dumps({"reason": "fuzz", "pad": "x" * 20}).encode()
    out = {verb: generic for verb in CMD_VERBS}
    out["move"] = json.dumps(
        {"move_id": "fuzz1", "position_m": 0.05, "velocity_m_s": 1.0, "dwell_s": 0.1}
    ).encode()
    out["deploy"] = json.dumps(
        {"controller": {"kind": "controller", "name": "f", "num": [2750, -2612.5], "den": [1, 0]}}
    ).encode()
    out["ack"] = json.dumps({"run_id": run_id}).encode()
    return out


def garbage(valid: bytes, rng: random.Random) -> list[bytes]:
    """Malformed payloads: random, not UTF-8, not an object, truncated, deep, huge."""
    cases = [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))) for _ in range(12)]
    cases += [b"\xff\xfe\xfd", b'{"a": "\xc3\x28"}', b"\x00", b"{\x00}"]
    cases += [b"[]", b"1", b'"x"', b"null", b"true", b"[{}]", b"1e999", b"NaN"]
    cases += [valid[:k] for k in range(1, len(valid))]
    cases += [b"[" * 10_000 + b"]" * 10_000, b'{"a":' * 5000, b"a" * (2 << 20)]
    return [c for c in cases if c.strip()]


def _replies(session, key: str, payload: bytes, timeout_s: float = 5.0) -> list:
    return list(session.get(key, payload=payload, timeout=timeout_s))


def _is_error(reply) -> bool:
    """An error reply: ``reply.err``, or an ok reply whose JSON is ``{"ok": false, ...}``."""
    body = (reply.err if reply.ok is None else reply.ok).payload.to_bytes()
    try:
        data = decode_json(body)
    except Exception:
        return False
    err = data.get("error") if isinstance(data, dict) else None
    return (
        isinstance(data, dict)
        and data.get("ok") is False
        and isinstance(err, dict)
        and bool(err.get("type"))
        and bool(err.get("message"))
    )


def _timing(client) -> dict:
    return client.status()["timing"]


def test_garbage_on_every_command_gets_an_error_and_timing_holds(target_factory, tmp_path):
    _tp, client = target_factory(virtual=False)
    session = client.session
    stage = client.stage_id
    # One run on the target, for the run-file cases and the ack garbage.
    ack = client.call("move", {"move_id": "r1", "position_m": 0.05, "dwell_s": 0.1})
    assert client.wait_move("r1")["state"] == "done"
    run_id = ack["run_id"]
    before = fetch_run(client, run_id, tmp_path / "before.mcap").read_bytes()

    rng = random.Random(SEED)
    valid = _valid_payloads(run_id)
    cases: list[tuple[str, bytes]] = []
    for verb in CMD_VERBS:
        cases += [(cmd_key(stage, verb), p) for p in garbage(valid[verb], rng)]
    chunk_req = json.dumps({"offset": 0, "length": 1024}).encode()
    cases += [(run_key(stage, run_id), p) for p in garbage(chunk_req, rng)]
    for bad in (
        {"offset": -1, "length": 10},
        {"offset": 0, "length": 0},
        {"offset": 0, "length": (1 << 20) + 1},
        {"offset": 1 << 40, "length": 10},
        {"offset": "x", "length": 10},
        {"offset": 0.5, "length": 1e999},
        {"offset": None},
        {"length": [1]},
    ):
        cases.append((run_key(stage, run_id), json.dumps(bad).encode()))
    for rid in ("..", "a..b", "sim1-x", run_id + "-other", "x" * 300, ".hidden", "-dash"):
        cases.append((f"lsctl/{stage}/runs/{rid}", chunk_req))  # unvalidated on purpose

    # Timing on a shared machine is noisy: a systematic disturbance repeats, a load
    # spike elsewhere does not, so the fuzz is run a second time before failing.
    for attempt in range(2):
        t0 = time.monotonic()
        c0 = _timing(client)
        failures = []
        n = 0
        for key, payload in cases:
            got = _replies(session, key, payload)
            n += 1
            if len(got) != 1 or not _is_error(got[0]):
                shown = [
                    r.ok.payload.to_bytes()[:80] if r.ok else r.err.payload.to_bytes()[:80]
                    for r in got
                ]
                failures.append((key, payload[:40], shown))
        fuzz_s = time.monotonic() - t0
        c1 = _timing(client)
        quiet_s = max(2.0, 2 * fuzz_s)
        time.sleep(quiet_s)
        c2 = _timing(client)
        assert not failures, f"{len(failures)} of {n} cases without an error reply: {failures[:5]}"
        assert n > 9 * 40

        # The loop did not notice: overruns and lateness as in a quiet window of that length.
        fuzz_overruns = c1["overruns"] - c0["overruns"]
        quiet_overruns = (c2["overruns"] - c1["overruns"]) * fuzz_s / quiet_s
        bound_us = max(2 * c0["lateness_us"]["p99"] + 100.0, LATE_P99_MAX_US)
        timing_ok = fuzz_overruns <= quiet_overruns + 2 and c1["lateness_us"]["p99"] <= bound_us
        if timing_ok or attempt == 1:
            break
    assert fuzz_overruns <= quiet_overruns + 2, (fuzz_overruns, quiet_overruns)
    assert c1["lateness_us"]["p99"] <= bound_us, (c0, c1)

    st = client.status()
    assert st["state"] == "ACTIVE" and st["fault"] is None and st["move"] is None
    assert st["last_move"]["move_id"] == "r1"  # no garbage started, stopped or faulted
    listing = {r["run_id"]: r for r in client.call("runs")["runs"]}
    assert run_id in listing  # no garbage acked (deleted) it
    after = fetch_run(client, run_id, tmp_path / "after.mcap").read_bytes()
    assert hashlib.sha256(after).digest() == hashlib.sha256(before).digest()
