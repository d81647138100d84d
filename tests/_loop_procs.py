"""End the loop processes (``python -m target.loop_proc``) a test's targets left behind.

With ``loop_process: true`` a target killed with SIGKILL leaves its loop process
running by design: it holds the stage for a restarted service to attach to, and
shuts itself down only after ``loop_orphan_s`` (30 s) without one. A test's
teardown that kills its target must not leave that process ticking (and its
shared-memory segment in ``/dev/shm``) beside the next tests: :func:`kill_loop_processes`
finds the loop processes whose configuration names the data directory and ends them.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

from target.shm import bell_paths

__all__ = ["LAYOUT_ARGS", "kill_loop_processes", "loop_processes"]


def loop_processes(data_dir: Path) -> dict[int, str]:
    """``{pid: segment name}`` of the loop processes serving a data directory under
    ``data_dir`` (from their command line: ``--segment NAME --config JSON``)."""
    root = str(Path(data_dir).resolve())
    out: dict[int, str] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/cmdline", "rb") as f:
                argv = [a.decode(errors="replace") for a in f.read().split(b"\0")]
        except OSError:
            continue
        if "target.loop_proc" not in argv or "--config" not in argv or "--segment" not in argv:
            continue
        try:
            cfg = json.loads(argv[argv.index("--config") + 1])
        except (ValueError, IndexError):
            continue
        own = str(Path(cfg.get("data_dir", "")).resolve())
        if own == root or own.startswith(root + os.sep):
            out[int(entry.name)] = argv[argv.index("--segment") + 1]
    return out


def kill_loop_processes(data_dir: Path, timeout_s: float = 5.0) -> list[int]:
    """SIGKILL every loop process of ``data_dir`` (see :func:`loop_processes`), wait for
    each to be gone and remove its shared-memory segment and the segment's two doorbell
    FIFOs (``target.shm.bell_paths``); returns their pids."""
    found = loop_processes(data_dir)
    for pid in found:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout_s
    for pid in found:
        while _running(pid) and time.monotonic() < deadline:
            time.sleep(0.02)
    for name in found.values():
        name = name.lstrip("/")
        for path in (f"/dev/shm/{name}", *(bell_paths(name) or ())):
            with contextlib.suppress(OSError):
                os.unlink(path)
    return list(found)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


#: ``python -m target`` flags of the two layouts (tests whose expectations differ
#: between them are parameterised by these).
LAYOUT_ARGS = {"single": ["--no-loop-process"], "split": ["--loop-process"]}
