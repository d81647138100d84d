"""The ``lsctl`` console script: one Typer app; each command group lives in its own module.

Modules register their commands with ``register(app)``; they import heavy
libraries (zenoh, scipy, matplotlib) inside the command functions so that
``lsctl --help`` stays fast.
"""

from __future__ import annotations

import typer

from common import __version__
from host.cli import (
    analyze_cmd,
    demo_cmd,
    design_cmd,
    model_cmd,
    ops_cmd,
    pipeline_cmd,
    router_cmd,
    shaper_cmd,
    sysid_cmd,
    target_cmd,
    tune_cmd,
)

app = typer.Typer(
    name="lsctl",
    help="Control servo stages that carry flexible loads: target, host, analysis.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"lsctl {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
    target: str | None = typer.Option(
        None, "--target", help="Stage id for the commands that take one (= LSCTL_TARGET)."
    ),
) -> None:
    """lsctl: rapid control prototyping for flexible-load servo stages."""
    if target:  # the commands' own --target reads LSCTL_TARGET when not given
        import os

        os.environ["LSCTL_TARGET"] = target


for _module in (
    shaper_cmd,
    model_cmd,
    design_cmd,
    target_cmd,
    ops_cmd,
    analyze_cmd,
    sysid_cmd,
    pipeline_cmd,
    tune_cmd,
    demo_cmd,
    router_cmd,
):
    _module.register(app)


def main() -> None:
    """Console-script entry point."""
    app()
