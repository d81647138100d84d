"""Telemetry decimation and fan-out (host.telemetry)."""

from __future__ import annotations

import asyncio
import math

import numpy as np

from common.wire import SAMPLE_DTYPE
from host.telemetry import TelemetryHub, decimate


def _batch(seq0: int, n: int, rate_hz: float = 1000.0) -> np.ndarray:
    b = np.zeros(n, dtype=SAMPLE_DTYPE)
    b["seq"] = np.arange(seq0, seq0 + n)
    b["t_s"] = b["seq"] / rate_hz
    b["ref_m"] = 0.5
    b["tip_m"] = 0.1 + 0.001
    b["base_true_m"] = 0.1
    b["base_m"] = np.nan
    return b


def test_decimation_keeps_one_sample_every_20_ms():
    last = -math.inf
    kept = []
    for k in range(50):  # 1 s of 1 kHz samples in 20-sample batches
        out, last = decimate(_batch(20 * k, 20), last, 0.02)
        kept.extend(out["seq"].tolist())
    # 1000 samples at 1 kHz -> 50 points at 50 Hz, seq 0, 20, 40, ...
    assert kept == list(range(0, 1000, 20))


def test_decimation_restarts_when_target_time_goes_back():
    out, last = decimate(_batch(5000, 20), -math.inf, 0.02)
    assert last == 5.0
    out, last = decimate(_batch(0, 20), last, 0.02)  # the target restarted at t = 0
    assert out["seq"].tolist() == [0]


def test_hub_fans_out_points_and_counts_gaps():
    async def main():
        hub = TelemetryHub(rate_hz=50.0)
        hub.bind(asyncio.get_running_loop())
        stream = hub.stream(None, heartbeat_s=0.05)
        assert (await anext(stream)).startswith(":")
        pending = asyncio.ensure_future(anext(stream))
        await asyncio.sleep(0)
        hub.on_batch("s1", _batch(0, 40))
        hub.on_batch("s1", _batch(60, 40))  # 20 samples lost in between
        text = await asyncio.wait_for(pending, 1.0)
        await stream.aclose()
        return hub, text

    hub, text = asyncio.run(main())
    assert text.startswith("event: telemetry\ndata: ")
    import json

    data = json.loads(text.split("data: ", 1)[1])
    assert data["target"] == "s1"
    p = data["points"][0]
    assert p["seq"] == 0 and p["ref_m"] == 0.5
    assert p["base_m"] is None  # NaN is not JSON: sent as null
    assert math.isclose(p["defl_m"], 0.001, abs_tol=1e-12)
    assert hub.gaps["s1"] == 20
