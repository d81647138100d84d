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


def test_queries_start_no_thread_each_and_concurrent_replies_all_arrive():
    """Every query's reply callbacks run on Zenoh's own thread: 60 commands (20 at a time,
    and one at a time) leave the process's Python thread count where it was, and each
    command gets its own reply (the peer echoes the payload's ``n``).

    zenoh-python's default ``Callback`` starts a Python thread per handler, i.e. one per
    query, from the calling (event loop's) thread.
    """
    import asyncio
    import threading

    import zenoh

    from common import wire
    from host.zenoh_client import ZenohClient

    port = _free_port()
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))

    def echo(query) -> None:
        with query:
            n = wire.decode_json(query.payload.to_bytes())["n"]
            reply = wire.encode_reply_ok({"n": n})
            query.reply(query.key_expr, reply, encoding=zenoh.Encoding(wire.ENCODING_JSON))

    with zenoh.open(cfg) as peer:
        peer.declare_queryable("lsctl/echo/cmd/status", echo)
        token = peer.liveliness().declare_token("lsctl/echo/alive")

        async def main():
            client = ZenohClient([f"tcp/127.0.0.1:{port}"], "test-host")
            await client.start()
            try:
                for _ in range(100):  # wait for the connection (liveliness)
                    if "echo" in client.targets and client.targets["echo"].online:
                        break
                    await asyncio.sleep(0.05)
                await client.command("echo", "status", {"n": -1})  # routes settled
                before = threading.active_count()
                peak = before
                for start in (0, 20):
                    batch = range(start, start + 20)
                    got = await asyncio.gather(
                        *(client.command("echo", "status", {"n": n}) for n in batch)
                    )
                    assert [g["n"] for g in got] == list(batch)
                    peak = max(peak, threading.active_count())
                for n in range(40, 60):
                    assert (await client.command("echo", "status", {"n": n}))["n"] == n
                    peak = max(peak, threading.active_count())
                assert peak == before
            finally:
                await client.stop()

        asyncio.run(main())
        token.undeclare()
