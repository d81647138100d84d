"""The host's Zenoh session settings (ECOSYSTEM.md: scouting off, retry kept, short lease)."""

from __future__ import annotations

import json

from host.zenoh_client import LEASE_MS, session_config


def test_session_config_is_loopback_peer_with_retry_and_short_lease():
    cfg = session_config(["tcp/127.0.0.1:7447"])
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == []  # the host listens on nothing
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    # connect/timeout_ms 0 would silently disable the background reconnect.
    assert json.loads(cfg.get_json("connect/timeout_ms")) in (None, -1)
    retry = json.loads(cfg.get_json("connect/retry"))
    assert retry["period_init_ms"] == 200 and retry["period_max_ms"] == 1000
    # A hung host is seen by the target's watchdog within about a second.
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == LEASE_MS == 1000


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_queries_time_out_or_fail_fast_without_blocking_the_loop():
    """A peer that takes a query and never answers -> LsctlTimeoutError after the
    timeout; a key nobody serves -> StateError at once; the event loop keeps ticking."""
    import asyncio
    import time

    import zenoh

    from common.errors import LsctlTimeoutError, StateError
    from host.zenoh_client import ZenohClient

    port = _free_port()
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    held = []
    with zenoh.open(cfg) as peer:
        peer.declare_queryable("lsctl/mute/cmd/status", held.append)  # keeps, never replies
        token = peer.liveliness().declare_token("lsctl/mute/alive")

        async def main():
            client = ZenohClient([f"tcp/127.0.0.1:{port}"], "test-host")
            await client.start()
            try:
                for _ in range(100):  # wait for the connection (liveliness)
                    if "mute" in client.targets and client.targets["mute"].online:
                        break
                    await asyncio.sleep(0.05)
                assert client.resolve(None) == "mute"
                ticks = 0

                async def ticker():
                    nonlocal ticks
                    while True:
                        await asyncio.sleep(0.01)
                        ticks += 1

                task = asyncio.create_task(ticker())
                t0 = time.monotonic()
                try:
                    await client.command("mute", "status", {}, timeout_s=0.5)
                except LsctlTimeoutError as err:
                    waited = time.monotonic() - t0
                    assert "within 0.5 s" in err.message
                else:
                    raise AssertionError("no timeout")
                assert 0.45 <= waited < 1.6
                assert ticks >= 20  # ~50 expected: the loop ran while the query waited
                t0 = time.monotonic()
                try:
                    await client.command("mute", "runs", {}, timeout_s=2.0)
                except StateError as err:
                    assert "not reachable" in err.message
                else:
                    raise AssertionError("no StateError")
                assert time.monotonic() - t0 < 1.0
                task.cancel()
            finally:
                await client.stop()

        asyncio.run(main())
        token.undeclare()
