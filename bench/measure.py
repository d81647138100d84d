"""Helpers shared by the benchmarks: timing, median / percentiles, ratios, environment."""

from __future__ import annotations

import gc
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence

__all__ = [
    "environment",
    "percentile",
    "ratio",
    "summarize",
    "time_interleaved",
    "time_repeats",
]


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0–100) with linear interpolation between order statistics."""
    if not values:
        return math.nan
    xs = sorted(values)
    pos = (len(xs) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def summarize(values: Sequence[float]) -> dict[str, float]:
    """``{"median", "p10", "p90", "min", "max", "n"}`` of a sample."""
    return {
        "median": statistics.median(values) if values else math.nan,
        "p10": percentile(values, 10),
        "p90": percentile(values, 90),
        "min": min(values) if values else math.nan,
        "max": max(values) if values else math.nan,
        "n": len(values),
    }


def ratio(baseline: float, ours: float) -> float:
    """``baseline / ours``: how many times faster ours is (> 1 means faster)."""
    return baseline / ours if ours > 0 else math.inf


def time_repeats(
    fn: Callable[[], object], repeats: int, per_call: int = 1, *, warmup: int = 1
) -> list[float]:
    """Wall time of ``fn()`` per unit [s], ``repeats`` times, garbage collector off.

    Parameters
    ----------
    fn : callable
        Runs the work once (e.g. ``per_call`` ticks).
    repeats : int
        Timed runs after ``warmup`` untimed ones.
    per_call : int
        Units of work per ``fn()`` call; each time is divided by it.
    """
    for _ in range(warmup):
        fn()
    out = []
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) / per_call)
    finally:
        if enabled:
            gc.enable()
    return out


def time_interleaved(
    fns: dict[str, Callable[[], object]], repeats: int, per_call: int = 1, *, warmup: int = 1
) -> dict[str, list[float]]:
    """Like :func:`time_repeats` for several candidates, alternating them each repeat.

    On a shared machine the load changes over seconds; alternating exposes every
    candidate to the same conditions, so their ratio is fair.
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    out: dict[str, list[float]] = {name: [] for name in fns}
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeats):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                out[name].append((time.perf_counter() - t0) / per_call)
    finally:
        if enabled:
            gc.enable()
    return out


def environment() -> dict[str, object]:
    """Where the numbers were measured."""
    return {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
