"""Discrete controllers and the per-tick stepper (common.controllers).

References: the seed's eq. (2), C(z) = 2750 (z − 0.95)/z at 1 kHz; scipy.signal.lfilter
(same input, same coefficients) for the stepper; python-control's c2d for the
constructors' discretisations.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.signal import lfilter

from common.controllers import ControllerStepper, DiscreteTF, lead_lag, pd, pd_z, pid
from common.errors import ValidationError
from common.lab_defaults import seed_pd_tf
from common.models import MassDamperParams, PlantStepper
from common.schemas import ControllerFile, dump_yaml, load_document

SEED = seed_pd_tf()  # eq. (2)


def test_normalisation_monic_and_padded():
    tf = DiscreteTF((0.0, 4.0, 2.0), (2.0, -1.0, 0.5), 100.0)
    assert tf.den == (1.0, -0.5, 0.25)
    assert tf.num == (0.0, 2.0, 1.0)  # leading zero kept as padding to len(den)
    tf2 = DiscreteTF((3.0,), (1.0, -0.5), 100.0)
    assert tf2.num == (0.0, 3.0)
    assert tf2.order == 1
    assert_allclose(tf2.poles(), [0.5])


def test_improper_and_empty_are_refused():
    with pytest.raises(ValidationError, match="improper"):
        DiscreteTF((1.0, 2.0, 3.0), (1.0, 0.0), 1000.0)
    with pytest.raises(ValidationError, match="non-zero"):
        DiscreteTF((1.0,), (0.0, 0.0), 1000.0)
    with pytest.raises(ValidationError, match="sample_rate_hz"):
        DiscreteTF((1.0,), (1.0,), 0.0)


def test_seed_pd_three_ways():
    # eq. (2): 2750 (z - 0.95)/z = kp + kd (z-1)/(Tz) with kp = 2750*0.05, kd = 2750*0.95*T
    for tf in (
        pd(137.5, 2.6125, 1000),
        pd_z(2750, 0.95, 1000),
        lead_lag(137.5, -math.log(0.95) * 1000 / (2 * math.pi), math.inf, 1000),
        pid(137.5, 0.0, 2.6125, 1000),
    ):
        assert_allclose(tf.num, SEED.num, rtol=1e-12)
        assert_allclose(tf.den, SEED.den, atol=1e-15)
    assert SEED.dc_gain() == pytest.approx(137.5)


def test_file_round_trip():
    doc = load_document(
        "kind: controller\nname: seed-pd\nsample_rate_hz: 1000\nnum: [2750, -2612.5]\n"
        "den: [1, 0]\noutput_limit_v: 10\n"
    )
    tf = DiscreteTF.from_file(doc)
    assert tf == SEED
    back = tf.to_file("seed-pd", output_limit_v=10.0)
    assert isinstance(back, ControllerFile)
    assert back == doc
    assert DiscreteTF.from_file(load_document(dump_yaml(back))) == SEED
    # strictly proper: the padding zero is not written to the file
    assert DiscreteTF((1.0,), (1.0, -0.5)).to_file("x").num == [1.0]


def test_pid_matches_backward_euler_by_python_control():
    # kp + ki/s + kd s/(tau s + 1) with s -> (z-1)/(Tz): build it with python-control's
    # transfer-function algebra on z (independent of our polynomial code)
    kp, ki, kd, tau, fs = 100.0, 40.0, 3.0, 0.004, 1000.0
    T = 1 / fs
    z = control.tf([1, 0], [1], T)
    s = (z - 1) / (T * z)
    ref = control.minreal(kp + ki / s + kd * s / (tau * s + 1), verbose=False)
    ours = pid(kp, ki, kd, fs, tau_d_s=tau)
    w = np.array([0.3, 3.0, 30.0, 300.0]) * 2 * np.pi
    zs = np.exp(1j * w * T)
    ours_resp = np.polyval(ours.num, zs) / np.polyval(ours.den, zs)
    ref_resp = np.array([complex(ref(zk)) for zk in zs])
    assert_allclose(ours_resp, ref_resp, rtol=1e-10)


def test_lead_lag_matched_mapping():
    # matched pole-zero: z-zero e^{-w_z T}, z-pole e^{-w_p T}, DC gain preserved
    tf = lead_lag(50.0, 2.0, 20.0, 1000.0)
    assert_allclose(tf.zeros(), [math.exp(-2 * math.pi * 2.0 / 1000)], rtol=1e-14)
    assert_allclose(tf.poles(), [math.exp(-2 * math.pi * 20.0 / 1000)], rtol=1e-14)
    assert tf.dc_gain() == pytest.approx(50.0, rel=1e-12)
    with pytest.raises(ValidationError, match="zero_hz"):
        lead_lag(1.0, 0.0, 10.0, 1000.0)


# --------------------------------------------------------------------------- stepper


def _run(stepper: ControllerStepper, e: np.ndarray) -> np.ndarray:
    return np.array([stepper.step(float(x)) for x in e])


@pytest.mark.parametrize(
    "tf",
    [
        SEED,
        pid(100.0, 40.0, 3.0, 1000.0, tau_d_s=0.004),
        DiscreteTF((0.2, -0.1, 0.05, 0.3), (1.0, -1.2, 0.5, -0.1), 1000.0),
        DiscreteTF((1.5,), (1.0, -0.3, 0.02), 1000.0),
        DiscreteTF((7.0,), (1.0,), 1000.0),
    ],
    ids=["seed-pd", "pid", "order3", "strictly-proper", "gain"],
)
def test_stepper_equals_lfilter(tf):
    e = np.random.default_rng(2).normal(scale=0.01, size=2000)
    ours = _run(ControllerStepper(tf), e)
    ref = lfilter(tf.num, tf.den, e)
    assert_allclose(ours, ref, rtol=0, atol=1e-12 * max(1.0, float(np.abs(ref).max())))


def test_stepper_from_num_den_and_reset():
    e = np.random.default_rng(3).normal(size=100)
    stepper = ControllerStepper([2.0, 1.0], [2.0, -1.0])  # lfilter normalises a[0] too
    first = _run(stepper, e)
    assert_allclose(first, lfilter([2.0, 1.0], [2.0, -1.0], e), atol=1e-12)
    stepper.reset()
    assert_allclose(_run(stepper, e), first, atol=0)
    with pytest.raises(ValidationError, match="den"):
        ControllerStepper([1.0])


def test_saturation_clamps_at_the_limit():
    stepper = ControllerStepper(SEED, output_limit_v=10.0)
    assert stepper.step(0.1) == 10.0 and stepper.saturated  # 2750 * 0.1 = 275 V
    assert stepper.last_unsat_v == pytest.approx(275.0)
    assert stepper.step(-0.1) == -10.0 and stepper.saturated
    stepper.reset()
    assert stepper.step(0.001) == pytest.approx(2.75) and not stepper.saturated
    e = np.random.default_rng(4).normal(scale=0.02, size=500)
    out = _run(ControllerStepper(SEED, output_limit_v=10.0), e)
    assert np.abs(out).max() == 10.0
    # the seed's PD is FIR: nothing to wind up, anti-windup changes nothing
    same = _run(ControllerStepper(SEED, output_limit_v=10.0, anti_windup=False), e)
    assert_allclose(out, same, atol=0)
    with pytest.raises(ValidationError, match="output_limit_v"):
        ControllerStepper(SEED, output_limit_v=0.0)


def test_anti_windup_releases_the_limit_at_once():
    # PI: a large error for 1 s saturates; then the error reverses. Without anti-windup
    # the integrator has wound up to ki * 1 s * e and the output stays at +limit for a
    # long time; with it the output leaves +limit on the first tick of negative error.
    tf = pid(10.0, 50.0, 0.0, 1000.0)
    e = np.r_[np.full(1000, 1.0), np.full(2000, -0.1)]
    with_aw = _run(ControllerStepper(tf, output_limit_v=10.0, anti_windup=True), e)
    without = _run(ControllerStepper(tf, output_limit_v=10.0, anti_windup=False), e)

    assert np.all(with_aw[:1000] == 10.0) and np.all(without[:1000] == 10.0)
    # u[k] = b0 e[k] + b1 e[k-1] - a1 v[k-1] with v the clamped output (b = [10.05, -10],
    # a = [1, -1]): 10.05 * -0.1 - 10 * 1 + 10 = -1.005 V on the first tick
    assert with_aw[1000] == pytest.approx(-1.005, abs=1e-12)
    # wound-up integral 50 V/(m s) * 1 m * 1 s = 50 V, bled at 50*0.1 = 5 V/s: ~8 s, so
    # still at the limit when the record ends
    assert np.all(without[1000:] == 10.0)


def test_anti_windup_recovers_faster_in_closed_loop():
    # PI on the Table 1 mass-damper with a 10 V limit, step of 0.5 m: windup causes a
    # larger overshoot and a later settling (classic result, e.g. Åström & Hägglund).
    tf = pid(400.0, 2000.0, 20.0, 1000.0)
    ref = np.full(4000, 0.5)

    def run(aw: bool) -> np.ndarray:
        plant = PlantStepper(MassDamperParams(), 1000.0)
        ctrl = ControllerStepper(tf, output_limit_v=10.0, anti_windup=aw)
        y = np.empty(ref.size)
        for k, r in enumerate(ref):
            y[k] = plant.base_m
            plant.step(ctrl.step(r - plant.base_m))
        return y

    y_aw, y_wind = run(True), run(False)
    overshoot_aw = y_aw.max() - 0.5
    overshoot_wind = y_wind.max() - 0.5

    def settle_index(y):
        outside = np.nonzero(np.abs(y - 0.5) > 0.01)[0]
        return int(outside[-1]) + 1 if outside.size else 0

    assert overshoot_aw < 0.5 * overshoot_wind
    assert settle_index(y_aw) < settle_index(y_wind)


@settings(max_examples=50, deadline=None)
@given(
    num=st.lists(st.floats(-100, 100), min_size=1, max_size=5),
    poles=st.lists(st.floats(-0.95, 0.95), min_size=0, max_size=4),
    seed=st.integers(0, 2**32 - 1),
)
def test_stepper_equals_lfilter_property(num, poles, seed):
    # any proper controller with real poles inside the unit circle: stepper == lfilter
    den = np.poly(poles) if poles else np.array([1.0])
    num = num[: len(den)]
    if not any(num):
        num = [1.0]
    tf = DiscreteTF(tuple(num), tuple(den), 1000.0)
    e = np.random.default_rng(seed).normal(size=300)
    ref = lfilter(tf.num, tf.den, e)
    ours = _run(ControllerStepper(tf), e)
    assert_allclose(ours, ref, rtol=0, atol=1e-12 * max(1.0, float(np.abs(ref).max())))
