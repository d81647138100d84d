"""CLI commands (registered by host.cli.main): ``lsctl demo``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli


def _print_table(table: dict) -> None:
    typer.echo("")
    typer.echo(f"{'tip mass [kg]':>14} {'unshaped [mm]':>14} {'shaped [mm]':>12} {'reduction':>10}")
    for row in table["loads"]:
        typer.echo(
            f"{row['tip_mass_kg']:>14.3f} {row['unshaped_vibration_m'] * 1e3:>14.2f} "
            f"{row['shaped_vibration_m'] * 1e3:>12.2f} {row['reduction_pct']:>9.1f}%"
        )
    shaper = table["shaper"]
    typer.echo(
        f"\nshaper {shaper['name']}: {len(shaper.get('impulses') or [])} impulses over "
        f"{(shaper.get('duration_s') or 0) * 1e3:.0f} ms; modes {table['modes_source']}"
    )
    report = Path(table["report_dir"])
    index = report / "index.html"
    where = f"report: {index}" if index.exists() else f"results: {report / 'tune.json'}"
    elapsed = table.get("elapsed_s")
    typer.echo(where + (f"  ({elapsed} s)" if elapsed is not None else ""))


def demo(
    out: Annotated[Path, typer.Option("--out", help="Report directory.")] = Path("demo-out"),
    fast: Annotated[
        bool, typer.Option("--fast", help="Run the target on its virtual clock.")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the table as JSON.")] = False,
) -> None:
    """The seed scenario end to end on a simulated stage (target + host on loopback)."""
    from host.demo import run_demo

    def progress(line: str) -> None:
        typer.echo(line, err=as_json)

    table = run_cli(lambda: run_demo(out, fast=fast, progress=progress))
    if as_json:
        echo_json(table)
    else:
        _print_table(table)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.command("demo")(demo)
