"""The loop on the simulated stage: the seed scenario, the virtual clock, swaps, failures."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest

from common.errors import StateError
from common.schemas import DeployCommand
from common.wire import FLAG_BITS
from target.deployment import build_active
from target.lifecycle import State
from tests.target.conftest import (
    RATE_HZ,
    example_docs,
    fetch_run,
    load_example,
    loop_samples,
    plan_move,
    read_run,
    run_ticks,
    start_target_process,
)

SHAPED = FLAG_BITS["shaped"]
MOVING = FLAG_BITS["moving"]


def _residual_vibration_m(samples: np.ndarray, final_m: float) -> float:
    """The seed's measure (Vibration Sensitivity Routine, ``max(yt(kc:end)-1)``): the
    largest tip deflection past the final position once the reference has arrived,
    from ground truth ``tip_m``."""
    arrived = np.flatnonzero(samples["ref_m"] >= final_m - 1e-12)[0]
    return float((samples["tip_m"][arrived:] - final_m).max())


def _seed_move(sim_loop, shaped: bool) -> np.ndarray:
    loop = sim_loop(shaper=load_example("pickplace.yaml") if shaped else None)
    loop.start_move(
        plan_move(
            loop,
            position_m=1.0,
            velocity_m_s=1.0,
            dwell_s=3.0,
            shaper="pickplace" if shaped else None,
        )
    )
    run_ticks(loop)
    assert loop.last_move["state"] == "done"
    return loop_samples(loop)


def test_seed_scenario_shaper_removes_at_least_90_percent(sim_loop):
    # The seed: ramp 0 -> 1 m at 1 m/s, unloaded tip; ZV(2.500 Hz, 0.0178) * ZVD(1.829 Hz,
    # 0.0582) removed >= 94% on the lab's stage. The sim stage (friction, support mode,
    # quantisation) must show >= 90%.
    unshaped = _seed_move(sim_loop, shaped=False)
    shaped = _seed_move(sim_loop, shaped=True)
    vib_u = _residual_vibration_m(unshaped, 1.0)
    vib_s = _residual_vibration_m(shaped, 1.0)
    # The seed's unshaped baseline was 10.1 cm (accelerometer); the model gives ~9 cm.
    assert 0.05 < vib_u < 0.15
    assert vib_s <= 0.1 * vib_u
    assert not np.any(unshaped["flags"] & SHAPED) and np.all(shaped["flags"] & SHAPED)
    # The shaped reference arrives one shaper duration (747 ms) after the ramp ends.
    arrive_u = np.flatnonzero(unshaped["ref_m"] >= 1.0 - 1e-12)[0]
    arrive_s = np.flatnonzero(shaped["ref_m"] >= 1.0 - 1e-12)[0]
    assert arrive_s - arrive_u == pytest.approx(747, abs=1)


def test_deploy_is_refused_during_a_move_and_swapped_between(sim_loop):
    loop = sim_loop()
    new = build_active(loop.active, DeployCommand(shaper=load_example("pickplace.yaml")), RATE_HZ)
    loop.start_move(plan_move(loop, position_m=0.2, dwell_s=0.2))
    run_ticks(loop, 10)
    with pytest.raises(StateError, match="move is in progress"):
        loop.apply_active(new)
    assert loop.active.shaper is None
    run_ticks(loop)
    assert loop.apply_active(new)["active"]["shaper"] == "pickplace"
    assert loop.active is new


class _Exploding:
    saturated = False

    def step(self, err_m: float) -> float:
        raise ZeroDivisionError("boom")

    def reset(self) -> None:
        pass


def test_an_exception_in_the_tick_becomes_fault_not_a_crash(sim_loop):
    loop = sim_loop()
    run_ticks(loop, 5)
    loop.active.controller = _Exploding()
    run_ticks(loop, 5)  # must not raise
    st = loop.status()
    assert st["state"] == "FAULT"
    assert st["fault"]["code"] == "internal" and "boom" in st["fault"]["message"]
    assert not loop.driver.enabled
    assert loop.written == 10  # the failing ticks still wrote their samples


def test_virtual_clock_stands_still_while_idle(sim_loop):
    loop = sim_loop()
    stop = threading.Event()
    th = threading.Thread(target=loop.run, args=(stop,))
    th.start()
    try:
        time.sleep(0.2)
        assert loop.written == 0  # idle: no ticks, no CPU
        loop.call(lambda: loop.start_move(plan_move(loop, position_m=0.1, dwell_s=0.5)))
        deadline = time.monotonic() + 20
        while loop.busy() and time.monotonic() < deadline:
            loop.consumed = loop.written  # stand in for the publisher
            time.sleep(0.01)
        n = loop.written
        time.sleep(0.1)
        # 0.1 s ramp + 0.5 s dwell: ticks 0..599 belong to the move, tick 600 ends it
        assert loop.written == n == 100 + 500 + 1
        assert loop.lifecycle.state is State.ACTIVE
    finally:
        stop.set()
        th.join(5)


def test_virtual_clock_counts_every_tick_and_times_every_16th(sim_loop):
    loop = sim_loop()
    run_ticks(loop, 1000)
    st = loop.status()["timing"]
    assert st["ticks"] == 1000 and st["overruns"] == 0
    assert loop.stats.tet.count == 1000 // 16 + 1  # seq 0, 16, ..., 992
    assert st["tet_us"]["max"] > 0.0
    assert st["lateness_us"] == {"p50": 0.0, "p99": 0.0, "max": 0.0}


def _run_seed_on_fresh_target(tmp_path, name):
    import zenoh

    from tests.target.conftest import TargetClient, client_config, wait_alive

    tp = start_target_process(tmp_path / name, virtual=True, stage_id="det")
    session = zenoh.open(client_config(tp.endpoint))
    try:
        wait_alive(session, "det")
        client = TargetClient(session, "det")
        client.call("deploy", example_docs("pickplace.yaml"))
        started = client.call(
            "move",
            {"move_id": "d1", "position_m": 1.0, "shaper": "pickplace", "tip_mass_kg": 1.77},
        )
        assert client.wait_move("d1")["state"] == "done"
        path = fetch_run(client, started["run_id"], tmp_path / f"{name}.mcap")
    finally:
        session.close()
        tp.kill(signal.SIGTERM)
    return read_run(path)[0]


@pytest.mark.slow
def test_virtual_clock_runs_are_bit_identical(tmp_path):
    a = _run_seed_on_fresh_target(tmp_path, "a")
    b = _run_seed_on_fresh_target(tmp_path, "b")
    assert len(a) == 1000 + 747 + 3000
    assert a.tobytes() == b.tobytes()
    assert np.all(a["tet_us"] == 0) and np.all(a["late_us"] == 0)
    # ...and not trivially so: the accelerometer noise and the motion are in there
    assert np.std(a["accel_v"]) > 0 and a["tip_m"].max() > 0.99


def test_stop_is_a_controlled_stop(sim_loop):
    loop = sim_loop(shaper=load_example("pickplace.yaml"))
    loop.start_move(plan_move(loop, position_m=1.0, dwell_s=1.0, shaper="pickplace"))
    run_ticks(loop, 400)
    assert loop.stop_move()["stopped"] is True
    run_ticks(loop)
    s = loop_samples(loop)
    assert loop.last_move["state"] == "aborted"
    assert loop.lifecycle.state is State.ACTIVE and loop.driver.enabled
    # From 1 m/s at 20 m/s^2 (LimitsFile.accel_max_m_s2) the raw reference stops
    # within v^2 / 2a = 0.025 m of where it was (0.399 m at tick 399), then holds.
    raw = s["ref_raw_m"]
    assert raw[399] == pytest.approx(0.399)
    assert raw[-1] == pytest.approx(0.399 + 0.025, abs=0.002)
    assert np.all(np.diff(raw) >= -1e-12)
    # the shaped reference settles there one shaper duration later; the stage holds it
    assert s["ref_m"][-1] == pytest.approx(raw[-1], abs=1e-9)
    assert loop.hold_m == pytest.approx(raw[-1], abs=1e-9)
    assert loop.stop_move()["stopped"] is False  # nothing left to stop


def test_timing_stats_add_counts_as_the_histograms_own_add():
    """TimingStats.add inlines Histogram.add (the loop's per-tick cost): the same bins,
    counts and maxima for values in every bin width, on the edges, below 0, past the
    last edge and NaN (which lands in the last bin, as Histogram.add puts it)."""
    from target.stats import HIST_MAX_US, Histogram, TimingStats

    values = [-3.0, 0.0, 0.4, 1.0, 255.999, 256.0, 257.5, 2559.9, 2560.0, 2561.0,
              HIST_MAX_US - 0.01, HIST_MAX_US, 1e9, float("nan"), 12.5, 12.5]  # fmt: skip
    stats = TimingStats()
    tet, late = Histogram(), Histogram()
    for k, v in enumerate(values):
        w = values[-1 - k]
        stats.add(v, w)
        tet.add(v)
        late.add(w)
    for got, want in ((stats.tet, tet), (stats.lateness, late)):
        assert list(got._bins) == list(want._bins)
        assert got.count == want.count == len(values)
        assert got.max_us == want.max_us == 1e9
    assert stats.ticks == len(values)
