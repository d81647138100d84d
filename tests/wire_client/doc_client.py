"""A target client written from docs/wire.md alone: plain zenoh, numpy, struct and json.

It imports nothing of lsctl (tests/host/test_doc_client.py checks its imports),
so it shows that the document is enough to talk to a target:

1. open a Zenoh peer session to the target's endpoint, find the target's
   liveliness token, ask ``cmd/status``;
2. subscribe to telemetry and status, dispatching on the samples' encodings;
   print ``{"ready": true}`` and decode the batches while the test starts a move
   through the host's REST API;
3. once a move's run has started and ended (the ``recording`` flag), check that ``seq``
   is contiguous over every batch received;
4. deploy a ZV shaper on ``cmd/deploy`` and see it in status; deploy one above
   the loop's Nyquist frequency and see it refused, naming the field;
5. print one JSON line with what it saw and exit 0 (1 on any failure).

Usage: ``python doc_client.py --connect tcp/127.0.0.1:7447 --stage sim1``.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import threading
import time

import numpy as np
import zenoh

# docs/wire.md, "Telemetry batches"
BATCH_ENCODING = "application/x-lsctl-batch;v=1"
JSON_ENCODING = "application/json"
HEADER = struct.Struct("<4sHI")
RECORD = np.dtype(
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
MOVING = 0x01
RECORDING = 0x40


def decode_batch(payload: bytes) -> np.ndarray:
    """The records of one batch, after checking magic, version and length."""
    magic, version, count = HEADER.unpack_from(payload)
    if magic != b"LSTB" or version != 1:
        raise ValueError(f"not a version-1 batch: {magic!r} {version}")
    if len(payload) != HEADER.size + count * RECORD.itemsize:
        raise ValueError(f"batch of {count} records has {len(payload)} bytes")
    return np.frombuffer(payload, RECORD, count, offset=HEADER.size)


def session_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return conf


def command(session: zenoh.Session, stage: str, verb: str, payload: dict) -> dict:
    """One command; the parsed reply envelope ``{"ok", "result" | "error"}``."""
    key = f"lsctl/{stage}/cmd/{verb}"
    replies = list(
        session.get(
            key,
            payload=json.dumps(payload).encode(),
            encoding=zenoh.Encoding(JSON_ENCODING),
            timeout=10.0,
        )
    )
    if len(replies) != 1 or replies[0].ok is None:
        raise RuntimeError(f"{key}: expected one reply sample, got {len(replies)}")
    sample = replies[0].ok
    if str(sample.key_expr) != key or str(sample.encoding) != JSON_ENCODING:
        raise RuntimeError(f"{key}: reply on {sample.key_expr} as {sample.encoding}")
    return json.loads(sample.payload.to_bytes())


class Telemetry:
    """Every batch received, and the status publications."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.batches: list[np.ndarray] = []
        self.statuses: list[dict] = []
        self.bad: list[str] = []

    def on_telemetry(self, sample: zenoh.Sample) -> None:
        if str(sample.encoding) != BATCH_ENCODING:
            self.bad.append(f"telemetry as {sample.encoding}")
            return
        batch = decode_batch(sample.payload.to_bytes()).copy()
        with self.lock:
            self.batches.append(batch)

    def on_status(self, sample: zenoh.Sample) -> None:
        if str(sample.encoding) != JSON_ENCODING:
            self.bad.append(f"status as {sample.encoding}")
            return
        envelope = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.statuses.append(envelope["result"])

    def samples(self) -> np.ndarray:
        with self.lock:
            return np.concatenate(self.batches) if self.batches else np.zeros(0, RECORD)


def wait_alive(session: zenoh.Session, stage: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(f"lsctl/{stage}/alive", timeout=1.0):
            if reply.ok is not None:
                return
        time.sleep(0.1)
    raise RuntimeError(f"no liveliness token lsctl/{stage}/alive")


def wait_move(tel: Telemetry, timeout_s: float) -> np.ndarray:
    """Samples up to a little after a move's run (``recording``) has started and ended."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = tel.samples()
        rec = (got["flags"] & RECORDING) != 0
        if rec.any() and not rec[-1] and np.flatnonzero(rec)[-1] < len(got) - 100:
            return got
        time.sleep(0.05)
    raise RuntimeError("no complete move seen in the telemetry")


def run(endpoint: str, stage: str, timeout_s: float) -> dict:
    out: dict = {}
    with zenoh.open(session_config(endpoint)) as session:
        wait_alive(session, stage, timeout_s)
        status = command(session, stage, "status", {})
        out["state"] = status["result"]["state"]
        rate_hz = float(status["result"]["rate_hz"])
        tel = Telemetry()
        subs = [
            session.declare_subscriber(f"lsctl/{stage}/telemetry", tel.on_telemetry),
            session.declare_subscriber(f"lsctl/{stage}/status", tel.on_status),
        ]
        time.sleep(0.5)
        print(json.dumps({"ready": True}), flush=True)
        got = wait_move(tel, timeout_s)
        seq = got["seq"].astype(np.int64)
        out["samples"] = len(got)
        out["moving_samples"] = int(np.count_nonzero(got["flags"] & MOVING))
        out["recording_samples"] = int(np.count_nonzero(got["flags"] & RECORDING))
        out["seq_contiguous"] = bool(np.all(np.diff(seq) == 1))
        out["max_ref_m"] = float(np.max(got["ref_m"]))
        out["status_publications"] = len(tel.statuses)
        out["encodings_ok"] = not tel.bad
        shaper = {
            "kind": "shaper",
            "name": "doc-zv",
            "modes": [{"method": "zv", "damped_freq_hz": 2.5, "zeta": 0.0178}],
        }
        reply = command(session, stage, "deploy", {"shaper": shaper})
        out["deploy_ok"] = reply["ok"]
        after = command(session, stage, "status", {})["result"]
        out["active_shaper"] = after["active"]["shaper"]
        over = {**shaper, "name": "doc-fast", "modes": [{"method": "zv", "freq_hz": rate_hz * 0.6}]}
        refused = command(session, stage, "deploy", {"shaper": over})
        out["nyquist_refused"] = refused["ok"] is False
        out["nyquist_error"] = refused.get("error")
        # a wildcard runs nothing: one error reply, on a concrete key
        replies = list(session.get(f"lsctl/{stage}/cmd/*", payload=b"{}", timeout=10.0))
        out["wildcard_replies"] = [
            (str(r.ok.key_expr), json.loads(r.ok.payload.to_bytes())["error"]["field"])
            for r in replies
            if r.ok is not None
        ]
        for sub in subs:
            sub.undeclare()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, help="the target's Zenoh endpoint")
    parser.add_argument("--stage", required=True, help="the target's stage id")
    parser.add_argument("--timeout", type=float, default=60.0, help="overall bound [s]")
    args = parser.parse_args(argv)
    try:
        result = run(args.connect, args.stage, args.timeout)
    except Exception as err:
        print(json.dumps({"ok": False, "error": f"{type(err).__name__}: {err}"}), flush=True)
        return 1
    print(json.dumps({"ok": True, **result}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
