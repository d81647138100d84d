"""pipelines.prediction on a run recorded by a real target process (sim stage, linear settings).

The target runs the simulated stage with friction 0, no support mode, no
accelerometer noise, true parameters = the model's (``true_params: {}``) and the
model's tip mass: the stage is then eq. (3) of the seed with Table 2, sampled
by a 1 µm encoder. References: the encoder resolution (1 µm, seed "Hardware");
python-control for the model round trips.
"""

from __future__ import annotations

import math
from pathlib import Path

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.controllers import pd_z
from common.models import (
    MassDamperParams,
    continuous_ss,
    from_control,
    params_from_plant,
    plant_discrete,
    to_control_ss,
    to_control_tf,
)
from common.schemas import dump_yaml, load_document
from pipelines.io import load_any
from pipelines.prediction import plot_prediction, predict_run

TOKEN = "prediction-test-token-0123"
ENCODER_M = 1e-6  # seed: 1 µm quadrature resolution
LINEAR_PLANT = """\
kind: plant
name: linear-table2
model: flexible-two-mass
params: {m_b: 12.8, m_t: 1.5, b_b: 45.0, k_t: 333.0, b_t: 3.2, k_m: 13.0}
sim:
  substeps: 2
  tip_mass_kg: null
  true_params: {}
  friction: {coulomb_n: 0, stiction_n: 0, viscous_quadratic_n_s2_m2: 0}
  accelerometer: {noise_v_rms: 0, bias_v: 0}
  support: null
"""


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One 0.2 m ramp at 0.3 m/s (the seed's PD, unshaped) on a real target + host."""
    from host.http_client import HostClient
    from host.stack import LocalStack, StackConfig

    root = tmp_path_factory.mktemp("prediction")
    plant = root / "linear.yaml"
    plant.write_text(LINEAR_PLANT)
    stack = LocalStack(
        StackConfig(
            data_dir=root / "stack",
            virtual_clock=True,
            token=TOKEN,
            target_args=["--plant", str(plant)],
        )
    )
    try:
        stack.start(timeout_s=60.0)
        with HostClient(stack.base_url, TOKEN, timeout_s=30.0) as client:
            assert client.status()["active"]["plant"] == "linear-table2"
            rec = client.move(0.2, velocity_m_s=0.3, dwell_s=2.0, tag="prediction")
            assert rec["state"] == "done", rec
            return client.runs_pull(rec["run_id"], root)
    finally:
        stack.stop()


@pytest.mark.slow  # the fixture starts a target and a host
def test_ideal_sensor_prediction_is_within_the_encoder_resolution(linear_run):
    """The seed's lsim of the run's own plant and controller: base within 1 µm of the encoder."""
    pred = predict_run(linear_run)
    assert pred.sources == {"plant": "run metadata", "controller": "run metadata"}
    assert pred.plant_name == "linear-table2" and pred.controller_name == "seed-pd"
    assert pred.tip_mass_kg == 1.5  # sim tip_mass_kg null: the model's m_t
    assert pred.t_s.size > 2000
    assert pred.errors["base_m"]["max"] < ENCODER_M
    assert pred.errors["deflection_m"]["max"] < ENCODER_M
    # the loop fed back a position up to 1 µm off; C(z) = 2750 − 2612.5 z⁻¹ turns that
    # into at most (2750 + 2612.5) V/m × 1 µm = 5.4 mV
    assert pred.errors["u_v"]["max"] < (2750 + 2612.5) * ENCODER_M
    # it is a real comparison: the run moved 0.2 m and bent the spring by centimetres
    assert np.ptp(pred.measured["base_m"]) == pytest.approx(0.2, abs=0.02)
    assert np.max(np.abs(pred.measured["deflection_m"])) > 0.005


@pytest.mark.slow  # the fixture starts a target and a host
def test_quantised_prediction_reproduces_the_run(linear_run):
    """With the encoder modelled the prediction is the run, to rounding.

    The stage integrates 2 substeps per period; the exact ZOH of a linear plant
    with the input held over the period composes to the one-step ZOH, so the
    substeps change nothing but the rounding.
    """
    pred = predict_run(linear_run, encoder_resolution_m=ENCODER_M)
    assert pred.errors["base_m"]["max"] < 1e-12
    assert pred.errors["u_v"]["max"] < 1e-9
    assert pred.errors["deflection_m"]["max"] < 1e-12


@pytest.mark.slow  # the fixture starts a target and a host
def test_a_wrong_controller_is_seen(linear_run):
    """Predicting with K 3000 instead of 2750 misses by far more than the encoder resolution."""
    other = pd_z(3000.0, 0.95, 1000.0).to_file("other")
    pred = predict_run(linear_run, controller=other)
    assert pred.sources["controller"] == "given"
    assert pred.errors["base_m"]["max"] > 100 * ENCODER_M


@pytest.mark.slow  # the fixture starts a target and a host
def test_csv_needs_the_files_and_then_agrees(linear_run, tmp_path):
    """A CSV of the same samples has no metadata: plant and controller must be given."""
    from common.errors import ValidationError

    run = load_any(linear_run)
    csv = tmp_path / "run.csv"
    run.samples.to_csv(csv, index=False)
    with pytest.raises(ValidationError) as err:
        predict_run(csv)
    assert err.value.field == "plant"
    plant = load_document(run.metadata["plant"], "plant")
    ctrl = load_document(run.metadata["controller"], "controller")
    pred = predict_run(csv, plant=plant, controller=ctrl)
    ref = predict_run(linear_run)
    assert pred.errors["base_m"]["max"] == pytest.approx(ref.errors["base_m"]["max"], rel=1e-9)


@pytest.mark.slow  # the fixture starts a target and a host
def test_overlay_png_and_summary(linear_run, tmp_path):
    import json

    pred = predict_run(linear_run)
    out = plot_prediction(pred, tmp_path / "prediction.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    summary = json.loads(json.dumps(pred.summary(), allow_nan=False))
    assert summary["errors"]["base_m"]["max"] < ENCODER_M
    assert summary["peak_u_v"]["measured"] == pytest.approx(
        summary["peak_u_v"]["predicted"], abs=0.01
    )


# --------------------------------------------------------------------------- python-control


@pytest.mark.parametrize("rate_hz", [1000.0, 250.0])
def test_identified_model_round_trips_through_python_control(rate_hz):
    """Identify Table 1 from an open-loop step, convert to python-control and back.

    The discrete model must equal python-control's own ``c2d(..., 'zoh')`` of the
    continuous one (reference), and survive ``from_control`` unchanged.
    """
    from scipy.signal import lsim, lti

    from pipelines.sysid.linear import identify_mass_damper

    t = np.arange(0.0, 2.0, 1e-3)
    u = np.full(t.size, 2.0)
    _, y, _ = lsim(lti([31.0], [13.0, 61.0, 0.0]), u, t)  # Table 1, eq. (1)
    ident = identify_mass_damper(t, u, y, fix={"k_m": 31.0})
    params = MassDamperParams(**ident.params)
    assert params.m == pytest.approx(13.0, rel=1e-6) and params.b == pytest.approx(61.0, rel=1e-6)

    cont = continuous_ss(params)
    sys_c = to_control_ss(cont)
    assert sys_c.dt == 0
    back = from_control(sys_c)
    for a, b in ((back.A, cont.A), (back.B, cont.B), (back.C, cont.C), (back.D, cont.D)):
        assert_allclose(a, b, rtol=0, atol=0)

    disc = plant_discrete(params, rate_hz)
    ref = control.c2d(sys_c, 1.0 / rate_hz, "zoh")
    assert_allclose(to_control_ss(disc).A, ref.A, rtol=1e-12, atol=1e-15)
    assert_allclose(to_control_ss(disc).B, ref.B, rtol=1e-12, atol=1e-15)
    tf = to_control_tf(disc)
    z = np.exp(1j * np.array([1.0, 10.0, 100.0]) / rate_hz)
    assert_allclose([complex(tf(x)) for x in z], [complex(ref(x)) for x in z], rtol=1e-6)
    assert from_control(to_control_ss(disc)).dt_s == pytest.approx(1.0 / rate_hz)


def test_plant_file_of_an_identified_model_round_trips():
    """An identified parameter set written as a plant file and read back is the same model."""
    from common.schemas import PlantFile

    doc = PlantFile(name="ident", model="mass-damper", params={"m": 13.0, "b": 61.0, "k_m": 31.0})
    again = load_document(dump_yaml(doc), "plant")
    assert params_from_plant(again) == params_from_plant(doc)
    assert math.isclose(params_from_plant(again).b, 61.0)
