"""A router-mode Zenoh session from the Python package (``lsctl router``).

A site without the upstream ``zenohd`` binary runs this instead: targets and
hosts ``connect`` to it and it routes between them (no plugins, no REST
admin, no storage). It listens on explicit endpoints with multicast scouting
off, so nothing reaches beyond the addresses it is given.

::

    python -m host.router [--listen tcp/127.0.0.1:7447] [--config router.json5]

A config file (json5, the upstream format: ``deploy/zenoh/router*.json5``) is
loaded first; ``--listen`` then replaces its listen endpoints, the mode is
forced to ``router`` and multicast scouting off. One line
``lsctl-router ready {json}`` on stdout tells a parent process the router is
serving.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from common.errors import LsctlError, ValidationError
from common.zenoh_config import zenoh_config

__all__ = ["DEFAULT_LISTEN", "Router", "main", "router_config"]

#: Where the router listens unless told otherwise (the target's default port).
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def router_config(listen: list[str] | None = None, config_file: str | Path | None = None) -> Any:
    """The Zenoh config of a router: the file if given, then ``listen``, mode router.

    Parameters
    ----------
    listen : list of str, optional
        Endpoints to listen on (``tcp/127.0.0.1:7447``); replaces the file's.
        Default: the file's, or :data:`DEFAULT_LISTEN` without a file.
    config_file : path, optional
        A json5 Zenoh config (TLS certificates, ACL, lease ...).

    Raises
    ------
    ValidationError
        The file does not exist or is not a valid Zenoh config, or an endpoint is
        malformed.
    """
    path = None
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ValidationError(f"router config {str(path)!r} does not exist", field="config")
    else:
        listen = listen or [DEFAULT_LISTEN]
    for ep in listen or []:
        if "/" not in ep:
            raise ValidationError(
                f"listen endpoint {ep!r} must look like tcp/127.0.0.1:7447", field="listen"
            )
    # never UDP multicast scouting: explicit endpoints only (zenohd if a site wants it)
    try:
        return zenoh_config(listen=listen or None, connect=None, base_file=path, mode="router")
    except Exception as err:  # zenoh raises its own ZError for a bad file
        if path is None:
            raise
        raise ValidationError(f"router config {path}: {err}", field="config") from err


class Router:
    """A router-mode Zenoh session; a context manager (``with Router(...) as r``).

    Parameters
    ----------
    listen : list of str, optional
        Endpoints to listen on; see :func:`router_config`.
    config_file : path, optional
        A json5 Zenoh config loaded first.
    """

    def __init__(
        self, listen: list[str] | None = None, config_file: str | Path | None = None
    ) -> None:
        self._config = router_config(listen, config_file)
        self.session: Any = None

    def open(self) -> Router:
        """Open the session (it routes from now on)."""
        import zenoh

        if self.session is None:
            self.session = zenoh.open(self._config)
        return self

    @property
    def zid(self) -> str:
        """The router's Zenoh id (hex)."""
        return str(self.session.info.zid()) if self.session is not None else ""

    def listening(self) -> list[str]:
        """The endpoints the config says it listens on."""
        raw = self._config.get_json("listen/endpoints")
        data = json.loads(raw) if isinstance(raw, str) else raw
        if isinstance(data, dict):  # per-mode form {router: [...], peer: [...]}
            data = data.get("router", [])
        return [str(ep) for ep in data or []]

    def close(self) -> None:
        """Close the session; idempotent."""
        session, self.session = self.session, None
        if session is not None:
            session.close()

    def __enter__(self) -> Router:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(listen: list[str] | None, config_file: str | Path | None, stop: threading.Event) -> None:
    """Route until ``stop`` is set; print the ready line first.

    Parameters
    ----------
    listen, config_file
        As :func:`router_config`.
    stop : threading.Event
        Set it (or send SIGINT/SIGTERM to the main thread) to close the router.

    Raises
    ------
    LsctlError
        Zenoh could not open the session (port taken, bad certificate path).
    """
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    router = Router(listen, config_file)
    try:
        router.open()
    except Exception as err:  # zenoh's ZError: name it, without a traceback
        raise LsctlError(f"router could not open: {err}", field="listen") from err
    with router:
        ready = {"zid": router.zid, "listen": router.listening()}
        print("lsctl-router ready " + json.dumps(ready), flush=True)
        stop.wait()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m host.router``; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m host.router", description=__doc__.splitlines()[0])
    p.add_argument(
        "--listen", action="append", help=f"endpoint to listen on, repeatable ({DEFAULT_LISTEN})"
    )
    p.add_argument("--config", type=Path, help="json5 Zenoh config (TLS, ACL, ...)")
    args = p.parse_args(argv)
    try:
        serve(args.listen, args.config, threading.Event())
    except LsctlError as err:
        print(f"error: {err.message}", file=sys.stderr)
        return 2 if isinstance(err, ValueError) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
