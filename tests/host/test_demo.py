"""``lsctl demo --fast``: the seed scenario end to end (issue 4, "Must show").

Runs the real console script: a simulated target process and a uvicorn host
process on loopback, the tune procedure over HTTP, the pipeline's analysis.
The bar is the issue's (every load's shaped residual vibration at most 10 % of
its unshaped one) and the seed's hardware result: "the shaper removed at least
94% of vibration for all loading conditions". The virtual clock makes the run
deterministic, so the figures do not vary from run to run. The run is shared with
tests/test_packaging.py (tests/_wheel.py): the same demo, from the installed wheel.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

#: the demo run of tests/_wheel.py (the wheel built, installed, the demo: ~3 min loaded) is
#: set up inside the first test that asks for it
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


@pytest.fixture(scope="module")
def demo(demo_run: tuple[dict, Path]) -> tuple[dict, Path]:
    """``(table, out)`` of one ``lsctl demo --fast --json`` run: tests/_wheel.py's, from
    the wheel that tests/test_packaging.py installs (the editable install's offline)."""
    return demo_run


def test_every_load_loses_at_least_94_percent_of_its_vibration(demo):
    table, _ = demo
    assert len(table["loads"]) >= 3  # unloaded and at least two loads
    for row in table["loads"]:
        assert row["unshaped_vibration_m"] > 0.02, row  # the seed's baseline was 10.1 cm
        assert row["shaped_vibration_m"] <= 0.10 * row["unshaped_vibration_m"], row
        assert row["reduction_pct"] >= 94.0, row  # the seed's "at least 94%"
        assert row["reduction_pct"] == pytest.approx(
            100 * (1 - row["shaped_vibration_m"] / row["unshaped_vibration_m"])
        )


def test_json_has_the_design_shape(demo):
    table, out = demo
    assert set(table) >= {"loads", "shaper", "report_dir"}
    for row in table["loads"]:
        assert set(row) == {
            "tip_mass_kg",
            "unshaped_vibration_m",
            "shaped_vibration_m",
            "reduction_pct",
        }
    assert Path(table["report_dir"]) == out.resolve()
    # tune's default shaper choice, --method auto: the model-based one, on the
    # identified flexible-nl model (credible: its modes agree with the free responses')
    choice = table["shaper_choice"]
    assert choice is not None and table["sysid"]["usable"] is True
    assert choice["meets_target"] is True
    assert [row["tip_mass_kg"] for row in choice["per_load"]] == [
        row["tip_mass_kg"] for row in table["loads"]
    ]
    for row in choice["per_load"]:
        assert row["predicted_reduction_pct"] >= 96.0, row  # the choice's target
        assert "seed_predicted_reduction_pct" in row
    assert len(table["shaper"]["impulses"]) >= 4  # at least two modes convolved
    assert table["modes_source"] == "measured by free response"


def test_measured_modes_are_near_the_seeds_table3(demo):
    # Table 3: unloaded f_d 2.500 Hz, fully loaded 1.829 Hz (the simulated stage is
    # calibrated to the lab's; docs/simulated-stage.md says how close it is).
    table, _ = demo
    unloaded, loaded = table["modes"][0], table["modes"][-1]
    assert unloaded["damped_freq_hz"] == pytest.approx(2.5, rel=0.05)
    assert loaded["damped_freq_hz"] == pytest.approx(1.829, rel=0.05)
    # designed for the decay while the base still moves (host/tune.py, mode_regime)
    assert [m["regime"] for m in table["modes"]] == ["base_moving", "base_moving"]


def test_the_preliminary_step_identifies_the_mass_damper(demo):
    # the seed's Table 1 procedure (eq. (1), open-loop constant voltage); its time
    # constant M/b was 13/61 = 0.21 s on the lab's stage. Here the check is the fit's
    # own consistency: the identified M/b and K_m/b against the run it came from.
    table, out = demo
    pre = table["preliminary_sysid"]
    assert pre["model"] == "mass-damper" and pre["fixed"] == {"m": pytest.approx(12.8 + 1.481)}
    assert pre["fit"]["nrmse"] < 0.02
    assert 0.1 < pre["time_constant_s"] < 0.4
    from pipelines.io import load_run

    df, _, _ = load_run(out / "runs" / f"{pre['run_id']}.mcap")
    t = df["t_s"].to_numpy() - df["t_s"].iloc[0]
    base = df["base_m"].to_numpy()
    during = t < pre["step_s"] - 1e-9
    v_end = (base[during][-1] - base[during][-201]) / 0.2  # the last 0.2 s of the step
    assert abs(pre["speed_per_volt_m_s_v"] * pre["voltage_v"] - v_end) < 0.1 * abs(v_end)


def test_report_directory_has_runs_reports_and_index(demo):
    table, out = demo
    index = (out / "index.html").read_text()
    assert "from the open-loop step (Table 1)" in index and "from the unshaped ramp" in index
    assert json.loads((out / "summary.json").read_text())["loads"] == table["loads"]
    runs = list((out / "runs").glob("*.mcap"))
    # the open-loop step and the move back, free responses, verification moves
    assert len(runs) == 2 + 2 + 2 * len(table["loads"])
    for row in table["loads"]:
        sub = out / f"m_t-{row['tip_mass_kg']:.3f}"
        assert (sub / "report.html").exists() and (sub / "report.json").exists()
