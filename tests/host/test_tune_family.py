"""``lsctl tune`` end to end on three fixed stages of the family it was not tuned for.

Real processes: for each stage a simulated target on its virtual clock with the
stage's plant file (Table 2 as ``params``, the truth in ``sim:``,
``host.stage_family``), a uvicorn host, the tune procedure over HTTP. The bars:

- nothing trips: the target is never in FAULT, and a move predicted to trip is
  refused before it starts (with an explicit velocity) or replaced by the fastest
  feasible one (``--velocity auto``), which the result says;
- with ``--controller design`` the seed's "at least 94 % removed for every load"
  (the seed's metric, from ground truth), and the designed controller reported;
- on a simulated stage the identification shows the simulator's truth beside
  each estimate (error in %).
"""

from __future__ import annotations

import pytest

from common.errors import LimitError
from host.http_client import HostClient
from host.stack import LocalStack, StackConfig
from host.stage_family import draw_stage
from host.tune import TuneConfig, tune

pytestmark = pytest.mark.slow

#: Stages of the family whose seed's PD at 1 m/s is predicted to trip (the bench's
#: seeds 1 and 2: peak speed 1.31 and 1.11 m/s on the stage itself at 1 m/s).
FAST_STAGE, DESIGN_STAGE, REFUSED_STAGE = 1, 2, 8


def _run(tmp, seed: int, **fields):
    stage = draw_stage(seed)
    target_yaml = stage.write(tmp / stage.name)
    token = f"family-token-{seed}"
    cfg = StackConfig(
        data_dir=tmp / stage.name / "stack",
        virtual_clock=True,
        token=token,
        target_args=["--config", str(target_yaml)],
    )
    lines: list[str] = []
    stack = LocalStack(cfg).start(timeout_s=90.0)
    try:
        with HostClient(stack.base_url, token) as client:
            try:
                result = tune(
                    client,
                    TuneConfig(
                        out_dir=tmp / stage.name / "out",
                        mode_loads_kg=stage.mode_loads_kg,
                        verify_loads_kg=stage.verify_loads_kg,
                        **fields,
                    ),
                    lines.append,
                )
            except LimitError as err:
                result = err
            status = client.status()
    finally:
        stack.stop()
    return stage, result, status, lines


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("fam-default"), FAST_STAGE)


@pytest.fixture(scope="module")
def design_run(tmp_path_factory):
    return _run(
        tmp_path_factory.mktemp("fam-design"), DESIGN_STAGE, controller_mode="design", sysid=False
    )


def test_defaults_slow_a_move_predicted_to_trip_and_nothing_trips(default_run):
    _stage, result, status, lines = default_run
    assert status["state"] != "FAULT" and not status.get("fault"), status
    moves = result.moves
    assert moves["velocity_requested_m_s"] == 1.0 and moves["replaced"] is True
    assert 0.3 < moves["velocity_m_s"] < 1.0
    assert "predicted to trip" in moves["why"] and "peak base speed" in moves["why"]
    assert any("replaced by the fastest feasible" in line for line in lines)
    # every move was checked before it started, and none was predicted to trip
    started = [c for c in moves["checks"] if not c["violations"]]
    assert len(started) == len(moves["checks"])
    assert moves["limits"]["speed_max_m_s"] == 1.25
    assert "sim.encoder.max_speed_m_s" in moves["limits"]["encoder_source"]
    assert len(result.loads) == 3


def test_defaults_show_the_truth_beside_each_estimate(default_run):
    stage, result, _, _ = default_run
    assert result.truth["k_t"] == pytest.approx(stage.truth["k_t"])
    compared = result.sysid["truth"]
    assert set(compared) >= {"m_b", "b_b", "k_t", "k_m"}
    for name, row in compared.items():
        true = stage.truth.get(name, row["truth"])
        assert row["truth"] == pytest.approx(true), name
        assert row["error_pct"] == pytest.approx(100 * (row["estimate"] - true) / true), name


def test_defaults_choose_the_shaper_on_the_identified_model(default_run):
    # --method auto is the default: the fit is credible (its modes agree with the
    # free responses'), the shaper is the model-based choice, predicted on the
    # gray-box loop with the fit's friction, and the result has per load both
    # predictions and the measured reduction
    _stage, result, _, lines = default_run
    assert result.sysid["usable"] is True, result.sysid.get("mode_check")
    assert all(row["agrees"] for row in result.sysid["mode_check"])
    choice = result.shaper_choice
    assert choice is not None and "method auto (model-based" in result.shaper_explanation
    assert any("coulomb_n" in note for note in choice["notes"]), choice["notes"]
    assert len(choice["per_load"]) == len(result.loads) == 3
    for row, load in zip(choice["per_load"], result.loads, strict=True):
        assert row["measured_reduction_pct"] == load.reduction_pct
        assert row["seed_predicted_reduction_pct"] > 0
        # the chosen one is predicted to meet the choice's 96 %; measured, the seed's bar
        assert row["predicted_reduction_pct"] >= 96.0, row
        assert load.reduction_pct >= 94.0, row
    assert not any("without a credible" in line for line in lines)


def test_a_designed_controller_removes_94_percent_at_every_load(design_run):
    _stage, result, status, _ = design_run
    assert not status.get("fault"), status
    ctrl = result.controller
    assert ctrl["mode"] == "design" and ctrl["feasible"] is True
    assert ctrl["closed_loop"]["stable"] is True
    assert ctrl["peak_command_v"] > 0 and ctrl["peak_speed_m_s"] < 1.125
    for load in result.loads:
        assert load.reduction_pct >= 94.0, load
        assert load.unshaped_vibration_m > 0.02, load


def test_an_explicit_velocity_predicted_to_trip_is_refused_before_it_starts(tmp_path):
    _stage, result, status, lines = _run(
        tmp_path, REFUSED_STAGE, velocity_m_s=1.0, velocity_auto=False, measure_modes=False,
        sysid=False,
    )  # fmt: skip
    assert isinstance(result, LimitError), result
    text = result.message
    assert result.field == "velocity_m_s"
    assert "not started" in text and "peak base speed" in text and "1.25 m/s" in text
    assert "the fastest feasible velocity is" in text
    assert not status.get("fault"), status
    assert not any(line.startswith("unshaped") for line in lines)  # no verification move ran
