"""CLI commands (registered by host.cli.main): ``lsctl analyze ...`` and ``lsctl report``."""

from __future__ import annotations

import typer

#: ``lsctl analyze``; other modules (sysid_cmd) add their commands to it.
analyze_app = typer.Typer(help="Analyse recorded runs (MCAP, CSV, Parquet).", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(analyze_app, name="analyze")
