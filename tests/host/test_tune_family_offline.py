"""The stage family (``host.stage_family``) and the move feasibility predictions
(``pipelines.move_feasibility``) on many drawn stages, offline.

The reference for "will it trip" is the simulated stage itself, in process
(``target.sim_plant.SimPlant``, the physics the target runs: friction, the
amplifier's clamp and back-EMF line, the support mode, the quantised encoder),
closed with the seed's PD, eq. (2), as the target's loop runs it; the speed the
target's safety check sees is the encoder's difference per tick
(``target.safety.Safety.check_sensors``). The prediction is tune's: the step
test's mass–damper fitted from a simulated open-loop step (M fixed from Table 2,
as tune does), with the plant file's amplifier rating, and the same base with
the stage's spring; the worst of the two counts.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.lab_defaults import OUTPUT_LIMIT_V, SEED_PD_NUM, TABLE2_PARAMS, seed_controller_doc
from common.schemas import dump_yaml, load_document
from host.stage_family import LOAD_FACTORS, RANGES, draw_stage, draw_stages
from pipelines.move_feasibility import (
    LoopController,
    MoveLimits,
    MoveMargins,
    StageModel,
    check_peaks,
    fastest_feasible_velocity,
    move_reference,
    predict_move,
    predict_open_loop_step,
)
from pipelines.sysid.linear import identify_mass_damper
from target.sim_plant import SimPlant

CTRL = LoopController.from_document(seed_controller_doc())
LIMITS = MoveLimits(-0.05, 1.45, 1.25, "velocity_max_m_s", 0.25, 10.0)
MARGINS = MoveMargins()  # tune's defaults: 10 % on speed


# --------------------------------------------------------------------------- generator


def test_the_family_stays_in_its_ranges():
    for stage in draw_stages(300):
        t = stage.truth
        lo, hi = RANGES["tip_mass_kg"]
        assert lo <= t["tip_mass_kg"] <= hi
        for key in ("tip_freq_hz", "tip_zeta", "m_b", "b_b", "coulomb_n"):
            assert RANGES[key][0] <= t[key] <= RANGES[key][1], (key, t)
        # k_t = m_t (2 pi f)^2, b_t = 2 zeta sqrt(k_t m_t) (the base held)
        w = 2 * math.pi * t["tip_freq_hz"]
        assert t["k_t"] == pytest.approx(t["tip_mass_kg"] * w * w, rel=1e-12)
        assert t["b_t"] == pytest.approx(2 * t["tip_zeta"] * math.sqrt(t["k_t"] * t["tip_mass_kg"]))
        assert t["stiction_n"] == pytest.approx(1.4 * t["coulomb_n"])
        # K_m in 0.8-1.25 x the seed's K_m/m_b, unless raised to follow 1 m/s
        ratio = t["k_m"] / (13.0 / 12.8 * t["m_b"])
        assert ratio >= 0.8 - 1e-12
        assert ratio <= 1.25 + 1e-12 or t["k_m_raised"]
        # at 1 m/s under the back-EMF line (no-load 3.5 m/s) the amplifier beats the
        # track (b_b + 10 v|v| + Coulomb) by the margin the seed's stage has (1.1)
        drive = t["k_m"] * 10.0 * (1 - 1 / 3.5)
        assert drive >= 1.1 * (t["b_b"] + 10.0 + t["coulomb_n"]) * (1 - 1e-12)
        assert stage.verify_loads_kg == pytest.approx([t["tip_mass_kg"] * f for f in LOAD_FACTORS])
        assert stage.mode_loads_kg == (stage.verify_loads_kg[0], stage.verify_loads_kg[-1])


def test_the_plant_file_keeps_table_2_and_the_simulator_runs_the_truth():
    stage = draw_stage(7)
    assert draw_stage(7) == stage  # same seed, same stage
    plant = load_document(dump_yaml(stage.plant_file()), expected_kind="plant")
    assert plant.params == TABLE2_PARAMS
    sim = SimPlant(plant)
    t = stage.truth
    assert (sim.m_b, sim.k_t, sim.k_m, sim.tip_mass_kg) == pytest.approx(
        (t["m_b"], t["k_t"], t["k_m"], t["tip_mass_kg"])
    )
    # the tip on the base held: sqrt(k_t / m_t) is the drawn frequency
    assert math.sqrt(sim.k_t / sim.tip_mass_kg) / (2 * math.pi) == pytest.approx(t["tip_freq_hz"])


# --------------------------------------------------------------------------- predictions


def _pd_peak_speed_m_s(plant: SimPlant, ref: np.ndarray) -> float:
    """Run eq. (2) on the simulated stage; the largest encoder speed [m/s] (what trips)."""
    e_prev, prev, peak = 0.0, plant.base_m, 0.0
    for r in ref:
        e = r - plant.base_m
        u = max(-OUTPUT_LIMIT_V, min(OUTPUT_LIMIT_V, SEED_PD_NUM[0] * e + SEED_PD_NUM[1] * e_prev))
        e_prev = e
        plant.step(u)
        peak = max(peak, abs(plant.base_m - prev) * 1000.0)
        prev = plant.base_m
    return peak


def _step_model(stage) -> StageModel:
    """Tune's step test on the simulated stage: 2 V open loop, M fixed from Table 2."""
    plant = SimPlant(stage.plant_file())
    m_t = stage.mode_loads_kg[0]
    plant.set_tip_mass(m_t)
    plant.reset(base_m=0.2)
    t, y = [], []
    for k in range(1500):
        t.append(k * 1e-3)
        y.append(plant.base_m)
        if plant.base_m - 0.2 >= 0.6:
            break
        plant.step(2.0)
    t, y = np.array(t), np.array(y)
    fit = identify_mass_damper(t, np.full(t.size, 2.0), y, fix={"m": 12.8 + m_t})
    model = StageModel.from_mass_damper(fit.params, m_t)
    return StageModel(model.base_kg, model.b_n_s_m, model.k_m_n_v, no_load_speed_m_s=3.5)


@pytest.fixture(scope="module")
def drawn():
    """16 stages: their step-test model and the spring (the base held, the truth's)."""
    out = []
    for stage in draw_stages(16, first_seed=100):
        rigid = _step_model(stage)
        flex = rigid.with_spring(stage.truth["k_t"], stage.truth["b_t"])
        out.append((stage, rigid, flex))
    return out


def test_the_predicted_peak_speed_is_conservative_with_the_margin(drawn):
    # at 1 m/s: actual <= predicted / (1 - margin), so a move predicted within
    # (1 - margin) x the limit does not reach the limit
    worst = 0.0
    for stage, rigid, flex in drawn:
        ref = move_reference(0.2, 1.2, velocity_m_s=1.0)
        for m_t in stage.verify_loads_kg:
            predicted = max(p.peak_speed_m_s for p in predict_move([rigid, flex], m_t, CTRL, ref))
            plant = SimPlant(stage.plant_file())
            plant.set_tip_mass(m_t)
            plant.reset(base_m=0.2)
            actual = _pd_peak_speed_m_s(plant, ref)
            worst = max(worst, actual / predicted)
            assert actual <= predicted / (1.0 - MARGINS.speed_frac), (stage.seed, m_t)
    assert worst > 0.8  # the prediction is not vacuous either


def test_the_fastest_feasible_move_does_not_trip(drawn):
    for stage, rigid, flex in drawn[:6]:

        def ok(v: float, stage=stage, rigid=rigid, flex=flex) -> bool:
            ref = move_reference(0.2, 1.2, velocity_m_s=v)
            peaks = [
                p for m in stage.verify_loads_kg for p in predict_move([rigid, flex], m, CTRL, ref)
            ]
            return not check_peaks(peaks, LIMITS, MARGINS)

        v = fastest_feasible_velocity(ok, 1.0)
        assert v is not None and 0.3 < v <= 1.0
        assert ok(v) and (v == 1.0 or not ok(v + 0.01))
        for m_t in stage.verify_loads_kg:
            plant = SimPlant(stage.plant_file())
            plant.set_tip_mass(m_t)
            plant.reset(base_m=0.2)
            actual = _pd_peak_speed_m_s(plant, move_reference(0.2, 1.2, velocity_m_s=v))
            assert actual < LIMITS.speed_max_m_s, (stage.seed, v, actual)


def test_the_step_test_is_checked_on_the_plant_file_with_its_force_doubled(drawn):
    # Table 2 with K_m x 2 bounds every drawn stage's open-loop step speed (2 V)
    prior = StageModel(12.8, 45.0, 26.0)
    for stage, _, _ in drawn:
        m_t = stage.mode_loads_kg[0]
        predicted = predict_open_loop_step(
            prior, m_t, CTRL, start_m=0.2, voltage_v=2.0, duration_s=1.5, distance_m=0.6
        )
        plant = SimPlant(stage.plant_file())
        plant.set_tip_mass(m_t)
        plant.reset(base_m=0.2)
        peak, prev = 0.0, plant.base_m
        for _ in range(1500):
            if plant.base_m - 0.2 >= 0.6:
                break
            plant.step(2.0)
            peak = max(peak, abs(plant.base_m - prev) * 1000.0)
            prev = plant.base_m
        assert peak < predicted.peak_speed_m_s, stage.seed
        assert not check_peaks([predicted], LIMITS, MARGINS)


def test_a_violation_names_the_limit_the_value_and_the_model():
    model = StageModel(9.0, 35.0, 22.0, source="the step test's mass-damper")
    ref = move_reference(0.2, 1.2, velocity_m_s=1.2)
    (peaks,) = predict_move([model], 1.0, CTRL, ref)
    (v,) = [x for x in check_peaks([peaks], LIMITS, MARGINS) if "speed" in x.limit]
    text = v.message()
    assert "peak base speed (limit: velocity_max_m_s)" in text
    assert f"{peaks.peak_speed_m_s:.3f} m/s" in text and "allowed 1.125 m/s" in text
    assert "the step test's mass-damper" in text
    enc = MoveLimits.from_limits(
        load_document("kind: limits\nname: l\nvelocity_max_m_s: 2.0\n", expected_kind="limits"),
        1.25,
    )
    assert enc.speed_max_m_s == 1.25 and "encoder" in enc.speed_limit_name


def test_the_prediction_matches_a_linear_simulated_stage():
    # a stage that is exactly eq. (3) (no friction, ideal amplifier, no support
    # mode; encoder quantisation only): the prediction is its simulation
    from common.schemas import PlantFile, SimParams

    sim = SimParams(
        true_params={}, friction={"coulomb_n": 0, "stiction_n": 0,
                                  "viscous_quadratic_n_s2_m2": 0},
        amplifier={"no_load_speed_m_s": None}, support=None, tip_mass_kg=None,
    )  # fmt: skip
    plant_file = PlantFile(name="lin", params=dict(TABLE2_PARAMS), sim=sim)
    model = StageModel.from_flexible(TABLE2_PARAMS)
    ref = move_reference(0.0, 0.3, velocity_m_s=0.3)
    plant = SimPlant(plant_file)
    actual = _pd_peak_speed_m_s(plant, ref)
    (pred,) = predict_move([model], 1.5, CTRL, ref)
    assert pred.peak_command_v < 10.0  # linear: no clamp
    # 1 um counts over 1 ms: the encoder speed is within 1 mm/s of the true one
    assert actual == pytest.approx(pred.peak_speed_m_s, abs=2e-3)
