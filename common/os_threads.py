"""The OS threads of this process (Linux ``/proc/self/task``), for setting their policy."""

from __future__ import annotations

import os

__all__ = ["thread_ids"]


def thread_ids() -> list[int]:
    """Native ids of every thread of this process; empty where ``/proc`` is not there."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []
