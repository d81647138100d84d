"""The host dispatches on the encodings docs/wire.md names: status and command replies
``application/json``, telemetry ``application/x-lsctl-batch;v=1``; anything else is
dropped (publications) or refused (replies). A JSON reply to a run-file query is the
target's error.

A stand-in target (a plain Zenoh peer in this process, loopback, multicast off)
publishes and answers with chosen encodings; the host side is the real
``host.zenoh_client.ZenohClient``.
"""

from __future__ import annotations

import asyncio
import json
import socket
import time

import numpy as np
import pytest

from common.errors import NotFoundError, ValidationError
from common.wire import (
    ENCODING_BATCH,
    ENCODING_JSON,
    SAMPLE_DTYPE,
    encode_batch,
    encode_reply_error,
    encode_reply_ok,
    encode_status,
)

STATUS = {"stage_id": "good", "state": "ACTIVE", "t_s": 0.0}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _batch(seq0: int) -> bytes:
    samples = np.zeros(3, SAMPLE_DTYPE)
    samples["seq"] = np.arange(seq0, seq0 + 3)
    return encode_batch(samples)


def test_host_dispatches_on_encodings():
    import zenoh

    from host.zenoh_client import ZenohClient

    port = _free_port()
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    json_enc = zenoh.Encoding(ENCODING_JSON)

    def answer(query):
        with query:
            key = str(query.key_expr)
            if key.endswith("/cmd/status"):
                query.reply(key, encode_reply_ok(STATUS), encoding=json_enc)
            elif key.endswith("/cmd/runs"):  # unlabelled: not a reply the host takes
                query.reply(key, encode_reply_ok({"runs": []}))
            else:  # a run chunk refused as the target does on a wildcard: JSON sample
                err = NotFoundError("no complete run 'x'", field="run_id")
                query.reply(key, encode_reply_error(err), encoding=json_enc)

    with zenoh.open(cfg) as peer:
        decls = [
            peer.declare_queryable("lsctl/good/cmd/**", answer),
            peer.declare_queryable("lsctl/good/runs/**", answer),
            peer.liveliness().declare_token("lsctl/good/alive"),
            peer.liveliness().declare_token("lsctl/bad/alive"),
        ]

        async def main():
            client = ZenohClient([f"tcp/127.0.0.1:{port}"], "enc-host")
            batches: list[tuple[str, int]] = []
            client.subscribe(
                "telemetry", lambda stage, b: batches.append((stage, int(b["seq"][0])))
            )
            await client.start()
            try:
                for _ in range(100):
                    if {"good", "bad"} <= {s for s, t in client.targets.items() if t.alive}:
                        break
                    await asyncio.sleep(0.05)
                await asyncio.sleep(0.5)  # the host's subscribers reach the peer
                for _ in range(5):
                    peer.put("lsctl/good/status", encode_status(STATUS), encoding=json_enc)
                    peer.put("lsctl/bad/status", encode_status({**STATUS, "stage_id": "bad"}))
                    peer.put("lsctl/good/telemetry", _batch(0), encoding=ENCODING_BATCH)
                    peer.put("lsctl/bad/telemetry", _batch(100))  # zenoh/bytes
                    peer.put("lsctl/bad/telemetry", _batch(200), encoding=ENCODING_JSON)
                    await asyncio.sleep(0.05)
                deadline = time.monotonic() + 5.0
                while time.monotonic() < deadline and not batches:
                    await asyncio.sleep(0.05)
                await asyncio.sleep(0.3)
                assert client.targets["good"].status == STATUS  # the envelope's result
                assert client.targets["bad"].status is None  # unlabelled: dropped
                assert batches and {b for b in batches} == {("good", 0)}
                assert await client.command("good", "status") == STATUS
                with pytest.raises(ValidationError) as err:
                    await client.command("good", "runs")
                assert err.value.field == "encoding" and "zenoh/bytes" in err.value.message
                with pytest.raises(NotFoundError):
                    await client.query("lsctl/good/runs/x", b'{"offset": 0, "length": 1}')
            finally:
                await client.stop()

        asyncio.run(main())
        for d in decls:
            d.undeclare()
