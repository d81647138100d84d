"""The open-loop voltage step (profile ``step``): the seed's preliminary system ID.

The seed: "The model parameters M and b, and K_m in equation (1) were estimated by
applying a constant voltage to the amplifier, recording the output from the
encoder" (Table 1). The loop applies ``step.voltage_v`` with the controller out of
the loop until ``step.duration_s`` or ``position_m``, then holds closed-loop where
the base is. References: the terminal speed of a mass-damper, v = K_m u / b, and
the pipeline's mass-damper fit recovering the sim's own behaviour from its run.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import LimitError, ValidationError
from common.wire import FLAG_BITS
from tests.target.conftest import loop_events, loop_samples, plan_move, run_ticks

MOVING = FLAG_BITS["moving"]
STEP = {"voltage_v": 2.0, "duration_s": 1.5}


def _step_move(loop, **fields):
    fields = {"position_m": 0.8, "profile": "step", "step": STEP, "dwell_s": 1.0, **fields}
    loop.start_move(plan_move(loop, **fields))
    run_ticks(loop)
    return loop_samples(loop), [e[2] for e in loop_events(loop) if e[1] == "event"]


def test_the_step_applies_its_voltage_open_loop_then_holds(sim_loop):
    loop = sim_loop()
    samples, events = _step_move(loop)
    assert loop.last_move["state"] == "done", loop.last_move
    (end,) = [e for e in events if e["type"] == "step_end"]
    assert end["reason"] == "duration" and end["step_s"] == pytest.approx(1.5, abs=1e-9)
    t = samples["t_s"] - samples["t_s"][0]
    during = t < end["step_s"] - 1e-9
    # exactly the voltage, every tick of the step; the reference is the base (no error)
    assert np.all(samples["u_v"][during] == 2.0)
    assert np.all(samples["err_m"][during] == 0.0)
    assert np.all(samples["flags"][during] & MOVING)
    # the base ran up to a terminal speed in the voltage's direction
    v = np.diff(samples["base_m"][during]) / np.diff(t[during])
    assert 0.1 < np.median(v[-200:]) < 1.0
    # then the loop closed where the base was and held it
    after = ~during
    hold = end["position_m"]
    assert np.all(samples["ref_m"][after] == hold)
    assert samples["base_m"][-1] == pytest.approx(hold, abs=0.02)
    assert loop.hold_m == hold
    assert loop.last_move["duration_s"] == pytest.approx(2.5, abs=2e-3)  # step + dwell


def test_the_step_ends_at_its_position_bound(sim_loop):
    loop = sim_loop()
    samples, events = _step_move(loop, position_m=0.1)
    (end,) = [e for e in events if e["type"] == "step_end"]
    assert end["reason"] == "position"
    assert 0.1 <= end["position_m"] < 0.101  # the first tick at or past the bound
    assert end["step_s"] < 1.5
    # the stage stopped near the bound, inside the travel limits
    assert abs(samples["base_m"][-1] - 0.1) < 0.02


def test_a_negative_voltage_steps_the_other_way(sim_loop):
    loop = sim_loop()
    loop.start_move(plan_move(loop, position_m=0.6, dwell_s=0.5))
    run_ticks(loop)
    first = loop.written
    samples, events = _step_move(loop, position_m=0.2, step={"voltage_v": -2.0})
    (end,) = [e for e in events if e["type"] == "step_end"]
    step = samples[first : first + round(end["step_s"] * 1000)]
    assert np.all(step["u_v"] == -2.0)
    assert step["base_m"][-1] < step["base_m"][0] - 0.1
    assert end["position_m"] < 0.6


def test_a_stop_during_the_step_closes_the_loop_where_the_base_is(sim_loop):
    loop = sim_loop()
    loop.start_move(plan_move(loop, position_m=0.8, profile="step", step=STEP, dwell_s=1.0))
    run_ticks(loop, 500)
    base = loop.base_m
    loop.stop_move("operator")
    run_ticks(loop)
    assert loop.last_move["state"] == "aborted"
    samples = loop_samples(loop)
    assert samples["u_v"][-1] != 2.0
    assert loop.hold_m == pytest.approx(base, abs=1e-3)
    assert abs(samples["base_m"][-1] - base) < 0.02  # braked near where it was stopped


def test_a_trip_during_the_step_zeroes_the_output(sim_loop):
    loop = sim_loop()
    loop.start_move(plan_move(loop, position_m=0.8, profile="step", step=STEP))
    run_ticks(loop, 300)
    loop.estop()
    run_ticks(loop, 5)
    assert loop.last_move["state"] == "failed"
    samples = loop_samples(loop)
    assert samples["u_v"][-1] == 0.0 and not loop.amp_enabled


@pytest.mark.parametrize(
    ("fields", "error", "text"),
    [
        ({"step": None}, ValidationError, "profile step needs step"),
        ({"step": {"voltage_v": 12.0}}, LimitError, "|step.voltage_v| 12 exceeds the limit"),
        ({"step": {"voltage_v": 0.0}}, ValidationError, "step.voltage_v must not be 0"),
        ({"position_m": -0.01}, ValidationError, "not in the direction step.voltage_v 2"),
        ({"position_m": 2.0}, LimitError, "position_m 2 exceeds the limit travel_max_m"),
        ({"shaper": "pickplace"}, ValidationError, "a shaper does not apply to profile step"),
    ],
)
def test_bad_steps_are_refused_and_change_nothing(sim_loop, fields, error, text):
    loop = sim_loop()
    fields = {"position_m": 0.8, "profile": "step", "step": STEP, **fields}
    with pytest.raises(error, match=text.replace("|", r"\|")):
        plan_move(loop, **fields)
    assert loop.move is None and loop.written == 0


def test_the_mass_damper_fit_of_a_step_run_predicts_its_terminal_speed(sim_loop):
    # eq. (1) of the seed, K_m/(M s² + b s): the terminal speed is K_m u / b
    from pipelines.sysid.linear import identify_mass_damper

    loop = sim_loop()
    samples, events = _step_move(loop)
    (end,) = [e for e in events if e["type"] == "step_end"]
    t = samples["t_s"] - samples["t_s"][0]
    during = t < end["step_s"] - 1e-9
    result = identify_mass_damper(
        t[during], samples["u_v"][during].astype(float), samples["base_m"][during], fix={"m": 14.3}
    )
    p = result.params
    v = np.diff(samples["base_m"][during]) / 1e-3
    assert p["k_m"] * 2.0 / p["b"] == pytest.approx(np.median(v[-200:]), rel=0.05)
    assert result.fit["nrmse"] < 0.02
