"""Waiting in tests: poll a condition until it holds, fail with a message after a bound."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["wait_for"]


def wait_for(pred: Callable[[], object], timeout_s: float, poll_s: float = 0.02) -> float:
    """Seconds until ``pred()`` is true; AssertionError after ``timeout_s`` [s].

    ``pred`` is called every ``poll_s`` [s].
    """
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)
    return time.monotonic() - t0
