"""Benchmark: per-tick cost of ``read`` + ``write`` on the CAN path (cia402) against ``sim``.

The CAN path: the ``cia402`` driver talking to the CiA 402 drive emulator
(``python -m target.cia402_sim``, a second process) through python-can's socketcand
client on loopback: ``read`` takes the TPDO (statusword, position, accelerometer)
and checks its age, the heartbeat and the fault latches; ``write`` packs the RPDO
(controlword, target torque) and sends it and a SYNC. At 1 kHz the TPDO of the
previous SYNC has arrived when the loop reads (the round trip is well under a
period), so each tick waits for it first, untimed, and then times ``read`` +
``write``: the loop thread's own cost. The baseline is the ``sim`` driver's
``read`` + ``write`` (the plant's numba step) in the same run, timed the same way
tick by tick; the two alternate repeat by repeat. Reported: µs per tick (median
over repeats of the mean of each repeat), the ratio cia402 / sim, and the SYNC →
TPDO round trip (median and p90 over all ticks) with which lockstep (virtual
clock) ticks.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from bench.measure import summarize, time_interleaved
from target.drivers import get_driver

__all__ = ["run"]

ROOT = Path(__file__).resolve().parents[1]
TICKS = 1000
REPEATS = 9
RATE_HZ = 1000.0


def _emulator() -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "target.cia402_sim", "--port", "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    line = proc.stdout.readline()
    if "ready" not in line:
        proc.kill()
        raise RuntimeError(f"emulator did not start: {line!r}")
    return proc, json.loads(line.split(" ", 2)[2])["port"]


class _Timed:
    """``TICKS`` ticks of one driver; read + write timed per tick, the TPDO wait not."""

    def __init__(self, drv, wait_tpdo) -> None:
        self.drv = drv
        self.wait = wait_tpdo
        self.k = 0
        self.round_trip_us: list[float] = []

    def run(self) -> float:
        drv, wait = self.drv, self.wait
        spent = 0.0
        perf = time.perf_counter
        for _ in range(TICKS):
            if wait is not None:
                t_sync = perf()
                if not wait(1.0):
                    raise AssertionError("no TPDO within 1 s")
                self.round_trip_us.append((perf() - t_sync) * 1e6)
            self.k += 1
            u = 1.0 if (self.k // 500) % 2 else -1.0  # back and forth, 0.5 s each way
            t0 = perf()
            s = drv.read()
            drv.write(u)
            spent += perf() - t0
            if not s.ok:
                raise AssertionError(f"{drv.name}: {s.reason}")
        return spent / TICKS


def run() -> dict:
    """Time read + write on both drivers, alternating; µs per tick and the ratio."""
    proc, port = _emulator()
    can_drv = get_driver(
        "cia402",
        interface="socketcand",
        channel="can0",
        bus_options={"host": "127.0.0.1", "port": port},
        tpdo_wait_s=1.0,
        heartbeat_timeout_ms=2000,
        heartbeat_ms=100,
    )
    sim_drv = get_driver("sim")
    try:
        can_drv.open(RATE_HZ)
        sim_drv.open(RATE_HZ)
        can_drv.enable()
        sim_drv.enable()
        can = _Timed(can_drv, can_drv.wait_tpdo)
        sim = _Timed(sim_drv, None)
        per_tick: dict[str, list[float]] = {"cia402": [], "sim": []}

        def once(which: _Timed, name: str):
            return lambda: per_tick[name].append(which.run())

        time_interleaved({"cia402": once(can, "cia402"), "sim": once(sim, "sim")}, REPEATS)
        stats = can_drv.stats()
    finally:
        can_drv.close()
        sim_drv.close()
        proc.terminate()
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    can_us = summarize([t * 1e6 for t in per_tick["cia402"][1:]])  # [0]: the warm-up
    sim_us = summarize([t * 1e6 for t in per_tick["sim"][1:]])
    rt = summarize(can.round_trip_us[TICKS:])
    ratio_ = can_us["median"] / sim_us["median"]
    if not math.isfinite(ratio_) or stats["missed_tpdos"]:
        raise AssertionError(f"timing failed or TPDOs missed: {stats}")
    return {
        "ticks_per_repeat": TICKS,
        "repeats": REPEATS,
        "cia402_read_write_us_per_tick": can_us,
        "sim_read_write_us_per_tick": sim_us,
        "ratio_cia402_over_sim": ratio_,
        "sync_to_tpdo_round_trip_us": rt,
        "driver_stats": stats,
        "summary": (
            f"read + write per tick: cia402 (CAN over socketcand) {can_us['median']:.1f} µs "
            f"(p90 {can_us['p90']:.1f}), sim {sim_us['median']:.2f} µs "
            f"(p90 {sim_us['p90']:.2f}): {ratio_:.0f}x; SYNC -> TPDO round trip "
            f"{rt['median']:.0f} µs (p90 {rt['p90']:.0f}); missed TPDOs {stats['missed_tpdos']}"
        ),
    }
