"""common.zenoh_config: the one builder of a Zenoh session config (every lsctl link).

Reference: the shipped ``deploy/zenoh/router.json5`` (mode router, listen
tcp/0.0.0.0:7447, gossip on, lease 1000 ms); each assertion reads the value back
from the real ``zenoh.Config``.
"""

from __future__ import annotations

import json
from pathlib import Path

from common.zenoh_config import zenoh_config

ROUTER_FILE = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "router.json5"


def _get(cfg, key: str):
    raw = cfg.get_json(key)
    return json.loads(raw) if isinstance(raw, str) else raw


def test_without_a_file_a_peer_with_only_the_given_endpoints():
    cfg = zenoh_config(listen=["tcp/127.0.0.1:7447"], connect=["tcp/127.0.0.1:7448"])
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7448"]


def test_a_file_keeps_its_mode_and_what_is_not_given():
    cfg = zenoh_config(listen=None, connect=None, base_file=ROUTER_FILE)
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert _get(cfg, "scouting/gossip/enabled") is True
    assert _get(cfg, "transport/link/tx/lease") == 1000


def test_given_settings_are_set_over_the_file():
    cfg = zenoh_config(
        listen=[],
        connect=["tcp/127.0.0.1:7449"],
        base_file=ROUTER_FILE,
        mode="client",
        gossip=False,
        lease_ms=500,
        retry_connect=True,
    )
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "listen/endpoints") == []
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7449"]
    assert _get(cfg, "scouting/gossip/enabled") is False
    assert _get(cfg, "transport/link/tx/lease") == 500
    assert _get(cfg, "connect/exit_on_failure") is False
    assert _get(cfg, "connect/retry")["period_max_ms"] == 1000
