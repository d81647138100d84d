"""Real-time loop: 60 s at 1 kHz with telemetry and recording, against a naive
``time.sleep(0.001)`` loop measured in the same run.

The target is a real ``python -m target`` process (sim stage, default
SCHED_FIFO when permitted) running one slow move for the whole interval, so
every tick is recorded and streamed; the figures come from the per-tick
``late_us`` / ``tet_us`` fields it streamed (all ticks), and the overrun count
from its status. The baseline then runs ``time.sleep(0.001)`` in a loop in this
process for the same time: its mean period is the drift, its period spread the
jitter. ``LSCTL_BENCH_LOOP_S`` sets the duration (default 60).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from bench._target import Collector, target_session
from common.wire import FLAG_BITS, telemetry_key

__all__ = ["run"]


def _pcts(x: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "p99.9": float(np.percentile(x, 99.9)),
        "max": float(np.max(x)),
    }


def _naive(duration_s: float) -> dict:
    n = int(duration_s * 1000)
    stamps = np.empty(n + 1)
    t0 = time.monotonic()
    stamps[0] = t0
    for k in range(1, n + 1):
        time.sleep(0.001)
        stamps[k] = time.monotonic()
    periods_us = np.diff(stamps) * 1e6
    behind_ms = (stamps[-1] - t0 - n * 1e-3) * 1e3
    return {
        "iterations": n,
        "mean_period_us": float(periods_us.mean()),
        "drift_pct": float((periods_us.mean() - 1000.0) / 10.0),
        "behind_schedule_ms_at_end": float(behind_ms),
        "period_jitter_us": _pcts(np.abs(periods_us - 1000.0)),
        # lateness against the ideal schedule t0 + k ms grows without bound
        "lateness_us_at_end": float(behind_ms * 1e3),
    }


def run() -> dict:
    """Measure the target's loop (telemetry + recording on) and the naive baseline."""
    duration_s = float(os.environ.get("LSCTL_BENCH_LOOP_S", "60"))
    rec_flag = FLAG_BITS["recording"]
    floor_before = _floor(duration_s / 2)  # the machine changes by the minute: half
    config = os.environ.get("LSCTL_BENCH_LOOP_CONFIG")  # a target YAML to try settings
    extra = ["--config", config] if config else None
    with target_session(virtual=False, stage_id="benchloop", extra=extra) as ts:
        col = Collector()
        sub = ts.subscribe(telemetry_key(ts.stage_id), col)
        time.sleep(0.5)
        before = ts.call("status")
        velocity = 0.5 / duration_s
        ts.call(
            "move",
            {"move_id": "b1", "position_m": 0.5, "velocity_m_s": velocity, "dwell_s": 0.0},
        )
        st = ts.wait_move("b1", timeout_s=duration_s * 3 + 60, poll_s=0.1)
        time.sleep(0.3)
        sub.undeclare()
        samples, arrival_s = col.take()
    t0_mono = st["clock"]["t0_monotonic_s"]
    keep = (samples["flags"] & rec_flag) != 0
    rec = samples[keep]
    # Age of each sample at the subscriber against the target's schedule: a loop that
    # drifted from its absolute deadlines would show a trend (slope) in it.
    age_s = arrival_s[keep] - (t0_mono + rec["t_s"])
    slope = float(np.polyfit(rec["t_s"] - rec["t_s"][0], age_s, 1)[0])
    seq = rec["seq"].astype(np.int64)
    overruns = st["timing"]["overruns"] - before["timing"]["overruns"]
    t = rec["t_s"]
    target = {
        "ticks": len(rec),
        "duration_s": float(t[-1] - t[0]),
        "sequence_gaps": int(np.count_nonzero(np.diff(seq) != 1)),
        "overruns": int(overruns),
        "overruns_per_minute": float(overruns / (t[-1] - t[0]) * 60.0),
        "skipped_in_move": round((t[-1] - t[0]) * 1000.0) - (len(t) - 1),
        "schedule_drift_ppm": slope * 1e6,
        "lateness_us": _pcts(rec["late_us"].astype(float)),
        "tet_us": _pcts(rec["tet_us"].astype(float)),
        "status_timing": st["timing"],
        "rt": st.get("rt"),
        "recorder": {k: st["recorder"].get(k) for k in ("samples_written", "dropped_samples")},
    }
    naive = _naive(duration_s)
    floor = _pool(floor_before, _floor(duration_s / 2))  # ... before, half after
    ratios = {
        "lateness_p99_vs_floor": target["lateness_us"]["p99"]
        / max(floor["lateness_us"]["p99"], 1e-3),
        "lateness_p99.9_vs_floor": target["lateness_us"]["p99.9"]
        / max(floor["lateness_us"]["p99.9"], 1e-3),
        "overruns_per_minute_vs_floor_missed": target["overruns_per_minute"]
        / max(floor["missed_per_minute"], 1e-3),
    }
    goals = {
        "lateness_p99_le_20us": target["lateness_us"]["p99"] <= 20.0,
        "tet_p99_le_100us": target["tet_us"]["p99"] <= 100.0,
        "overruns_per_minute_le_1": target["overruns_per_minute"] <= 1.0,
    }
    summary = (
        f"target {target['ticks']} ticks: lateness p50/p99/p99.9/max "
        f"{target['lateness_us']['p50']:.1f}/{target['lateness_us']['p99']:.1f}/"
        f"{target['lateness_us']['p99.9']:.1f}/{target['lateness_us']['max']:.0f} us, "
        f"TET p50/p99/max {target['tet_us']['p50']:.1f}/{target['tet_us']['p99']:.1f}/"
        f"{target['tet_us']['max']:.0f} us, overruns {target['overruns']}, "
        f"schedule drift {target['schedule_drift_ppm']:+.2f} ppm\n"
        f"naive sleep(0.001): mean period {naive['mean_period_us']:.1f} us "
        f"(drift {naive['drift_pct']:+.1f}%, {naive['behind_schedule_ms_at_end']:.0f} ms behind "
        f"after {duration_s:.0f} s), jitter p99 {naive['period_jitter_us']['p99']:.0f} us\n"
        f"machine floor (the same wait, no work): lateness p50/p99/p99.9/max "
        f"{floor['lateness_us']['p50']:.1f}/{floor['lateness_us']['p99']:.1f}/"
        f"{floor['lateness_us']['p99.9']:.1f}/{floor['lateness_us']['max']:.0f} us, "
        f"{floor['missed_per_minute']:.1f} missed ticks/min; target/floor: lateness p99 "
        f"{ratios['lateness_p99_vs_floor']:.1f}x, overruns "
        f"{ratios['overruns_per_minute_vs_floor_missed']:.1f}x"
    )
    return {"duration_s": duration_s, "target": target, "naive": naive, "floor": floor,
            "ratios": ratios, "goals": goals, "summary": summary}  # fmt: skip


def _floor(duration_s: float) -> tuple[dict, np.ndarray]:
    """The machine's floor, in a process of its own (see :mod:`bench._floor`):
    its summary and every tick's lateness [µs]."""
    with tempfile.TemporaryDirectory(prefix="lsctl-floor-") as tmp:
        raw = os.path.join(tmp, "late.npy")
        out = subprocess.run(
            [sys.executable, "-m", "bench._floor", str(duration_s), "200", raw],
            capture_output=True, text=True, check=True, timeout=duration_s * 3 + 30,
        )  # fmt: skip
        return json.loads(out.stdout), np.load(raw)


def _pool(*runs: tuple[dict, np.ndarray]) -> dict:
    """One floor from runs made at different times: lateness pooled, misses summed."""
    late = np.concatenate([r[1] for r in runs])
    missed = sum(r[0]["missed"] for r in runs)
    elapsed_s = sum(r[0]["elapsed_s"] for r in runs)
    return {
        "sched_fifo": all(r[0]["sched_fifo"] for r in runs),
        "ticks": len(late),
        "lateness_us": _pcts(late),
        "missed": missed,
        "missed_per_minute": missed / elapsed_s * 60.0,
        "runs": [r[0] for r in runs],
    }
