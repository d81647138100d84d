"""Telemetry decimation and fan-out (host.telemetry): the hub alone, no server.

The stream's contract (module docstring of ``host.telemetry``): every point reaches
every client once, in order, coalesced into one event per stage when the client is
behind; each event has an id ``stage:seq[,...]``; a reconnect with ``Last-Event-ID``
resumes after it from history; points lost all the same come as ``event: gap``.
"""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np

from common.wire import SAMPLE_DTYPE
from host.telemetry import TelemetryHub, decimate, format_event_id, parse_event_id


def _batch(seq0: int, n: int, rate_hz: float = 1000.0) -> np.ndarray:
    b = np.zeros(n, dtype=SAMPLE_DTYPE)
    b["seq"] = np.arange(seq0, seq0 + n)
    b["t_s"] = b["seq"] / rate_hz
    b["ref_m"] = 0.5
    b["tip_m"] = 0.1 + 0.001
    b["base_true_m"] = 0.1
    b["base_m"] = np.nan
    return b


def _events(text: str) -> list[tuple[str, str | None, dict]]:
    """``(event, id, data)`` of each event in SSE text (comments and retry skipped)."""
    out = []
    for block in text.split("\n\n"):
        fields = dict(
            line.split(": ", 1) for line in block.split("\n") if line and not line.startswith(":")
        )
        if "data" in fields:
            out.append(
                (fields.get("event", "message"), fields.get("id"), json.loads(fields["data"]))
            )
    return out


async def _pending(stream, timeout_s: float = 1.0) -> str:
    """The next chunk the writer yields (the hub's publishes are already on the loop)."""
    return await asyncio.wait_for(anext(stream), timeout_s)


def test_decimation_keeps_one_sample_every_20_ms():
    last = -math.inf
    kept = []
    for k in range(50):  # 1 s of 1 kHz samples in 20-sample batches
        out, last = decimate(_batch(20 * k, 20), last, 0.02)
        kept.extend(out["seq"].tolist())
    # 1000 samples at 1 kHz -> 50 points at 50 Hz, seq 0, 20, 40, ...
    assert kept == list(range(0, 1000, 20))


def test_decimation_of_odd_batch_sizes_keeps_the_20_ms_grid():
    # Batches of 7 samples (the target's batch size varies with load): the kept
    # points are still every 20th sample, none lost at batch boundaries.
    last = -math.inf
    kept = []
    for k in range(0, 2000, 7):
        out, last = decimate(_batch(k, min(7, 2000 - k)), last, 0.02)
        kept.extend(out["seq"].tolist())
    assert kept == list(range(0, 2000, 20))


def test_decimation_restarts_when_target_time_goes_back():
    out, last = decimate(_batch(5000, 20), -math.inf, 0.02)
    assert last == 5.0
    out, last = decimate(_batch(0, 20), last, 0.02)  # the target restarted at t = 0
    assert out["seq"].tolist() == [0]


def test_hub_restarts_decimation_when_seq_goes_back_within_a_second():
    # A target restarted 0.5 s into its life: time goes back by less than the 1 s that
    # decimate() tells a restart by, but seq goes back, and the hub restarts then.
    async def main():
        hub = TelemetryHub(rate_hz=50.0, history=0)
        hub.bind(asyncio.get_running_loop())
        stream = hub.stream("s1", heartbeat_s=5.0)
        await anext(stream)
        hub.on_batch("s1", _batch(0, 500))
        await asyncio.sleep(0)
        first = await _pending(stream)
        hub.on_batch("s1", _batch(0, 100))  # restarted: seq and t_s from 0 again
        await asyncio.sleep(0)
        second = await _pending(stream)
        await stream.aclose()
        return first, second

    first, second = asyncio.run(main())
    assert [p["seq"] for p in _events(first)[0][2]["points"]] == list(range(0, 500, 20))
    assert [p["seq"] for p in _events(second)[0][2]["points"]] == list(range(0, 100, 20))


def test_hub_coalesces_points_into_one_event_with_an_id():
    async def main():
        hub = TelemetryHub(rate_hz=50.0)
        hub.bind(asyncio.get_running_loop())
        stream = hub.stream(None, heartbeat_s=0.05)
        hello = await anext(stream)
        pending = asyncio.ensure_future(anext(stream))
        await asyncio.sleep(0)
        hub.on_batch("s1", _batch(0, 40))
        hub.on_batch("s1", _batch(60, 40))  # 20 samples lost in between
        await asyncio.sleep(0.01)  # both callbacks run before the writer's turn
        text = await asyncio.wait_for(pending, 1.0)
        await stream.aclose()
        return hub, hello, text

    hub, hello, text = asyncio.run(main())
    assert hello.startswith(":") and "retry: 1000\n" in hello
    assert text.startswith("event: telemetry\nid: s1:80\ndata: ")
    [(event, event_id, data)] = _events(text)
    assert (event, event_id) == ("telemetry", "s1:80")
    assert data["target"] == "s1"
    assert [p["seq"] for p in data["points"]] == [0, 20, 60, 80]
    p = data["points"][0]
    assert p["seq"] == 0 and p["ref_m"] == 0.5
    assert p["base_m"] is None  # NaN is not JSON: sent as null
    assert math.isclose(p["defl_m"], 0.001, abs_tol=1e-12)
    assert hub.gaps["s1"] == 20  # samples missing in the host's input (seq 40..59)


def test_a_stalled_loop_loses_nothing_it_catches_up_in_one_event():
    # The event loop blocked for 10 s while the telemetry worker went on: 500 batches
    # (10 s at 50 batches/s) are delivered before the writer runs again. The old
    # per-client queue of 100 batches dropped 400 of them; the buffer holds 60 s.
    async def main():
        hub = TelemetryHub(rate_hz=50.0, history=0)
        hub.bind(asyncio.get_running_loop())
        stream = hub.stream("s1", heartbeat_s=5.0)
        await anext(stream)
        for k in range(500):
            hub.on_batch("s1", _batch(20 * k, 20))
        await asyncio.sleep(0)
        text = await _pending(stream)
        await stream.aclose()
        return hub, text

    hub, text = asyncio.run(main())
    [(event, event_id, data)] = _events(text)
    assert event == "telemetry" and event_id == "s1:9980"
    assert [p["seq"] for p in data["points"]] == list(range(0, 10000, 20))
    assert hub.dropped["s1"] == 0


def test_tiny_buffer_reports_a_gap_with_exact_counts():
    async def main():
        # buffer_s = 0.1 at 50 Hz: 5 points per stage per client.
        hub = TelemetryHub(rate_hz=50.0, buffer_s=0.1)
        hub.bind(asyncio.get_running_loop())
        stream = hub.stream("s1", heartbeat_s=5.0)
        await anext(stream)
        hub.on_batch("s1", _batch(0, 400))  # 20 points, seq 0, 20, ..., 380
        await asyncio.sleep(0)
        text = await _pending(stream)
        await stream.aclose()
        return hub, text

    hub, text = asyncio.run(main())
    (ev1, id1, gap), (ev2, id2, tele) = _events(text)
    # The 15 oldest were dropped (seq 0 .. 280), the newest 5 delivered (300 .. 380).
    assert ev1 == "gap" and gap == {"target": "s1", "lost_points": 15, "from_seq": 0, "to_seq": 280}
    assert id1 == "s1:280"
    assert ev2 == "telemetry" and [p["seq"] for p in tele["points"]] == [300, 320, 340, 360, 380]
    assert id2 == "s1:380"
    assert hub.dropped["s1"] == 15


def test_resume_after_an_event_id_replays_exactly_the_points_after_it():
    async def main():
        hub = TelemetryHub(rate_hz=50.0, history=2, replay_s=1.0)  # 50 points of history
        hub.bind(asyncio.get_running_loop())
        hub.on_batch("s1", _batch(0, 800))  # 40 points: seq 0 .. 780
        await asyncio.sleep(0)
        out = {}
        for name, last_id in (
            ("fresh", None),
            ("within", "s1:400"),
            ("current", "s1:780"),
            ("other-stage", "s2:100"),
            ("garbage", "not an id"),
        ):
            stream = hub.stream("s1", heartbeat_s=0.01, last_event_id=last_id)
            await anext(stream)
            text = await _pending(stream)
            await stream.aclose()
            out[name] = text
        # Far behind: 60 more points push the oldest ones out of the 50-point history.
        hub.on_batch("s1", _batch(800, 1200))  # seq 800 .. 1980
        await asyncio.sleep(0)
        stream = hub.stream("s1", heartbeat_s=0.01, last_event_id="s1:100")
        await anext(stream)
        out["behind"] = await _pending(stream)
        await stream.aclose()
        # Ahead of the history (the target restarted since): a fresh start.
        stream = hub.stream("s1", heartbeat_s=0.01, last_event_id="s1:999999")
        await anext(stream)
        out["ahead"] = await _pending(stream)
        await stream.aclose()
        return out

    out = asyncio.run(main())

    def seqs(text: str) -> list[int]:
        return [p["seq"] for e, _, d in _events(text) if e == "telemetry" for p in d["points"]]

    assert seqs(out["fresh"]) == [760, 780]  # the last `history` points
    assert seqs(out["within"]) == list(range(420, 800, 20))  # after 400: no gap, no dup
    assert out["current"] == ": keep-alive\n\n"  # up to date: nothing to replay
    assert seqs(out["other-stage"]) == [760, 780]
    assert seqs(out["garbage"]) == [760, 780]
    (ev, gap_id, gap), (_, last_id, _) = _events(out["behind"])
    # History holds seq 1000 .. 1980 (50 points); 120 .. 980 are gone: 44 points.
    assert ev == "gap" and gap == {
        "target": "s1",
        "lost_points": 44,
        "from_seq": 101,
        "to_seq": 999,
        "estimated": True,
    }
    assert gap_id == "s1:999"  # a reconnect after the gap does not ask for it again
    assert seqs(out["behind"]) == list(range(1000, 2000, 20))
    assert last_id == "s1:1980"
    assert seqs(out["ahead"]) == [1960, 1980]


def test_multi_stage_stream_ids_carry_every_stage():
    async def main():
        hub = TelemetryHub(rate_hz=50.0, history=0)
        hub.bind(asyncio.get_running_loop())
        stream = hub.stream(None, heartbeat_s=5.0, last_event_id="s2:20")
        await anext(stream)
        hub.on_batch("s1", _batch(0, 40))
        hub.on_batch("s2", _batch(0, 80))
        await asyncio.sleep(0)
        text = await _pending(stream)
        await stream.aclose()
        return text

    (e1, id1, d1), (e2, id2, d2) = _events(asyncio.run(main()))
    assert e1 == e2 == "telemetry"
    assert (d1["target"], id1) == ("s1", "s1:20,s2:20")
    assert (d2["target"], id2) == ("s2", "s1:20,s2:60")
    assert [p["seq"] for p in d2["points"]] == [0, 20, 40, 60]  # live points are all sent


def test_event_ids_round_trip_and_bad_ones_are_ignored():
    cursor = {"sim1": 1234, "b.stage-2": 0}
    assert parse_event_id(format_event_id(cursor)) == cursor
    assert format_event_id(cursor) == "b.stage-2:0,sim1:1234"
    assert parse_event_id("sim1:12,bad stage:3,x:y,:4,sim2") == {"sim1": 12}
    assert parse_event_id("s:1," * 2000) == {}  # over 4096 characters
    assert parse_event_id(None) == {}
