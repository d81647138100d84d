"""Telemetry: sample age at a subscriber on loopback, and samples lost.

A real-time ``python -m target`` process streams every tick (1 kHz) in batches
(~20 samples every 20 ms); a subscriber here notes when each batch arrives.
A sample's age is its arrival time minus its deadline on the target's clock
(``status.clock.t0_monotonic_s + t_s``; both processes read the same
``CLOCK_MONOTONIC``), so it includes the batching wait. Lost = sequence gaps
between the first and last sample received. ``LSCTL_BENCH_TELEMETRY_S`` sets
the duration (default 600 s, the goal's 10 minutes).
"""

from __future__ import annotations

import os
import time

import numpy as np

from bench._target import target_session
from common.wire import decode_batch, telemetry_key

__all__ = ["run"]


class _Ages:
    """Per-batch bookkeeping only (10 minutes at 1 kHz stays small)."""

    def __init__(self, n_max: int) -> None:
        self.ages = np.empty(n_max)
        self.n = 0
        self.first_seq: int | None = None
        self.last_seq = -1
        self.gaps = 0
        self.lost = 0
        self.t0 = 0.0
        self.batches = 0

    def __call__(self, sample) -> None:
        now = time.monotonic()
        arr = decode_batch(sample.payload.to_bytes())
        seq = arr["seq"]
        if self.first_seq is None:
            self.first_seq = int(seq[0])
        elif int(seq[0]) != self.last_seq + 1:
            self.gaps += 1
            self.lost += int(seq[0]) - self.last_seq - 1
        self.last_seq = int(seq[-1])
        if self.t0:
            k = min(len(arr), len(self.ages) - self.n)
            self.ages[self.n : self.n + k] = now - (self.t0 + arr["t_s"][:k])
            self.n += k
        self.batches += 1


def run() -> dict:
    """Age p50/p99/max [ms] and samples lost over the interval."""
    duration_s = float(os.environ.get("LSCTL_BENCH_TELEMETRY_S", "600"))
    ages = _Ages(int(duration_s * 1000 * 1.2) + 10000)
    with target_session(virtual=False, stage_id="benchtel") as ts:
        ages.t0 = ts.call("status")["clock"]["t0_monotonic_s"]
        sub = ts.subscribe(telemetry_key(ts.stage_id), ages)
        time.sleep(duration_s)
        sub.undeclare()
        st = ts.call("status")
    a_ms = ages.ages[: ages.n] * 1e3
    received = ages.last_seq - (ages.first_seq or 0) + 1 - ages.lost
    result = {
        "duration_s": duration_s,
        "samples_received": int(received),
        "batches": ages.batches,
        "samples_per_batch": received / max(1, ages.batches),
        "samples_lost": int(ages.lost),
        "gaps": int(ages.gaps),
        "age_ms": {
            "p50": float(np.percentile(a_ms, 50)),
            "p99": float(np.percentile(a_ms, 99)),
            "max": float(a_ms.max()),
        },
        "target_telemetry": st["telemetry"],
        "target_timing": st["timing"],
        "goal_zero_lost": ages.lost == 0,
    }
    result["summary"] = (
        f"{received} samples in {duration_s:.0f} s ({result['samples_per_batch']:.1f}/batch): "
        f"age p50 {result['age_ms']['p50']:.1f} ms, p99 {result['age_ms']['p99']:.1f} ms, "
        f"max {result['age_ms']['max']:.1f} ms; lost {ages.lost}"
    )
    return result
