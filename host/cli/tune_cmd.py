"""CLI commands (registered by host.cli.main): ``lsctl tune``."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
