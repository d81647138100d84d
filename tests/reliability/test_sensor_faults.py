"""Fault matrix, sensors: faults injected into a running simulated stage from outside.

A real ``python -m target`` on its real-time clock, started with
``LSCTL_SIM_FAULTS=1`` so it serves ``lsctl/<id>/sim/fault`` (``common.wire.
sim_fault_key``; the sim driver's ``inject_fault`` run between two ticks), one for the
module: before each test the sensor is mended, the fault reset, the start-up files
redeployed and the stage moved back to where it started. During a move:

- ``nan`` (encoder reads NaN) trips ``sensor_nan``; ``encoder-glitch`` of 2000
  counts (a 2 mm jump in one 1 ms tick: 2 m/s measured, above the encoder card's
  1.25 m/s) trips ``encoder_overspeed``; ``over-speed`` (the card latches its
  fault) trips ``encoder_overspeed`` — each in the tick the sensor went bad, with
  the output 0 and the amplifier off from that tick on, the move ``failed`` with
  the reason, the fault in the status and in the run's ``/events``, the run
  complete (it holds the samples up to and past the trip).
- ``accel-stuck`` (the accelerometer repeats its last reading) trips
  ``sensor_stuck`` once the reading has stayed bit-identical for
  ``LimitsFile.accel_stuck_s`` (0.2 s) during the move: the accelerometer is not
  in the loop (feedback is on the encoder), but a run with a dead tip sensor is
  a lost measurement, and a live analog sensor never repeats itself that long.

The in-process tick-exact versions of the NaN and over-speed trips are
tests/target/test_safety.py::test_sensor_fault_trips_in_the_same_tick.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from common.wire import FLAG_BITS, decode_json, encode_json, sim_fault_key
from tests.target.conftest import fetch_run, read_run, reset_target, target_pool

pytestmark = pytest.mark.slow

FAULT = FLAG_BITS["fault"]
AMP = FLAG_BITS["amp_enabled"]


def inject(client, kind: str, counts: int = 1000) -> dict:
    body = encode_json({"kind": kind, "counts": counts})
    got = list(client.session.get(sim_fault_key(client.stage_id), payload=body, timeout=5.0))
    assert len(got) == 1 and got[0].ok is not None
    reply = decode_json(got[0].ok.payload.to_bytes())
    assert reply["ok"], reply
    return reply["result"]


@pytest.fixture(scope="module")
def module_sim_target(tmp_path_factory):
    """One real-time target with the sim-fault queryable for the module's tests."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LSCTL_SIM_FAULTS", "1")
        with target_pool(tmp_path_factory.mktemp("sensor")) as factory:
            tp, client = factory(virtual=False)
            st = client.status()
            yield tp, client, st["active"], st["hold_m"]


@pytest.fixture
def sim_target(module_sim_target):
    """The module's target as a new one would be: sensors mended, ACTIVE, idle, the
    start-up deployment, the stage back at its start-up position."""
    tp, client, startup_active, home_m = module_sim_target
    inject(client, "clear")
    reset_target(client, startup_active, home_m=home_m)
    yield tp, client
    client.close()


def _move_then_inject(client, kind: str, counts: int, move_id: str) -> tuple[dict, float]:
    ack = client.call(
        "move", {"move_id": move_id, "position_m": 0.3, "velocity_m_s": 0.2, "dwell_s": 0.5}
    )
    client.wait_status(lambda s: s.get("move") is not None, 5.0, 0.01)
    time.sleep(0.4)
    t_inject_s = inject(client, kind, counts)["t_s"]
    return ack, t_inject_s


@pytest.mark.parametrize(
    ("kind", "counts", "code"),
    [
        ("nan", 0, "sensor_nan"),
        ("encoder-glitch", 2000, "encoder_overspeed"),
        ("over-speed", 0, "encoder_overspeed"),
    ],
)
def test_sensor_fault_trips_with_the_reason_recorded(sim_target, tmp_path, kind, counts, code):
    _tp, client = sim_target
    ack, t_inject_s = _move_then_inject(client, kind, counts, "f1")
    last = client.wait_move("f1", 30.0)
    assert last["state"] == "failed" and code in last["reason"], last
    st = client.status()
    assert st["state"] == "FAULT" and st["fault"]["code"] == code
    assert st["fault"]["message"]  # the human-readable reason, e.g. the measured speed
    assert not st["amp_enabled"] and st["u_v"] == 0.0

    entry = {r["run_id"]: r for r in client.call("runs")["runs"]}[ack["run_id"]]
    assert entry["complete"] and entry["sha256"], entry
    samples, events, _meta, _n = read_run(fetch_run(client, ack["run_id"], tmp_path / "r.mcap"))
    faults = [e for e in events if e["type"] == "fault"]
    assert [e["code"] for e in faults] == [code]
    k = int(np.flatnonzero(samples["flags"] & FAULT)[0])
    # The trip tick: output 0, amplifier off; the tick before was live and closed-loop.
    assert samples["u_v"][k] == 0.0 and not samples["flags"][k] & AMP
    assert samples["flags"][k - 1] & AMP
    assert np.all(samples["u_v"][k:] == 0.0)
    # ... and it is the tick the sensor went bad (the injection ran between two ticks).
    assert abs(samples["t_s"][k] - t_inject_s) <= 0.002 + 1e-9
    if kind == "nan":
        assert math.isnan(samples["base_m"][k]) and np.isfinite(samples["base_m"][:k]).all()
    elif kind == "encoder-glitch":
        assert samples["base_m"][k] - samples["base_m"][k - 1] >= 2000e-6 - 1e-9

    # Explicit recovery: the sensor mended, a reset, the stage is ACTIVE again.
    inject(client, "clear")
    client.call("reset")
    assert client.status()["state"] == "ACTIVE"


def test_stuck_accelerometer_trips_after_accel_stuck_s(sim_target, tmp_path):
    _tp, client = sim_target
    ack, t_inject_s = _move_then_inject(client, "accel-stuck", 0, "a1")
    last = client.wait_move("a1", 30.0)
    assert last["state"] == "failed" and "sensor_stuck" in last["reason"], last
    st = client.status()
    assert st["state"] == "FAULT" and st["fault"]["code"] == "sensor_stuck"
    assert "unchanged for 200 ticks" in st["fault"]["message"]
    assert not st["amp_enabled"] and st["u_v"] == 0.0
    samples, events, _meta, _n = read_run(fetch_run(client, ack["run_id"], tmp_path / "a.mcap"))
    assert [e["code"] for e in events if e["type"] == "fault"] == ["sensor_stuck"]
    k = int(np.flatnonzero(samples["flags"] & FAULT)[0])
    # The check counts readings, not seconds: LimitsFile.accel_stuck_s = 0.2 s (the
    # default) at 1 kHz is 200 repeats (Safety.set_limits). A deadline the real-time
    # clock skips (an overrun on a loaded machine) takes no reading but moves t_s on,
    # so the trip is counted in samples and is never earlier than 0.2 s in time.
    # t_inject_s is the loop's t_s of the tick the injection followed (read on the
    # loop's thread), so j is that tick's sample; the simulated driver's reading of
    # tick j + 1 was sampled at the end of tick j's step, before the injection: it is
    # the frozen one, and its 200th repeat (tick j + 201) trips.
    t = samples["t_s"]
    j = int(np.flatnonzero(t == t_inject_s)[0])
    acc = samples["accel_v"]
    assert acc[j + 1] != acc[j] and np.all(acc[j + 1 : k + 1] == acc[j + 1])
    assert k - (j + 1) == 200, (k, j, t[k] - t_inject_s)
    assert t[k] - t_inject_s >= 0.201 - 1e-9
    # output 0 and amplifier off in the trip tick
    assert samples["u_v"][k] == 0.0 and not samples["flags"][k] & AMP
    assert samples["flags"][k - 1] & AMP
    frozen = np.arange(len(t)) > j
    frozen[k + 1 :] = False
    before = np.arange(len(t)) < j
    assert frozen.sum() == 201 and before.sum() > 300
    assert np.ptp(samples["accel_v"][frozen]) == 0.0  # frozen
    assert np.ptp(samples["accel_v"][before]) > 0.0  # alive (noise and motion) before
    inject(client, "clear")
    client.call("reset")
    assert client.status()["state"] == "ACTIVE"
