"""The pure decisions of ``lsctl tune`` (``pipelines.tune_decisions``,
``pipelines.controller_choice``), offline.

References: the closed-loop modes of eq. (3) with the seed's PD, eq. (2)
(``common.models.closed_loop_modes``, the appendix's ``eig(d2c(feedback(...)))``);
the simulated stage's truth is its plant file's ``sim`` section
(``target.sim_plant``); the seed's Table 2 and the default ``sim`` values of
docs/simulated-stage.md (b_b 70, b_t 0.83, k_t 365, Coulomb 4 N, c_q 10,
no-load speed 3.5 m/s, tip 1.481 kg).
"""

from __future__ import annotations

import math

import pytest

from common import lab_defaults as lab
from common.lab_defaults import seed_controller_doc
from common.models import FlexibleParams
from common.models.closed_loop import closed_loop_modes
from common.schemas import dump_yaml, parse_document
from host.stage_family import draw_stage
from pipelines.controller_choice import design_for_moves
from pipelines.move_feasibility import MoveLimits, MoveMargins
from pipelines.tune_decisions import (
    check_model_modes,
    compare_to_truth,
    seed_shaper,
    sim_truth,
    spring_from_modes,
)
from target.sim_plant import default_plant

# the default limits (common.lab_defaults) and the seed's PD, eq. (2)
LIMITS = MoveLimits(
    lab.TRAVEL_MIN_M,
    lab.TRAVEL_MAX_M,
    lab.ENCODER_MAX_SPEED_M_S,
    "velocity_max_m_s",
    lab.FOLLOWING_ERROR_MAX_M,
    lab.OUTPUT_LIMIT_V,
)
SEED_CONTROLLER = seed_controller_doc()


def _tip_mode_hz(params: FlexibleParams) -> float:
    modes = closed_loop_modes(params, parse_document(SEED_CONTROLLER, expected_kind="controller"))
    # the tip's mode: the one nearest the base-held spring-mass frequency
    f0 = (params.k_t / params.m_t) ** 0.5 / 6.283185307179586
    return min((m for m in modes.modes if 0 < m.zeta < 1), key=lambda m: abs(m.freq_hz - f0))


def test_the_spring_is_found_from_the_closed_loop_modes():
    # modes computed on eq. (3) with the seed's PD: the spring that reproduces them
    # on the same base is the true one
    truth = FlexibleParams(m_b=12.8, m_t=1.481, b_b=70.0, b_t=0.83, k_t=365.0, k_m=13.0)
    modes = []
    for m_t in (1.481, 2.599):
        mode = _tip_mode_hz(truth.with_tip_mass(m_t))
        modes.append({"tip_mass_kg": m_t, "damped_freq_hz": mode.damped_freq_hz,
                      "zeta": mode.zeta})  # fmt: skip
    md = {"m": 12.8 + 1.481, "b": 70.0, "k_m": 13.0}
    spring = spring_from_modes(md, 1.481, modes, SEED_CONTROLLER)
    assert spring["base_kg"] == pytest.approx(12.8)
    # from the first (unloaded) mode: the loaded one mixes with the rigid-body mode
    assert spring["k_t_n_m"] == pytest.approx(365.0, rel=1e-4)
    assert spring["b_t_n_s_m"] == pytest.approx(0.83, rel=1e-3)


def test_a_fit_with_the_wrong_spring_is_not_credible():
    truth = {"m_b": 12.8, "b_b": 70.0, "b_t": 0.83, "k_t": 365.0, "k_m": 13.0}
    mode = _tip_mode_hz(FlexibleParams(m_t=1.481, **truth))
    modes = [{"tip_mass_kg": 1.481, "damped_freq_hz": mode.damped_freq_hz, "zeta": mode.zeta}]
    ok, rows = check_model_modes(truth, modes, SEED_CONTROLLER)
    assert ok and abs(rows[0]["error_pct"]) < 1e-6
    # a spring 4 x too stiff traded against the masses: its tip mode is ~2 x off
    ok, rows = check_model_modes({**truth, "k_t": 4 * 365.0}, modes, SEED_CONTROLLER)
    assert not ok and rows[0]["error_pct"] > 50


def test_a_loaded_mode_between_the_closed_loop_and_the_base_held_one_is_credible():
    # the demo's loaded free response (lsctl demo --fast, the default simulated stage,
    # tip 2.599 kg): first (base-moving) regime 1.877 Hz, base-stopped 1.885 Hz. On
    # the simulator's own eq. (3) with the seed's PD the tip's closed-loop mode is
    # 1.58 Hz (it mixes with the rigid-body mode) and the base-held one
    # sqrt(k_t/m_t)/2pi = 1.886 Hz: friction holds the base for part of each cycle,
    # so the measurement lies between the two (the earlier check, 15 % of the
    # closed-loop mode alone, refused the exact model: -15.8 %)
    truth = {"m_b": 12.8, "b_b": 70.0, "b_t": 0.83, "k_t": 365.0, "k_m": 13.0}
    loaded = {"tip_mass_kg": 2.599, "damped_freq_hz": 1.877,
              "regimes": [{"name": "base_moving", "damped_freq_hz": 1.877},
                          {"name": "base_stopped", "damped_freq_hz": 1.885}]}  # fmt: skip
    ok, (row,) = check_model_modes(truth, [loaded], SEED_CONTROLLER)
    assert ok and row["agrees"], row
    assert row["model_hz"] < 1.65 and row["error_pct"] == 0.0
    # base-held damped frequency of eq. (3)'s tip: sqrt(k/m - (b/2m)^2) / 2 pi
    held = math.sqrt(365.0 / 2.599 - (0.83 / (2 * 2.599)) ** 2) / (2 * math.pi)
    assert row["held_hz"] == pytest.approx(held, rel=1e-12)  # 1.8859 Hz
    assert row["held_error_pct"] == pytest.approx(100 * (row["held_hz"] - 1.885) / 1.885)
    # a spring 1.5 x too stiff: the base-moving frequency may still fall in the
    # widened interval, but the base-stopped regime is the base-held mode (+22 %)
    ok, (row,) = check_model_modes({**truth, "k_t": 1.5 * 365.0}, [loaded], SEED_CONTROLLER)
    assert not ok and row["held_error_pct"] > 20
    # the wrong valleys tune's fits fell into before the k_t start (-97 %, +274 %)
    for k_t in (0.03 * 365.0, 3.74 * 365.0):
        ok, _ = check_model_modes({**truth, "k_t": k_t}, [loaded], SEED_CONTROLLER)
        assert not ok, k_t


def test_the_truth_is_the_plant_files_sim_section():
    truth = sim_truth(dump_yaml(default_plant()))
    assert truth == {
        "m_b": 12.8, "m_t": 1.481, "b_b": 70.0, "b_t": 0.83, "k_t": 365.0, "k_m": 13.0,
        "coulomb_n": 4.0, "viscous_quadratic_n_s2_m2": 10.0, "no_load_speed_m_s": 3.5,
    }  # fmt: skip
    stage = draw_stage(3)
    fam = sim_truth(stage.plant_yaml())
    for key in ("m_b", "b_b", "b_t", "k_t", "k_m", "coulomb_n"):
        assert fam[key] == pytest.approx(stage.truth[key])
    assert fam["m_t"] == pytest.approx(stage.truth["tip_mass_kg"])
    # a stage that is not simulated has no truth
    no_sim = (
        "kind: plant\nname: real\n"
        "params: {m_b: 12.8, m_t: 1.5, b_b: 45, k_t: 333, b_t: 3.2, k_m: 13}\n"
    )
    assert sim_truth(no_sim) is None
    assert sim_truth(no_sim, driver="sim")["b_b"] == 70.0  # the sim driver's defaults
    rows = compare_to_truth({"k_t": 360.0, "m_t": 2.0, "x": 1.0}, truth, tip_mass_kg=2.019)
    assert rows["k_t"] == {
        "estimate": 360.0,
        "truth": 365.0,
        "error_pct": pytest.approx(-500 / 365),
    }
    assert rows["m_t"]["truth"] == 2.019 and "x" not in rows


def test_the_seed_shaper_is_zv_at_the_first_mode_and_zvd_at_the_last():
    modes = [
        {"tip_mass_kg": 1.481, "damped_freq_hz": 2.5, "zeta": 0.0178},
        {"tip_mass_kg": 2.599, "damped_freq_hz": 1.829, "zeta": 0.0582},
    ]
    shaper, why = seed_shaper(modes, "t")
    assert [(m.method, m.damped_freq_hz) for m in shaper.modes] == [("zv", 2.5), ("zvd", 1.829)]
    assert "the seed's choice" in why


def test_the_designed_controller_keeps_the_moves_inside_the_limits():
    # the step test's mass-damper of a light, strong stage: the seed's PD at 1 m/s
    # overshoots the speed limit; the design places a pair whose moves do not
    md = {"m": 10.5, "b": 40.0, "k_m": 20.0}
    choice = design_for_moves(
        md, 1.0, (1.0, 1.3, 1.7), distance_m=1.0, velocity_m_s=1.0, profile="ramp",
        limits=LIMITS, margins=MoveMargins(),
    )  # fmt: skip
    assert choice.feasible
    info = choice.as_dict()
    assert info["peak_speed_m_s"] <= 0.9 * 1.25
    assert info["closed_loop"]["stable"] and info["margins"] is not None
    assert len(info["predicted"]) == 3 and info["form"] == "pd"
    assert "stiffest" in choice.why and choice.zeta == 0.7
