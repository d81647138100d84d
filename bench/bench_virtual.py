"""Virtual clock: simulated seconds per wall second of the full loop path with recording.

A ``python -m target --virtual-clock`` process (sim stage, seed PD and the
seed's ZV*ZVD shaper deployed) runs shaped 1 m ramps back and forth, each
~60 s of simulated time; each run is recorded to MCAP and streamed as
telemetry to a subscriber here. Two figures per move: the loop's own (ticks of
the move / wall time between its first and last tick, ``last_move.wall_s``)
and end to end (simulated time / wall time from the move command until the
status the target publishes when the run file is closed). For scale, the
same loop in-process without Zenoh or recording, and the sim driver alone.
Two target layouts alternate (``single``: the loop on the target process's main
thread; ``split``: the loop in a process of its own, target/loop_proc.py), each
``LSCTL_BENCH_VIRTUAL_MOVES`` moves (default 3) per round, two rounds.
Goal: >= 300x real time end to end. Also the recorder alone (at the virtual clock's
zstd level), per sample, with the bulk ``/samples`` writer against one protobuf
``SerializeToString`` and one ``add_message`` per sample (same run).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from bench._target import Collector, target_session
from common.wire import telemetry_key

__all__ = ["run"]

REPO = Path(__file__).resolve().parents[1]
MOVES = 5
VELOCITY_M_S = 1.0 / 56.0  # 56 s ramp + 0.747 s shaper + 3 s dwell: ~60 s simulated


def _in_process_x(seconds: float = 20.0) -> dict:
    """Loop + sim without threads, Zenoh or recording; and the sim driver alone."""
    from common.profiles import make_profile
    from common.schemas import DeployCommand, MoveCommand, load_document
    from target.clock import VirtualClock
    from target.deployment import build_active, default_active
    from target.drivers import get_driver
    from target.loop import Loop, MoveStart

    shaper = load_document((REPO / "examples" / "pickplace.yaml").read_text())
    driver = get_driver("sim")
    driver.open(1000.0)
    active = build_active(default_active(1000.0), DeployCommand(shaper=shaper), 1000.0)
    loop = Loop(driver, VirtualClock(1e-3), active, stage_id="b", rate_hz=1000.0)
    loop.configure()
    loop.activate()
    cmd = MoveCommand(
        move_id="v", position_m=1.0, velocity_m_s=1.0 / (seconds - 4), shaper="pickplace"
    )
    ms = MoveStart(cmd, "r", make_profile(cmd, 0.0, active.limits_file), 0.0, {}, 1)
    loop.start_move(ms)
    t0 = time.perf_counter()
    n = 0
    while loop.busy():
        loop.clock.wait_next()
        loop.tick(0.0)
        loop.consumed = loop.written
        n += 1
    loop_x = n / 1000.0 / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for i in range(20000):
        driver.read()
        driver.write(0.5 if i & 1 else -0.5)
    sim_us = (time.perf_counter() - t0) / 20000 * 1e6
    driver.close()
    return {"loop_only_x": loop_x, "sim_driver_us_per_tick": sim_us}


def _recorder_us_per_sample(n: int = 20000, repeats: int = 5) -> dict:
    """The Recorder alone (no fsync): wall us per sample, bulk /samples vs per message.

    The baseline writes /samples the straightforward way: the protobuf runtime's
    ``SerializeToString`` and one ``Writer.add_message`` per sample (the same file,
    byte for byte; tested). The two paths alternate in the same run; also the
    encoding alone and the MCAP part alone.
    """
    import io
    import tempfile

    import numpy as np
    from mcap.writer import CompressionType, Writer

    from common import sample_pb
    from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS
    from target.runfiles import chunks
    from target.runfiles.recorder import (
        VIRTUAL_CLOCK_ZSTD_LEVEL,
        Recorder,
        _samples_protobuf_each,
    )

    rng = np.random.default_rng(0)
    samples = np.zeros(n, SAMPLE_DTYPE)
    samples["seq"] = np.arange(n)
    samples["t_s"] = samples["seq"] / 1000.0
    for name in SAMPLE_FIELDS:
        if name not in ("seq", "t_s", "flags"):
            samples[name] = rng.standard_normal(n)  # full-precision values, as the sim's
    samples["flags"] = 1
    per = {"bulk": [], "per_message": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            for mode in per:
                t0 = time.perf_counter()
                # share_gil=False: as in the recorder's own process (target.runfiles.recorder_proc,
                # the target's default), at the virtual clock's zstd level; the baseline is
                # the per-message path in the same mode.
                with Recorder(
                    Path(tmp),
                    fsync=False,
                    share_gil=False,
                    zstd_level=VIRTUAL_CLOCK_ZSTD_LEVEL,
                    _per_message=mode == "per_message",
                ) as rec:
                    rec.start_run(f"b{k}-{mode}", {}, time_origin_ns=10**18)
                    for i in range(0, n, 50):
                        rec.write(samples[i : i + 50])
                    rec.finish_run()
                per[mode].append((time.perf_counter() - t0) / n * 1e6)
    part = samples[:1000]
    times = np.arange(len(part), dtype=np.int64) * 1_000_000 + 10**18
    encode_us, mcap_us = {"bulk": [], "per_message": []}, {"bulk": [], "per_message": []}
    encoders = (("bulk", sample_pb.encode_payloads), ("per_message", _samples_protobuf_each))
    for _ in range(repeats):
        for mode, encode in encoders:
            t0 = time.perf_counter()
            data = encode(part)
            encode_us[mode].append((time.perf_counter() - t0) / len(part) * 1e6)
            add = chunks.add_messages if mode == "bulk" else chunks.add_messages_each
            w = Writer(io.BytesIO(), compression=CompressionType.ZSTD)
            w.start()
            schema = w.register_schema("s", "protobuf", b"")
            ch = w.register_channel("/samples", "protobuf", schema)
            t0 = time.perf_counter()
            add(w, ch, 0, times, data)
            w.flush()  # the chunk: zstd compression and the message index included
            mcap_us[mode].append((time.perf_counter() - t0) / len(part) * 1e6)
    med = statistics.median
    return {
        "recorder_us_per_sample": med(per["bulk"]),
        "recorder_baseline_per_message_us_per_sample": med(per["per_message"]),
        "recorder_speedup": med(per["per_message"]) / med(per["bulk"]),
        "samples_encode_us_per_sample": med(encode_us["bulk"]),
        "samples_encode_baseline_protobuf_runtime_us_per_sample": med(encode_us["per_message"]),
        "samples_mcap_us_per_sample": med(mcap_us["bulk"]),
        "samples_mcap_baseline_per_message_us_per_sample": med(mcap_us["per_message"]),
        "samples_mcap_speedup": med(mcap_us["per_message"]) / med(mcap_us["bulk"]),
    }


_LAYOUT_ARGS = {"single": ["--no-loop-process"], "split": ["--loop-process"]}


def _target_moves(extra: list[str], moves: int) -> dict:
    """``moves`` shaped moves on one target process: loop and end-to-end speeds."""
    import yaml

    loop_x, e2e_x = [], []
    with target_session(virtual=True, stage_id="benchvirt", extra=extra) as ts:
        col = Collector()
        sub = ts.subscribe(telemetry_key(ts.stage_id), col)
        time.sleep(0.5)
        shaper = (REPO / "examples" / "pickplace.yaml").read_text()
        ts.call("deploy", {"shaper": yaml.safe_load(shaper)})
        for k in range(moves):
            t0 = time.monotonic()
            ts.call(
                "move",
                {
                    "move_id": f"v{k}",
                    "position_m": float((k + 1) % 2),
                    "velocity_m_s": VELOCITY_M_S,
                    "shaper": "pickplace",
                },
            )
            st = ts.wait_move(f"v{k}")
            wall = time.monotonic() - t0
            last = st["last_move"]
            loop_x.append(last["duration_s"] / last["wall_s"])
            e2e_x.append(last["duration_s"] / wall)
        time.sleep(0.3)
        sub.undeclare()
        samples, _ = col.take()
        recorder = st["recorder"]
    return {
        "loop_x": loop_x,
        "end_to_end_x": e2e_x,
        "simulated_s_per_move": last["duration_s"],
        "telemetry_samples": len(samples),
        "telemetry_gaps": int((samples["seq"][1:] - samples["seq"][:-1] != 1).sum()),
        "recorder_samples_written": recorder.get("samples_written"),
        "recorder_dropped": recorder.get("dropped_samples"),
    }


def run() -> dict:
    """Simulated seconds per wall second, loop and end to end, with recording, for both
    layouts alternately; then the in-process loop and the recorder alone."""
    import os

    moves = int(os.environ.get("LSCTL_BENCH_VIRTUAL_MOVES", "3"))
    rounds = int(os.environ.get("LSCTL_BENCH_VIRTUAL_ROUNDS", "2"))
    layouts = os.environ.get("LSCTL_BENCH_VIRTUAL_LAYOUTS", "single,split").split(",")
    per: dict[str, dict] = {
        name: {"loop_x": [], "end_to_end_x": [], "runs": []} for name in layouts
    }
    for k in range(rounds):
        for name in layouts if k % 2 == 0 else layouts[::-1]:
            r = _target_moves(_LAYOUT_ARGS[name], moves)
            per[name]["loop_x"] += r["loop_x"]
            per[name]["end_to_end_x"] += r["end_to_end_x"]
            per[name]["runs"].append(r)
    med = statistics.median
    for acc in per.values():
        acc["loop_x_median"] = med(acc["loop_x"])
        acc["end_to_end_x_median"] = med(acc["end_to_end_x"])
    inproc = _in_process_x()
    quick = os.environ.get("LSCTL_BENCH_VIRTUAL_QUICK") == "1"
    rec = {} if quick else _recorder_us_per_sample()
    best = max(per, key=lambda n: per[n]["end_to_end_x_median"])
    result = {
        "moves_per_round": moves,
        "rounds": rounds,
        "layouts": per,
        **inproc,
        **rec,
        "goal_300x": per[best]["end_to_end_x_median"] >= 300.0,
    }
    parts = [
        f"{name}: loop {acc['loop_x_median']:.0f}x, end to end {acc['end_to_end_x_median']:.0f}x"
        for name, acc in per.items()
    ]
    ratio = ""
    if "single" in per and "split" in per:
        result["split_over_single_end_to_end"] = (
            per["split"]["end_to_end_x_median"] / per["single"]["end_to_end_x_median"]
        )
        ratio = f" (split/single {result['split_over_single_end_to_end']:.2f})"
    result["summary"] = (
        "virtual clock, seed shaped move with recording + telemetry, medians of "
        f"{moves * rounds} moves a layout: " + "; ".join(parts) + ratio + "; in-process loop "
        f"without Zenoh/recording {inproc['loop_only_x']:.0f}x; sim driver alone "
        f"{inproc['sim_driver_us_per_tick']:.1f} us/tick"
    )
    if rec:
        result["summary"] += (
            f"; recorder alone {rec['recorder_us_per_sample']:.1f} us/sample vs "
            f"{rec['recorder_baseline_per_message_us_per_sample']:.1f} with add_message each "
            f"({rec['recorder_speedup']:.1f}x)"
        )
    return result
