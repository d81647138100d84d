"""The one builder of a Zenoh session config: every link of lsctl starts here.

The target's session, the host's, the router and the remote I/O link (driver and
node) all build their config with :func:`zenoh_config`: multicast scouting is
always off (explicit endpoints only), and each may start from a Zenoh JSON5
file that carries the site's TLS certificates and ``access_control`` (the
examples are in ``deploy/zenoh/``). It only builds the config object; opening
the session is the caller's.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["zenoh_config"]


def zenoh_config(
    *,
    listen: Sequence[str] | None = (),
    connect: Sequence[str] | None = (),
    base_file: str | Path | None = None,
    mode: str | None = None,
    gossip: bool | None = None,
    lease_ms: int | None = None,
    retry_connect: bool = False,
) -> Any:
    """A Zenoh config with multicast scouting off and explicit endpoints.

    Parameters
    ----------
    listen, connect : sequence of str or None
        Endpoints (``tcp/127.0.0.1:7447``) to listen on and connect to; they
        replace the file's. None keeps the file's (or Zenoh's default).
    base_file : path, optional
        Zenoh JSON5 config file to start from (TLS certificates,
        ``access_control``); the settings given here are set over it.
    mode : str, optional
        ``peer``, ``client`` or ``router``, set over the file's. None: the file's
        mode (a routed site's file says ``client``), or ``peer`` without a file.
    gossip : bool, optional
        ``scouting/gossip/enabled``; None keeps the file's (or Zenoh's default).
    lease_ms : int, optional
        Transport lease [ms]: how soon a hung peer's liveliness tokens
        disappear. None keeps the file's (or Zenoh's default).
    retry_connect : bool
        Keep retrying the connect endpoints forever (200 ms doubling to 1 s), so
        a session started before its peer finds it, and finds it again after a
        restart (never ``timeout_ms`` 0: that disables the reconnect).

    Returns
    -------
    zenoh.Config
    """
    import zenoh

    conf = zenoh.Config.from_file(str(base_file)) if base_file is not None else zenoh.Config()
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    elif base_file is None:
        conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if gossip is not None:
        conf.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if retry_connect:
        conf.insert_json5(
            "connect/retry", "{period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 2}"
        )
        conf.insert_json5("connect/exit_on_failure", "false")
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf
