"""Helpers shared by CLI modules: JSON output, error exit codes."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from common.errors import LsctlError, LsctlTimeoutError, NotFoundError, StateError

__all__ = ["EXIT_CODES", "echo_json", "fail", "run_cli"]

#: Exit codes scripts can rely on.
EXIT_CODES = {
    "ok": 0,
    "error": 1,  # any other lsctl error
    "usage": 2,  # bad arguments or input file (Typer uses 2 for usage too)
    "not_found": 3,
    "state": 4,  # refused in the current state (offline, faulted, busy)
    "timeout": 5,
    "move_failed": 6,
}

T = TypeVar("T")


def echo_json(obj: Any) -> None:
    """Print one JSON object on stdout."""
    typer.echo(json.dumps(obj, indent=None, separators=(",", ":"), allow_nan=False))


def fail(message: str, code: int = 1) -> None:
    """Print ``message`` to stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def run_cli(fn: Callable[[], T]) -> T:
    """Run ``fn`` turning lsctl errors into a message and a stable exit code."""
    try:
        return fn()
    except NotFoundError as err:
        fail(err.message, EXIT_CODES["not_found"])
    except StateError as err:
        fail(err.message, EXIT_CODES["state"])
    except LsctlTimeoutError as err:
        fail(err.message, EXIT_CODES["timeout"])
    except LsctlError as err:
        code = EXIT_CODES["usage"] if isinstance(err, ValueError) else EXIT_CODES["error"]
        fail(err.message, code)
    except OSError as err:
        fail(str(err), EXIT_CODES["error"])
    raise AssertionError("unreachable")  # pragma: no cover
