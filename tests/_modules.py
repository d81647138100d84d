"""Running one of the project's modules as a command (``python -m MODULE ARGS``) in a test."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

__all__ = ["REPO", "run_module"]

#: The repository's root: the modules are run from there, as a developer would.
REPO = Path(__file__).resolve().parents[1]


def run_module(module: str, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """``python -m module *args`` from the repository's root, its output captured as text.

    The exit code is not checked (the tests assert on it); a run longer than
    ``timeout_s`` [s] raises ``subprocess.TimeoutExpired``.
    """
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
