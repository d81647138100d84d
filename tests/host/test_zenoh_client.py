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
