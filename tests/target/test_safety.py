"""Safety trips of the loop on the simulated stage: each one zeroes the output and
disables the amplifier in the tick it is detected, and says why.

The loop runs in-process on a virtual clock (no threads), so the tick of each
trip is exact; the Zenoh-level view of E-stop and host loss (status and the
recording's events channel) is in test_service.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.schemas import LimitsFile, WatchdogParams
from common.wire import FLAG_BITS
from target.lifecycle import State
from target.safety import Safety
from tests.target.conftest import loop_events, loop_samples, plan_move, run_ticks

FAULT = FLAG_BITS["fault"]
AMP = FLAG_BITS["amp_enabled"]


def _check_trip(loop, code: str, first_fault_seq: int | None = None) -> np.ndarray:
    """The first FAULT sample has u 0 and the amplifier off; the one before was live."""
    s = loop_samples(loop)
    faulted = np.flatnonzero(s["flags"] & FAULT)
    assert faulted.size, "no tick faulted"
    k = int(faulted[0])
    if first_fault_seq is not None:
        assert k == first_fault_seq
    assert s["u_v"][k] == 0.0
    assert not s["flags"][k] & AMP
    assert s["flags"][k - 1] & AMP and not s["flags"][k - 1] & FAULT
    assert np.all(s["u_v"][k:] == 0.0) and not np.any(s["flags"][k:] & AMP)
    assert not loop.driver.enabled
    st = loop.status()
    assert st["state"] == "FAULT"
    assert st["fault"]["code"] == code
    assert st["fault"]["seq"] == k
    events = [e[2] for e in loop_events(loop) if e[1] == "event"]
    faults = [e for e in events if e["type"] == "fault"]
    assert [e["code"] for e in faults] == [code]
    return s


def test_following_error_trip(sim_loop):
    # The seed's ramp lags its reference by up to ~0.1 m (the 0.45 m move peaks at
    # 0.097 m on this stage); a 0.05 m bound must trip during the ramp.
    loop = sim_loop(limits=LimitsFile(name="tight", following_error_max_m=0.05))
    loop.start_move(plan_move(loop, position_m=0.45, dwell_s=1.0))
    run_ticks(loop)
    s = _check_trip(loop, "following_error")
    k = int(np.flatnonzero(s["flags"] & FAULT)[0])
    assert abs(s["err_m"][k]) > 0.05 >= np.abs(s["err_m"][:k]).max()
    assert loop.last_move["state"] == "failed"
    assert "following_error" in loop.last_move["reason"]
    assert "0.05" in loop.status()["fault"]["message"]  # the bound is named


def test_travel_limit_trip(sim_loop):
    # A 0.45 m unshaped ramp overshoots to ~0.49 m on the sim stage (tip mode).
    loop = sim_loop(limits=LimitsFile(name="short", travel_max_m=0.47))
    loop.start_move(plan_move(loop, position_m=0.45, dwell_s=2.0))
    run_ticks(loop)
    s = _check_trip(loop, "travel_limit")
    k = int(np.flatnonzero(s["flags"] & FAULT)[0])
    assert s["base_m"][k] > 0.47 >= s["base_m"][:k].max()


@pytest.mark.parametrize(
    ("kind", "code"), [("nan", "sensor_nan"), ("over-speed", "encoder_overspeed")]
)
def test_sensor_fault_trips_in_the_same_tick(sim_loop, kind, code):
    loop = sim_loop()
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=1.0))
    run_ticks(loop, 300)
    loop.driver.inject_fault(kind)  # hardware stand-in: the encoder goes bad now
    run_ticks(loop)
    _check_trip(loop, code, first_fault_seq=300)
    assert loop.last_move["state"] == "failed"


def test_estop_between_ticks(sim_loop):
    loop = sim_loop()
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=1.0))
    run_ticks(loop, 500)
    loop.estop()  # what the mailbox runs for cmd/estop
    assert not loop.driver.enabled  # immediately, before the next tick
    run_ticks(loop)
    _check_trip(loop, "estop", first_fault_seq=500)


def test_host_lost_stops_then_faults(sim_loop):
    limits = LimitsFile(name="wd", watchdog=WatchdogParams(action="stop", timeout_s=0.1))
    loop = sim_loop(limits=limits)
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=1.0, host_id="h1"))
    run_ticks(loop, 300)
    loop.host_presence("other", alive=False)  # not the host of this move: ignored
    loop.host_presence("h1", alive=False)
    run_ticks(loop)
    s = _check_trip(loop, "host_lost")
    k = int(np.flatnonzero(s["flags"] & FAULT)[0])
    # controlled stop: decelerate at accel_max (20 m/s^2) from 1 m/s after the
    # 0.1 s grace, i.e. the raw reference stops ~0.025 m past where it was.
    ref = s["ref_raw_m"]
    assert 0.39 < ref[k] < 0.45
    assert np.all(np.diff(ref[400:k]) >= -1e-12)  # never runs backwards
    assert loop.last_move["state"] == "aborted"


def test_host_lost_with_finish_completes_the_move(sim_loop):
    limits = LimitsFile(name="wd", watchdog=WatchdogParams(action="finish", timeout_s=0.1))
    loop = sim_loop(limits=limits)
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=1.0, host_id="h1"))
    run_ticks(loop, 300)
    loop.host_presence("h1", alive=False)
    run_ticks(loop)
    assert loop.lifecycle.state is State.ACTIVE
    assert loop.last_move["state"] == "done"
    types = [e[2]["type"] for e in loop_events(loop) if e[1] == "event"]
    assert "host_gone" in types and "watchdog" in types


def test_host_back_within_timeout_cancels_the_watchdog(sim_loop):
    limits = LimitsFile(name="wd", watchdog=WatchdogParams(action="stop", timeout_s=0.2))
    loop = sim_loop(limits=limits)
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=0.5, host_id="h1"))
    run_ticks(loop, 300)
    loop.host_presence("h1", alive=False)
    run_ticks(loop, 100)
    loop.host_presence("h1", alive=True)
    run_ticks(loop)
    assert loop.last_move["state"] == "done"


def test_reset_leaves_fault_and_holds_where_the_stage_is(sim_loop):
    loop = sim_loop()
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=1.0))
    run_ticks(loop, 500)
    loop.estop()
    run_ticks(loop, 1500)
    assert loop.lifecycle.state is State.FAULT
    loop.reset()
    assert loop.lifecycle.state is State.ACTIVE
    assert loop.driver.enabled
    assert loop.hold_m == loop.driver.read().base_m
    loop.start_move(plan_move(loop, move_id="m2", position_m=0.0, dwell_s=0.5))
    run_ticks(loop)
    assert loop.last_move["state"] == "done"


def test_safety_unit_checks():
    # Direct checks of the per-tick conditions, one at a time (LimitsFile defaults:
    # travel [-0.05, 1.45] m, 1.25 m/s, following error 0.25 m, ±10 V).
    s = Safety(LimitsFile(name="d"), 1e-3, encoder_max_speed_m_s=1.25)
    assert s.check_sensors(0.0, 0.0, True, "") == ""
    assert s.check_sensors(0.0011, 0.0, True, "") == ""  # 1.1 m/s
    assert s.check_sensors(0.0024, 0.0, True, "") == "encoder_overspeed"  # 1.3 m/s
    s = Safety(LimitsFile(name="d", velocity_max_m_s=0.5), 1e-3)
    s.rebase(0.0)
    assert s.check_sensors(0.0006, 0.0, True, "") == "velocity_limit"
    assert "0.5" in s.message
    s.rebase(1.46)
    assert s.check_sensors(1.46, 0.0, True, "") == "travel_limit"
    assert s.check_sensors(math.nan, 0.0, True, "") == "sensor_nan"
    assert s.check_sensors(0.0, math.inf, True, "") == "sensor_nan"
    assert s.check_sensors(0.0, 0.0, False, "io timeout") == "sensor_fault"
    assert s.check_following(0.2501) == "following_error"
    assert s.check_following(-0.2499) == ""
    assert s.clamp(12.0) == 10.0 and s.clamp(-12.0) == -10.0 and s.clamp(3.0) == 3.0


def test_stuck_accelerometer_check_counts_identical_readings():
    # accel_stuck_s = 0.005 s at 1 kHz: the 5th repeat of one reading trips, a change
    # restarts the count, rest_accel forgets it, 0 turns the check off.
    s = Safety(LimitsFile(name="d", accel_stuck_s=0.005), 1e-3)
    assert [s.check_accel(0.25) for _ in range(5)] == [""] * 5  # first + 4 repeats
    assert s.check_accel(0.25) == "sensor_stuck"
    assert "0.25 V unchanged for 5 ticks" in s.message
    s.rest_accel()
    readings = [0.1, 0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.2, 0.2]  # never 5 repeats in a row
    assert all(s.check_accel(v) == "" for v in readings)
    off = Safety(LimitsFile(name="d", accel_stuck_s=0.0), 1e-3)
    assert all(off.check_accel(0.0) == "" for _ in range(10_000))


def test_move_from_an_unseen_host_starts_the_watchdog_at_once(sim_loop):
    # The host's token never reached the target (or is already gone): the move
    # runs on the watchdog's grace time from its first tick.
    limits = LimitsFile(name="wd", watchdog=WatchdogParams(action="stop", timeout_s=0.1))
    loop = sim_loop(limits=limits)
    ms = plan_move(loop, position_m=1.0, dwell_s=1.0, host_id="ghost")
    ms.host_alive = False
    loop.start_move(ms)
    run_ticks(loop)
    _check_trip(loop, "host_lost")
    assert loop.last_move["state"] == "aborted"
