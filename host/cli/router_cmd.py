"""CLI command (registered by host.cli.main): ``lsctl router``, a Zenoh router in Python.

For sites without the upstream ``zenohd`` binary: targets and hosts connect to
it (``--connect`` / ``--zenoh``). It runs until Ctrl-C.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import run_cli

__all__ = ["register"]


def router(
    listen: Annotated[
        list[str] | None,
        typer.Option(
            "--listen", help="Endpoint to listen on, repeatable (default tcp/127.0.0.1:7447)."
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", help="json5 Zenoh config (TLS, ACL): deploy/zenoh/router*.json5."),
    ] = None,
) -> None:
    """Route Zenoh traffic between targets and hosts (router mode, no multicast) until Ctrl-C."""
    import threading

    from host.router import serve

    stop = threading.Event()

    def go() -> None:
        serve(listen or None, config, stop)
        typer.echo("router stopped", err=True)

    run_cli(go)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.command("router")(router)
