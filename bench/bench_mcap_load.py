"""Benchmark: load a one-hour 1 kHz run (3.6 M samples) from MCAP into a DataFrame.

The run is recorded by the real ``target.runfiles.recorder.Recorder`` (both channels:
per-tick protobuf ``/samples`` and compact ``/batch``, zstd chunks, flushed every
second) from synthetic but plausible signals: repeated 1 m ramps, a lagging
base quantised to 1 µm, a decaying tip oscillation, a noisy accelerometer.

Measured: ``pipelines.io.load_mcap`` (the ``/batch`` channel) over the whole hour,
median of repeats, seconds and samples per second, and the CPU time of one load
(all threads; less sensitive than wall time to other load on the 2 shared
cores); checked bit-exact against what was recorded. Baseline in the same run
and file: reading the viewable per-tick ``/samples`` channel through the
``mcap`` package's reader (``load_mcap(..., channel="samples")``) on the first
60 s only, extrapolated linearly to the hour (it is ~3.6 M messages; the result
says so).

Target (issue 5): ≤ 2 s for the hour.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.measure import ratio, summarize, time_repeats
from common.lab_defaults import OUTPUT_LIMIT_V, SEED_PD_GAIN_V_PER_M
from common.wire import FLAG_BITS, SAMPLE_DTYPE, SAMPLE_FIELDS
from pipelines.io import load_mcap
from target.runfiles.recorder import Recorder

__all__ = ["run"]

RATE_HZ = 1000.0
DURATION_S = 3600.0
BATCH = 50  # samples per /batch message (~50 ms of telemetry)
SLICE_S = 60.0  # the /samples baseline reads this much and is extrapolated
REPEATS = 7
BASELINE_REPEATS = 3
TARGET_S = 2.0


def _hour_of_samples(n: int) -> np.ndarray:
    rng = np.random.default_rng(2003)
    out = np.zeros(n, SAMPLE_DTYPE)
    out["seq"] = np.arange(n, dtype=np.uint64)
    t = np.arange(n) / RATE_HZ
    out["t_s"] = t
    phase = np.mod(t, 10.0)  # a 1 m ramp in 1 s every 10 s, back at 5 s
    ref = np.clip(phase, 0.0, 1.0) - np.clip(phase - 5.0, 0.0, 1.0)
    out["ref_raw_m"] = ref
    out["ref_m"] = ref
    base = np.round((ref - 0.002 * np.gradient(ref, t)) / 1e-6) * 1e-6
    out["base_m"] = base
    out["err_m"] = ref - base
    since = np.mod(phase, 5.0)
    tip_osc = 0.01 * np.exp(-0.6 * since) * np.sin(2 * np.pi * 2.5 * since)
    out["tip_m"] = base + tip_osc
    out["base_true_m"] = base + rng.normal(0.0, 2e-7, n)
    out["accel_v"] = -((2 * np.pi * 2.5) ** 2) * tip_osc / 9.81 + rng.normal(0.0, 0.01, n)
    out["u_v"] = np.clip(SEED_PD_GAIN_V_PER_M * out["err_m"], -OUTPUT_LIMIT_V, OUTPUT_LIMIT_V)
    out["tet_us"] = rng.gamma(20.0, 0.25, n)
    out["late_us"] = rng.exponential(1.0, n)
    moving = (phase < 1.0) | ((phase >= 5.0) & (phase < 6.0))
    out["flags"] = FLAG_BITS["recording"] | FLAG_BITS["amp_enabled"] | moving
    return out


def _record(run_dir: Path, samples: np.ndarray) -> float:
    t0 = time.perf_counter()
    with Recorder(run_dir) as rec:
        rec.start_run("bench-hour", {"stage_id": "bench", "tag": "one hour at 1 kHz"})
        for i in range(0, len(samples), BATCH):
            while rec.status()["queue_depth"] > 2000:  # as fast as the writer takes it
                time.sleep(0.002)
            rec.write(samples[i : i + BATCH])
        rec.finish_run()
    status = rec.status()
    if not status["ok"] or status["dropped_samples"]:
        raise RuntimeError(f"recording failed: {status}")
    return time.perf_counter() - t0


def run() -> dict:
    """Record the hour, time both loaders; see the module docstring."""
    n = round(DURATION_S * RATE_HZ)
    samples = _hour_of_samples(n)
    run_dir = Path(tempfile.mkdtemp(prefix="bench-mcap-"))
    try:
        record_s = _record(run_dir, samples)
        path = run_dir / "bench-hour.mcap"
        size_bytes = path.stat().st_size

        loaded = load_mcap(path).samples
        exact = len(loaded) == n and all(
            np.array_equal(
                loaded[k].to_numpy().view(f"u{samples.dtype.fields[k][0].itemsize}"),
                samples[k].view(f"u{samples.dtype.fields[k][0].itemsize}"),
            )
            for k in SAMPLE_FIELDS
        )
        del loaded
        ours = summarize(time_repeats(lambda: load_mcap(path), REPEATS))
        cpu0 = time.process_time()
        load_mcap(path)
        load_cpu_s = time.process_time() - cpu0  # all threads; robust to other load

        sliced = len(load_mcap(path, channel="samples", max_duration_s=SLICE_S).samples)
        slice_times = time_repeats(
            lambda: load_mcap(path, channel="samples", max_duration_s=SLICE_S),
            BASELINE_REPEATS,
            warmup=0,
        )
        baseline_slice = summarize(slice_times)
        baseline_hour_s = baseline_slice["median"] * n / sliced
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)

    median_s = ours["median"]
    result = {
        "samples": n,
        "file_bytes": size_bytes,
        "record_s": record_s,
        "record_x_realtime": DURATION_S / record_s,
        "load_s": ours,
        "load_median_s": median_s,
        "samples_per_s": n / median_s,
        "load_cpu_s": load_cpu_s,
        "bit_exact": exact,
        "baseline": {
            "what": "per-tick protobuf /samples channel of the same file via load_mcap(channel="
            "'samples'); read on the first 60 s, extrapolated linearly to the hour",
            "slice_s": SLICE_S,
            "slice_samples": sliced,
            "slice_load_s": baseline_slice,
            "hour_extrapolated_s": baseline_hour_s,
            "samples_per_s": sliced / baseline_slice["median"],
        },
        "ratio_vs_samples_channel": ratio(baseline_hour_s, median_s),
        "target_s": TARGET_S,
        "meets_target": median_s <= TARGET_S,
    }
    result["summary"] = (
        f"one hour at 1 kHz ({n} samples, {size_bytes / 1e6:.0f} MB): load /batch "
        f"{median_s:.2f} s median, min {ours['min']:.2f} s, CPU {load_cpu_s:.2f} s "
        f"({n / median_s / 1e6:.1f} M samples/s, bit-exact {exact}); "
        f"/samples {baseline_hour_s:.1f} s (60 s slice extrapolated) -> "
        f"{result['ratio_vs_samples_channel']:.0f}x faster; target <= {TARGET_S} s: "
        f"{'met' if result['meets_target'] else 'MISSED'}\n"
        f"recording the hour took {record_s:.1f} s ({DURATION_S / record_s:.0f}x real time)"
    )
    return result
