"""``lsctl target ...``: exec ``python -m target ...`` with the same arguments.

The console script never imports the target package: the target is its own
process (``target.app`` parses the flags).
"""

from __future__ import annotations

import os
import sys

import typer

__all__ = ["register", "target_argv"]


def target_argv(args: list[str]) -> list[str]:
    """The command line that runs a target with ``args``."""
    return [sys.executable, "-m", "target", *args]


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""

    @app.command(
        "target",
        context_settings={
            "allow_extra_args": True,
            "ignore_unknown_options": True,
            "help_option_names": [],
        },
        add_help_option=False,
    )
    def target(ctx: typer.Context) -> None:
        """Run one stage: [--driver sim] [--config F] [--stage-id ID] [--zenoh ENDPOINT]
        [--connect ENDPOINT] [--data-dir DIR] [--rate-hz 1000] [--virtual-clock] [--plant F]
        (``lsctl target --help`` lists them)."""
        argv = target_argv(list(ctx.args))
        sys.stdout.flush()
        sys.stderr.flush()
        os.execv(argv[0], argv)
