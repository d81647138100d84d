"""Real-time loop: the target at 1 kHz with telemetry and recording, against the
machine's floor measured in the same run, for both process layouts alternately.

Each target is a real ``python -m target`` process (sim stage, SCHED_FIFO when
permitted) running one slow move for the whole interval, so every tick is
recorded and streamed; the figures come from the per-tick ``late_us`` /
``tet_us`` fields it streamed (all ticks), and the overrun count from its
status. Two layouts alternate round by round: ``single`` (the loop is the main
thread of the target process, ``--no-loop-process``) and ``split`` (the loop in
a process of its own, ``--loop-process``, target/loop_proc.py). The floor
(``bench/_floor.py``: the same wait at the same priority in a process that does
nothing else) runs half before and half after each round; each target is
compared with its round's floor. A naive ``time.sleep(0.001)`` loop is measured
once for scale. ``LSCTL_BENCH_LOOP_S`` sets each target run's duration (default
20), ``LSCTL_BENCH_LOOP_ROUNDS`` the rounds (default 2),
``LSCTL_BENCH_LOOP_LAYOUTS`` the layouts (default ``single,split``).
``LSCTL_BENCH_LOOP_PHASE=hold`` measures the stage holding still instead (no move:
the idle target's ticks, streamed but not recorded, each run as long).

Goals (the loop-process issue): lateness p99 <= 2x the floor's (the floor taken
as at least 5 us) and p99.9 <= 2x the floor's (at least 20 us); overruns per
minute <= 2x the floor's misses + 2; TET p99 <= 50 us; drift within +-20 ppm.

What the figures are:

- ``tet_us``: each sample's own field, the loop's task execution time: from the
  tick's start (``Loop.tick``, right after the wait returned) to the moment its
  sample is written into the ring; the commands drained after the tick and, in the
  loop process, the status block written after it are not in it.
- ``late_us``: each sample's wake-up lateness, ``monotonic() - deadline`` when the
  wait returned (deadline ``k`` is ``t0 + k * period`` on ``CLOCK_MONOTONIC``).
- ``schedule_drift_ppm`` (the goal's drift): the rate of the loop's ticks against
  ``CLOCK_MONOTONIC``. Tick ``k`` woke at ``t0 + t_s + late`` (``late`` is a read of
  the clock at the wake-up less the deadline ``t0 + k * period``, ``t_s = k *
  period``); the slope of these wake-ups against ``t_s``, less 1, is the drift: a
  loop that fell behind (or ran ahead of) its deadlines would show it. A skipped
  tick has no sample and biases nothing (the others keep their ``k``). With
  absolute deadlines it is 0 up to the lateness's own trend (< 1 ppm measured).
- ``arrival_envelope_drift_ppm``: the same rate seen from outside the loop, by the
  subscriber's ``CLOCK_MONOTONIC`` (same machine): a sample's age at arrival is
  ``arrival - (t0 + t_s)``; the youngest arrival of each 0.2 s window (the sample
  delivered fastest) forms a lower envelope, and its Theil-Sen slope is the drift.
  A check only: the envelope scatters by ~0.4-1.2 ms from window to window
  (telemetry batches every 20 ms, Zenoh, the subscriber's thread on a loaded
  machine), so over a 10 s run it scatters by up to +-60 ppm.
- ``arrival_fit_drift_ppm``: the definition used before, a line fitted through every
  sample's age. It is not the loop's rate: the ages are a 0-20 ms sawtooth (the
  batches), whose least-squares slope over 10 s is biased by up to ~12 * 10 ms *
  20 ms / (10 s)^2 = 24 ppm depending on where the batches fall, and any trend in
  delivery latency adds to it (-170 .. +520 ppm measured for loops whose wake-ups
  drifted by less than 1 ppm).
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


def _measure_target(duration_s: float, extra: list[str], phase: str = "move") -> dict:
    """One target process, one slow move of ``duration_s`` [s] (``phase`` ``"hold"``:
    the stage holding still as long, no move): its per-tick figures."""
    rec_flag = FLAG_BITS["recording"]
    idle_flags = rec_flag | FLAG_BITS["moving"] | FLAG_BITS["fault"]
    with target_session(virtual=False, stage_id="benchloop", extra=extra) as ts:
        col = Collector()
        sub = ts.subscribe(telemetry_key(ts.stage_id), col)
        time.sleep(0.5)
        before = ts.call("status")
        if phase == "hold":
            col.take()  # from here on: holding ticks only
            time.sleep(duration_s)
            st = ts.call("status")
        else:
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
    if phase == "hold":
        keep = (samples["flags"] & idle_flags) == 0
    else:
        keep = (samples["flags"] & rec_flag) != 0
    rec = samples[keep]
    drift = _drift_ppm(rec["t_s"], rec["late_us"].astype(float), arrival_s[keep], t0_mono)
    seq = rec["seq"].astype(np.int64)
    overruns = st["timing"]["overruns"] - before["timing"]["overruns"]
    t = rec["t_s"]
    return {
        "ticks": len(rec),
        "duration_s": float(t[-1] - t[0]),
        "sequence_gaps": int(np.count_nonzero(np.diff(seq) != 1)),
        "overruns": int(overruns),
        "overruns_per_minute": float(overruns / (t[-1] - t[0]) * 60.0),
        "skipped_in_move": round((t[-1] - t[0]) * 1000.0) - (len(t) - 1),
        **drift,
        "lateness_us": _pcts(rec["late_us"].astype(float)),
        "tet_us": _pcts(rec["tet_us"].astype(float)),
        "status_timing": st["timing"],
        "rt": st.get("rt"),
        "recorder": {
            k: (st.get("recorder") or {}).get(k) for k in ("samples_written", "dropped_samples")
        },
    }


def _drift_ppm(
    t_s: np.ndarray, late_us: np.ndarray, arrival_s: np.ndarray, t0_mono_s: float,
    window_s: float = 0.2,
) -> dict[str, float]:  # fmt: skip
    """The loop's tick rate against ``CLOCK_MONOTONIC`` [ppm] (see the module docstring).

    Parameters
    ----------
    t_s : numpy.ndarray
        The samples' schedule times ``k * period`` [s].
    late_us : numpy.ndarray
        Their wake-up lateness [µs].
    arrival_s : numpy.ndarray
        ``time.monotonic()`` at the subscriber when each arrived [s].
    t0_mono_s : float
        ``time.monotonic()`` of the loop's deadline 0 [s].
    window_s : float
        Width of the windows whose youngest arrival forms the lower envelope [s].

    Returns
    -------
    dict
        ``schedule_drift_ppm`` (the wake-ups), ``arrival_envelope_drift_ppm`` (the
        arrivals' lower envelope), ``arrival_fit_drift_ppm`` (every arrival).
    """
    rel = t_s - t_s[0]
    wake_s = rel + late_us * 1e-6  # since the first sample's deadline, on the loop's clock
    age_s = arrival_s - (t0_mono_s + t_s)
    per_window = window_s / float(np.median(np.diff(t_s)))
    win = np.floor(rel / window_s).astype(np.int64)
    env_t, env_age = [], []
    for w in range(int(win[-1])):  # the last, partial window left out
        idx = np.flatnonzero(win == w)
        if len(idx) >= 0.5 * per_window:  # not a window the loop mostly skipped
            j = idx[np.argmin(age_s[idx])]
            env_t.append(rel[j])
            env_age.append(age_s[j])
    env = float("nan")
    if len(env_t) >= 3:
        et, ea = np.array(env_t), np.array(env_age)
        i, j = np.triu_indices(len(et), 1)
        env = float(np.median((ea[j] - ea[i]) / (et[j] - et[i])))  # Theil-Sen
    return {
        "schedule_drift_ppm": (float(np.polyfit(rel, wake_s, 1)[0]) - 1.0) * 1e6,
        "arrival_envelope_drift_ppm": env * 1e6,
        "arrival_fit_drift_ppm": float(np.polyfit(rel, age_s, 1)[0]) * 1e6,
    }


def _against(target: dict, floor: dict) -> dict:
    """Ratios and goals of one target run against its round's floor."""
    fl = floor["lateness_us"]
    p99_floor = max(fl["p99"], 5.0)
    p999_floor = max(fl["p99.9"], 20.0)
    allowed_overruns = 2.0 * floor["missed_per_minute"] + 2.0
    ratios = {
        "lateness_p99_vs_floor": target["lateness_us"]["p99"] / p99_floor,
        "lateness_p99.9_vs_floor": target["lateness_us"]["p99.9"] / p999_floor,
        "overruns_per_minute_vs_allowed": target["overruns_per_minute"] / allowed_overruns,
    }
    goals = {
        "lateness_p99_le_2x_floor": ratios["lateness_p99_vs_floor"] <= 2.0,
        "lateness_p99.9_le_2x_floor": ratios["lateness_p99.9_vs_floor"] <= 2.0,
        "overruns_le_2x_floor_plus_2_per_min": target["overruns_per_minute"] <= allowed_overruns,
        "tet_p99_le_50us": target["tet_us"]["p99"] <= 50.0,
        "drift_within_20ppm": abs(target["schedule_drift_ppm"]) <= 20.0,
    }
    return {"ratios": ratios, "goals": goals}


_LAYOUT_ARGS = {"single": ["--no-loop-process"], "split": ["--loop-process"]}


def run() -> dict:
    """Both layouts, alternating round by round, each against its round's floor."""
    duration_s = float(os.environ.get("LSCTL_BENCH_LOOP_S", "20"))
    rounds = int(os.environ.get("LSCTL_BENCH_LOOP_ROUNDS", "2"))
    layouts = os.environ.get("LSCTL_BENCH_LOOP_LAYOUTS", "single,split").split(",")
    config = os.environ.get("LSCTL_BENCH_LOOP_CONFIG")  # a target YAML to try settings
    phase = os.environ.get("LSCTL_BENCH_LOOP_PHASE", "move")
    base = ["--config", config] if config else []
    runs: list[dict] = []
    for k in range(rounds):
        order = layouts if k % 2 == 0 else layouts[::-1]
        floor_before = _floor(duration_s / 2)
        measured = {
            name: _measure_target(duration_s, base + _LAYOUT_ARGS[name], phase) for name in order
        }
        floor = _pool(floor_before, _floor(duration_s / 2))
        for name in order:
            runs.append({"round": k, "layout": name, "target": measured[name], "floor": floor,
                         **_against(measured[name], floor)})  # fmt: skip
    naive = _naive(min(duration_s, 10.0))
    by_layout = {}
    for name in layouts:
        mine = [r for r in runs if r["layout"] == name]
        by_layout[name] = {
            "lateness_p99_us": [r["target"]["lateness_us"]["p99"] for r in mine],
            "lateness_p99.9_us": [r["target"]["lateness_us"]["p99.9"] for r in mine],
            "overruns_per_minute": [r["target"]["overruns_per_minute"] for r in mine],
            "tet_p99_us": [r["target"]["tet_us"]["p99"] for r in mine],
            "drift_ppm": [r["target"]["schedule_drift_ppm"] for r in mine],
            "arrival_envelope_drift_ppm": [r["target"]["arrival_envelope_drift_ppm"] for r in mine],
            "arrival_fit_drift_ppm": [r["target"]["arrival_fit_drift_ppm"] for r in mine],
            "tet_p50_us": [r["target"]["tet_us"]["p50"] for r in mine],
            "floor_lateness_p99_us": [r["floor"]["lateness_us"]["p99"] for r in mine],
            "floor_lateness_p99.9_us": [r["floor"]["lateness_us"]["p99.9"] for r in mine],
            "floor_missed_per_minute": [r["floor"]["missed_per_minute"] for r in mine],
            "goals_met": [all(r["goals"].values()) for r in mine],
        }
    lines = []
    for r in runs:
        t, f, q = r["target"], r["floor"], r["ratios"]
        missed = [g for g, ok in r["goals"].items() if not ok]
        lines.append(
            f"round {r['round']} {r['layout']:>6}: lateness p50/p99/p99.9/max "
            f"{t['lateness_us']['p50']:.1f}/{t['lateness_us']['p99']:.1f}/"
            f"{t['lateness_us']['p99.9']:.1f}/{t['lateness_us']['max']:.0f} us "
            f"(floor {f['lateness_us']['p99']:.1f}/{f['lateness_us']['p99.9']:.1f}), "
            f"TET p50/p99 {t['tet_us']['p50']:.1f}/{t['tet_us']['p99']:.1f} us, "
            f"overruns {t['overruns']} "
            f"({t['overruns_per_minute']:.1f}/min, floor {f['missed_per_minute']:.1f}/min), "
            f"drift {t['schedule_drift_ppm']:+.1f} ppm "
            f"(arrivals: envelope {t['arrival_envelope_drift_ppm']:+.1f}, "
            f"fit {t['arrival_fit_drift_ppm']:+.1f}); "
            f"p99 {q['lateness_p99_vs_floor']:.2f}x, "
            f"p99.9 {q['lateness_p99.9_vs_floor']:.2f}x of the floor; goals "
            + ("met" if not missed else "not met: " + ", ".join(missed))
        )
    lines.append(
        f"naive sleep(0.001): mean period {naive['mean_period_us']:.1f} us "
        f"(drift {naive['drift_pct']:+.1f}%), jitter p99 {naive['period_jitter_us']['p99']:.0f} us"
    )
    return {"duration_s": duration_s, "rounds": rounds, "phase": phase, "runs": runs,
            "by_layout": by_layout, "naive": naive, "summary": "\n".join(lines)}  # fmt: skip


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
