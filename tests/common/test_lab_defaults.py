"""common.lab_defaults: the seed lab report's numbers, once, immutable; the files that carry them.

References: the seed lab report (docs/lab-defaults.md): eq. (2) C(z) = 2750 (z − 0.95)/z
at 1000 Hz; Table 1 (K_m 31 N/V, M 13 kg, b 61 N·s/m); Table 2 (m_b 12.8 kg, m_t 1.5 kg,
b_b 45 N·s/m, k_t 333 N/m, b_t 3.2 N·s/m, K_m 13 N/V); Table 3 (2.500 Hz / 0.0178
unloaded, 1.829 Hz / 0.0582 fully loaded); its vibration-sensitivity routine
(m0 = 1.481 kg, mL = [0.289 0.291 0.538] kg); the PC-QUAD04 card's 1.25 m/s. The
values are compared exactly: each is the same decimal literal on both sides, and
K·a = 2750·0.95 = 2612.5 is exact in binary floating point.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from common import lab_defaults as lab
from common.schemas import load_document

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _example(name: str):
    return load_document((EXAMPLES / name).read_text())


def test_the_values_are_the_seed_reports():
    assert lab.SEED_PD_NUM == (2750.0, -2612.5) and lab.SEED_PD_DEN == (1.0, 0.0)
    assert (lab.SEED_PD_GAIN_V_PER_M, lab.SEED_PD_ZERO, lab.SEED_SAMPLE_RATE_HZ) == (
        2750.0,
        0.95,
        1000.0,
    )
    assert dict(lab.TABLE1_PARAMS) == {"m": 13.0, "b": 61.0, "k_m": 31.0}
    assert dict(lab.TABLE2_PARAMS) == {
        "m_b": 12.8, "m_t": 1.5, "b_b": 45.0, "k_t": 333.0, "b_t": 3.2, "k_m": 13.0,
    }  # fmt: skip
    assert lab.TABLE3_MODES == ((2.5, 0.0178), (1.829, 0.0582))
    assert lab.UNLOADED_TIP_MASS_KG == 1.481 and lab.TIP_LOADS_KG == (0.289, 0.291, 0.538)
    # mtL = [m0, m0+mL(1), m0+mL(3), m0+mL(1)+mL(3), m0+mL(1)+mL(2)+mL(3)], to 1e-12 kg
    # (sums of three-decimal masses carry float rounding of ~1e-16)
    want = (1.481, 1.770, 2.019, 2.308, 2.599)
    assert tuple(lab.SEED_LOADS_KG.values()) == pytest.approx(want, abs=1e-12)
    verify, modes = lab.VERIFY_LOADS_KG, lab.MODE_LOADS_KG
    assert verify == pytest.approx((1.481, 2.019, 2.599), abs=1e-12)
    assert modes == pytest.approx((1.481, 2.599), abs=1e-12)
    assert lab.ENCODER_MAX_SPEED_M_S == 1.25


def test_the_shared_values_cannot_be_changed():
    with pytest.raises(TypeError):
        lab.TABLE2_PARAMS["k_t"] = 1.0  # type: ignore[index]
    with pytest.raises(TypeError):
        lab.SEED_LOADS_KG["unloaded"] = 1.0  # type: ignore[index]
    with pytest.raises(TypeError):
        lab.SIM_TRUE_PARAMS["k_t"] = 1.0  # type: ignore[index]
    doc = lab.seed_controller_doc()
    doc["num"][0] = 0.0
    assert lab.seed_controller_doc()["num"] == [2750.0, -2612.5]
    plant = lab.table2_plant_file()
    plant.params["k_t"] = 1.0
    plant.sim.true_params["k_t"] = 1.0
    assert lab.table2_plant_file().params["k_t"] == 333.0
    assert lab.table2_plant_file().sim.true_params["k_t"] == 365.0
    with pytest.raises(AttributeError):
        lab.seed_pd_tf().num = (1.0,)  # frozen DiscreteTF


def test_builders_carry_the_values():
    tf = lab.seed_pd_tf()
    assert (tf.num, tf.den, tf.sample_rate_hz) == (lab.SEED_PD_NUM, lab.SEED_PD_DEN, 1000.0)
    ctrl = lab.seed_controller_file()
    assert (ctrl.name, ctrl.num, ctrl.den, ctrl.output_limit_v) == (
        "seed-pd",
        [2750.0, -2612.5],
        [1.0, 0.0],
        lab.OUTPUT_LIMIT_V,
    )
    plant = lab.table2_plant_file()
    assert plant.params == lab.TABLE2_PARAMS and plant.sim is not None
    assert plant.sim.tip_mass_kg == lab.UNLOADED_TIP_MASS_KG
    assert plant.sim.true_params == lab.SIM_TRUE_PARAMS
    limits = lab.default_limits_file()
    assert (
        limits.travel_min_m,
        limits.travel_max_m,
        limits.velocity_max_m_s,
        limits.accel_max_m_s2,
        limits.output_limit_v,
        limits.following_error_max_m,
    ) == (
        lab.TRAVEL_MIN_M,
        lab.TRAVEL_MAX_M,
        lab.ENCODER_MAX_SPEED_M_S,
        lab.ACCEL_MAX_M_S2,
        lab.OUTPUT_LIMIT_V,
        lab.FOLLOWING_ERROR_MAX_M,
    )


# --------------------------------------------------------------------------- examples/


def test_seed_pd_example_is_the_module_controller():
    got = _example("seed-pd.yaml")
    assert got == lab.seed_controller_file().model_copy(update={"description": ""})


def test_table_examples_are_the_module_tables():
    table2 = _example("table2.yaml")
    assert (table2.name, table2.model, table2.params, table2.sim) == (
        "table2",
        "flexible-two-mass",
        dict(lab.TABLE2_PARAMS),
        None,
    )
    table1 = _example("table1-mass-damper.yaml")
    assert (table1.model, table1.params) == ("mass-damper", dict(lab.TABLE1_PARAMS))


def test_pickplace_example_has_table3_modes():
    modes = _example("pickplace.yaml").modes
    assert [(m.method, m.damped_freq_hz, m.zeta) for m in modes] == [
        ("zv", *lab.TABLE3_MODES[0]),
        ("zvd", *lab.TABLE3_MODES[1]),
    ]


def test_limits_example_is_the_default_limits():
    assert _example("limits.yaml") == lab.default_limits_file()


def test_sim_stage_example_is_table2_with_the_default_stage():
    got = _example("sim-stage.yaml")
    want = lab.table2_plant_file("sim-stage", got.description)
    assert got == want
    assert got.sim.true_params == lab.SIM_TRUE_PARAMS


# --------------------------------------------------------------------------- one copy


def test_target_and_host_defaults_are_the_same_files():
    """The host's copy of what a target runs before any upload is that very file."""
    from host.deploy import DEFAULT_LIMITS, SEED_PLANT
    from target.deployment import DEFAULT_CONTROLLER, DEFAULT_PLANT
    from target.deployment import DEFAULT_LIMITS as TARGET_LIMITS

    assert SEED_PLANT == DEFAULT_PLANT == lab.table2_plant_file()
    assert DEFAULT_LIMITS == TARGET_LIMITS == lab.default_limits_file()
    assert lab.seed_controller_file() == DEFAULT_CONTROLLER
