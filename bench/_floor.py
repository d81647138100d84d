"""The machine's floor for a 1 kHz loop: sleep-then-spin on absolute deadlines, no work.

Run as ``python -m bench._floor SECONDS [SPIN_US] [RAW.npy]`` in a process of its own (no other
Python threads, so no GIL sharing): SCHED_FIFO 80 when permitted, the target's
default 200 µs spin, nothing done per tick but the wait. What it measures is what
the kernel and the hypervisor give any user-space loop on this machine: the
lateness no loop can beat and the ticks a loop loses however little it does.
Prints one JSON object; with ``RAW.npy`` also saves every tick's lateness [µs]
there (to pool runs made before and after another measurement).
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

__all__ = ["measure"]


def measure(duration_s: float, spin_s: float = 200e-6, raw_path: str | None = None) -> dict:
    """Wait for ``duration_s * 1000`` deadlines 1 ms apart; report lateness and misses.

    Parameters
    ----------
    duration_s : float
        Length of the run [s].
    spin_s : float
        How long before each deadline the sleep ends and the spin begins [s].
    raw_path : str, optional
        Where to save the per-tick lateness [µs] as ``.npy``.

    Returns
    -------
    dict
        ``{"sched_fifo", "ticks", "lateness_us": {p50, p99, p99.9, max},
        "missed", "missed_per_minute"}``; a miss is a deadline that had passed
        before the wait for it began (the loop's overrun).
    """
    fifo = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
    except (PermissionError, OSError, AttributeError):
        fifo = False
    n = int(duration_s * 1000)
    late = np.empty(n)
    missed = 0
    mono = time.monotonic
    t0 = mono()
    k = 0
    i = 0
    while i < n:
        k += 1
        deadline = t0 + k * 1e-3
        now = mono()
        if now > deadline:  # as the loop's clock: skip passed deadlines, never catch up
            skip = int((now - deadline) / 1e-3) + 1
            missed += skip
            k += skip
            deadline = t0 + k * 1e-3
        sleep_s = deadline - now - spin_s
        if sleep_s > 0:
            time.sleep(sleep_s)
        now = mono()
        while now < deadline:
            now = mono()
        late[i] = (now - deadline) * 1e6
        i += 1
    elapsed_s = mono() - t0
    if raw_path:
        np.save(raw_path, late)
    pct = np.percentile(late, [50, 99, 99.9, 100])
    return {
        "sched_fifo": fifo,
        "ticks": n,
        "lateness_us": dict(zip(("p50", "p99", "p99.9", "max"), map(float, pct), strict=True)),
        "missed": missed,
        "missed_per_minute": missed / elapsed_s * 60.0,
        "elapsed_s": elapsed_s,
    }


if __name__ == "__main__":
    spin = float(sys.argv[2]) * 1e-6 if len(sys.argv) > 2 else 200e-6
    raw = sys.argv[3] if len(sys.argv) > 3 else None
    print(json.dumps(measure(float(sys.argv[1]), spin, raw)))
