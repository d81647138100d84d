"""The simulated stage's physics (target/sim_plant.py) against independent references.

References: eq. (3) of the seed (discretised here with scipy, independently of
the plant's own expm code), Table 3 (free-response frequency and damping),
the seed's 10.1 cm unshaped baseline, the Karnopp stick condition, the
encoder card limit of 1.25 m/s and the single-degree-of-freedom oscillator
f = √(k/m)/2π.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal as sig
from numpy.testing import assert_allclose

from common.errors import ValidationError
from common.lab_defaults import SEED_PD_NUM, TABLE2_PARAMS, UNLOADED_TIP_MASS_KG
from common.schemas import (
    AccelerometerParams,
    AmplifierParams,
    FrictionParams,
    PlantFile,
    SimParams,
    load_document,
)
from target.sim_plant import SimPlant, default_plant
from tests._eq3 import eq3

TABLE2 = dict(TABLE2_PARAMS)  # the seed lab report, Table 2
NO_FRICTION = FrictionParams(
    coulomb_n=0.0, stiction_n=0.0, viscous_quadratic_n_s2_m2=0.0, stribeck_velocity_m_s=0.005
)
QUIET = AccelerometerParams(noise_v_rms=0.0, bias_v=0.0)


def _plant(**sim_updates) -> PlantFile:
    sim = SimParams().model_copy(update=sim_updates)
    return PlantFile(name="t", params=TABLE2, sim=sim)


def _linear_plant(substeps: int) -> PlantFile:
    """Friction 0, support mode off, no noise, the model's own parameters, no saturation."""
    return _plant(
        substeps=substeps,
        friction=NO_FRICTION,
        support=None,
        accelerometer=QUIET,
        amplifier=AmplifierParams(limit_v=1e6, no_load_speed_m_s=None),
        true_params={},
        tip_mass_kg=None,
    )


def _pd_run(plant: SimPlant, ref, n: int) -> dict[str, np.ndarray]:
    """The seed's C(z) = 2750 (z − 0.95)/z on the encoder, saturated at ±10 V."""
    out = {k: np.empty(n) for k in ("tip", "base", "enc", "accel", "u", "err")}
    e_prev = 0.0
    for k in range(n):
        e = ref(k * plant.dt_s) - plant.base_m
        u = SEED_PD_NUM[0] * e + SEED_PD_NUM[1] * e_prev
        e_prev = e
        u = max(-10.0, min(10.0, u))
        out["tip"][k] = plant.tip_m
        out["base"][k] = plant.base_true_m
        out["enc"][k] = plant.base_m
        out["accel"][k] = plant.tip_accel_m_s2
        out["u"][k] = u
        out["err"][k] = e
        plant.step(u)
    return out


def _peaks_decrement(x: np.ndarray, dt_s: float, n_cycles: int) -> tuple[float, float]:
    """Damped frequency [Hz] and ζ from successive positive peaks (eqs. 4-5 of the seed)."""
    i = np.flatnonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (x[1:-1] > 0)) + 1
    i = i[: n_cycles + 1]
    # parabolic interpolation of each peak for sub-sample timing
    a, b, c = x[i - 1], x[i], x[i + 1]
    t = (i + 0.5 * (a - c) / (a - 2 * b + c)) * dt_s
    delta = np.mean(np.log(b[:-1] / b[1:]))
    return 1.0 / np.mean(np.diff(t)), delta / math.sqrt(4 * math.pi**2 + delta**2)


# --------------------------------------------------------------------------- linear limit


@pytest.mark.parametrize("substeps", [1, 4])
def test_linear_settings_reproduce_eq3(substeps):
    # eq. (3) of the seed with Table 2, ZOH-discretised by scipy in the test
    dt = 1e-3
    sysd = sig.cont2discrete(eq3(TABLE2), dt, method="zoh")
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(-5, 5, 30), 50)  # 1.5 s of held random voltages
    _, y_ref, _ = sig.dlsim((*sysd[:4], dt), u)

    plant = SimPlant(_linear_plant(substeps), 1000.0)
    got = np.empty((len(u), 2))
    for k, uk in enumerate(u):
        got[k] = plant.base_true_m, plant.tip_m
        plant.step(float(uk))
    assert np.max(np.abs(y_ref)) > 0.01  # the input really moved the stage
    assert_allclose(got, y_ref, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- nonlinearities


def test_stiction_holds_the_base_below_break_away():
    # Karnopp stick condition: at rest, |applied force| <= F_s keeps the base stuck
    fr = FrictionParams(coulomb_n=4.0, stiction_n=6.0)
    k_m = SimParams().true_params.get("k_m", TABLE2["k_m"])
    below = SimPlant(_plant(friction=fr, support=None), 1000.0)
    for _ in range(1000):
        below.step(0.95 * 6.0 / k_m)
    assert below.base_true_m == 0.0
    assert below.base_velocity_m_s == 0.0
    above = SimPlant(_plant(friction=fr, support=None), 1000.0)
    for _ in range(1000):
        above.step(1.05 * 6.0 / k_m)
    assert above.base_true_m > 1e-4


def test_coulomb_friction_stops_a_coasting_base():
    # with Coulomb friction alone, a base released with no force comes to rest and sticks
    plant = SimPlant(_plant(support=None, accelerometer=QUIET), 1000.0)
    for _ in range(300):
        plant.step(10.0)
    for _ in range(3000):
        plant.step(0.0)
    x = plant.base_true_m
    for _ in range(200):
        plant.step(0.0)
    assert plant.base_true_m == x


def test_amplifier_saturates_at_10_v():
    # Sim parameter (and the lab's amplifier): ±10 V
    a, b = SimPlant(), SimPlant()
    for _ in range(200):
        a.step(50.0)
        b.step(10.0)
    assert a.u_applied_v == 10.0
    assert a.base_true_m == b.base_true_m
    a.step(-1e9)
    assert a.u_applied_v == -10.0


def test_driving_force_falls_with_speed():
    # back-EMF line: open loop at 10 V without friction, the terminal speed solves
    # K_m·10·(1 − v/v_nl) = b_b·v; a braking force is not limited
    amp = AmplifierParams(no_load_speed_m_s=2.0)
    plant = SimPlant(_plant(friction=NO_FRICTION, support=None, amplifier=amp), 1000.0)
    b_b, k_m = SimParams().true_params["b_b"], TABLE2["k_m"]
    v = []
    for _ in range(8000):
        plant.step(10.0)
        v.append(plant.base_velocity_m_s)
    v_term = k_m * 10 / (b_b + k_m * 10 / 2.0)
    assert np.mean(v[-2000:]) == pytest.approx(v_term, rel=1e-3)  # tip ripple averages out
    state, v0 = plant._x, plant.base_velocity_m_s

    def one_step(amplifier, u_v):
        p = SimPlant(_plant(friction=NO_FRICTION, support=None, amplifier=amplifier), 1000.0)
        p._x = state
        p.step(u_v)
        return p.base_velocity_m_s - v0

    ideal = AmplifierParams(no_load_speed_m_s=None)
    assert one_step(amp, -10.0) == one_step(ideal, -10.0)  # braking: the full force
    assert one_step(amp, 10.0) < 0.5 * one_step(ideal, 10.0)  # driving: 41% of it left


def test_encoder_quantises_at_1_um():
    # The lab's encoder: 50 lines/mm x 5 multiplier, quadrature = 1 µm resolution
    plant = SimPlant(_plant(support=None), 1000.0)
    seen = set()
    for k in range(400):
        plant.step(3.0 * math.sin(k / 40.0))
        counts = plant.base_m / 1e-6
        assert abs(counts - round(counts)) < 1e-6
        assert 0.0 <= plant.base_true_m - plant.base_m < 1e-6 + 1e-12
        seen.add(round(counts))
    assert len(seen) > 100


def test_encoder_over_speed_fault_above_1_25_m_s():
    # PC-QUAD04 card limit quoted in the seed: 1.25 m/s (an ideal amplifier gets there)
    ideal = AmplifierParams(no_load_speed_m_s=None)
    plant = SimPlant(_plant(friction=NO_FRICTION, support=None, amplifier=ideal), 1000.0)
    first_fault_v = None
    for _ in range(3000):
        v_before = plant.base_velocity_m_s
        plant.step(10.0)
        if not plant.ok:
            first_fault_v = plant.base_velocity_m_s
            assert v_before <= 1.25
            break
    assert first_fault_v is not None and first_fault_v > 1.25
    assert plant.reason == "encoder over-speed"
    for _ in range(300):  # keeps running too fast: the card misses counts
        plant.step(10.0)
    assert plant.base_true_m - plant.base_m > 1e-3
    assert not plant.ok  # still too fast
    while plant.base_velocity_m_s > 1.0:  # brake below the limit
        plant.step(-10.0)
    assert plant.ok and plant.reason == ""
    lost = plant.base_true_m - plant.base_m
    assert lost > 1e-3
    for _ in range(200):
        plant.step(-2.0)
    assert plant.base_true_m - plant.base_m == pytest.approx(lost, abs=2e-6)  # stays lost


def test_accelerometer_volts_follow_tip_acceleration():
    # volts = a / calibration + bias; a cross-checked by the 2nd difference of tip_m
    cal, bias = 9.81, 0.002
    acc = AccelerometerParams(calibration_m_s2_per_v=cal, bias_v=bias, noise_v_rms=0.0)
    plant = SimPlant(_plant(support=None, accelerometer=acc), 1000.0)
    plant.displace_tip(0.02)
    tip, volts = [], []
    for _ in range(1000):
        tip.append(plant.tip_m)
        volts.append(plant.accel_v)
        plant.step(0.0)
    tip, volts = np.array(tip), np.array(volts)
    a_fd = (tip[2:] - 2 * tip[1:-1] + tip[:-2]) / 1e-6
    a_volts = (volts[1:-1] - bias) * cal
    assert np.max(np.abs(a_volts)) > 2.0
    assert_allclose(a_volts, a_fd, rtol=0, atol=2e-3 * np.max(np.abs(a_fd)))


def test_accelerometer_noise_rms_and_highpass():
    acc = AccelerometerParams(noise_v_rms=0.01, bias_v=0.0)
    plant = SimPlant(_plant(accelerometer=acc), 1000.0)
    v = []
    for _ in range(4000):
        plant.step(0.0)
        v.append(plant.accel_v)
    assert np.std(v) == pytest.approx(0.01, rel=0.05)  # 4000 samples: ~1.1% std error


def test_accelerometer_highpass_gain():
    # first-order high-pass magnitude |H(f)| = f/√(f² + fc²); fc 5 Hz, on the undamped
    # tip mode (b_t = 0, base held by stiction: a pure sinusoid)
    def last_amplitude(highpass_hz):
        acc = AccelerometerParams(noise_v_rms=0.0, bias_v=0.0, highpass_hz=highpass_hz)
        true = {"k_t": 365.0, "b_t": 0.0}
        plant = SimPlant(_plant(accelerometer=acc, support=None, true_params=true), 1000.0)
        plant.displace_tip(0.005)
        v = []
        for _ in range(3000):
            plant.step(0.0)
            v.append(plant.accel_v)
        return np.max(np.abs(v[2000:])), np.array(v)

    dc, v_dc = last_amplitude(None)
    ac, _ = last_amplitude(5.0)
    f_d, _ = _peaks_decrement(v_dc, 1e-3, 4)
    assert ac / dc == pytest.approx(f_d / math.hypot(f_d, 5.0), rel=0.03)


def test_support_mode_frequency_matches_parameter():
    # the frame's mode: within 2% of SupportModeParams.freq_hz (spectral peak)
    f_param = SimParams().support.freq_hz
    plant = SimPlant(_plant(friction=NO_FRICTION, accelerometer=QUIET), 1000.0)
    plant.step(10.0)  # a 1 ms force pulse rings the frame
    x = []
    for _ in range(4000):
        plant.step(0.0)
        x.append(plant.base_true_m)
    x = np.diff(np.array(x))  # remove the slow drift of the base
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)), n=1 << 18))
    freqs = np.fft.rfftfreq(1 << 18, 1e-3)
    band = (freqs > 5) & (freqs < 20)
    f_peak = freqs[band][np.argmax(spec[band])]
    assert f_peak == pytest.approx(f_param, rel=0.02)


def test_tip_mass_changes_tip_frequency_as_sqrt_k_over_m():
    # base held by stiction: the tip is a mass on the spring k_t, f = √(k/m)/2π
    k_t = SimParams().true_params["k_t"]
    got = {}
    for m in (UNLOADED_TIP_MASS_KG, UNLOADED_TIP_MASS_KG + 0.829):
        plant = SimPlant(_plant(accelerometer=QUIET, support=None), 1000.0)
        plant.set_tip_mass(m)
        plant.displace_tip(0.005)
        a = []
        for _ in range(3000):
            plant.step(0.0)
            a.append(plant.tip_accel_m_s2)
        assert plant.base_true_m == 0.0  # the base never broke away
        f_d, zeta = _peaks_decrement(np.array(a), 1e-3, 5)
        got[m] = f_d / math.sqrt(1 - zeta**2)
        assert got[m] == pytest.approx(math.sqrt(k_t / m) / (2 * math.pi), rel=0.005)
    ratio = got[UNLOADED_TIP_MASS_KG] / got[UNLOADED_TIP_MASS_KG + 0.829]
    assert ratio == pytest.approx(math.sqrt((UNLOADED_TIP_MASS_KG + 0.829) / 1.481), rel=0.005)


def test_noise_is_deterministic_given_the_seed():
    def trace(seed):
        p = SimPlant(_plant(noise_seed=seed), 1000.0)
        out = []
        for k in range(5000):  # more than one noise block
            p.step(2.0 * math.sin(k / 100.0))
            out.append((p.accel_v, p.base_m, p.tip_m))
        return out

    assert trace(7) == trace(7)
    assert trace(7) != trace(8)


def test_fault_injection():
    p = SimPlant()
    p.inject_fault("encoder-glitch", counts=250)
    assert p.base_m == pytest.approx(p.base_true_m + 250e-6, abs=1e-6)
    p.inject_fault("accel-stuck")
    v = p.accel_v
    for _ in range(20):
        p.step(1.0)
    assert p.accel_v == v
    p.inject_fault("nan")
    assert math.isnan(p.base_m)
    p.inject_fault("clear")
    assert math.isfinite(p.base_m) and abs(p.base_m - p.base_true_m) < 1e-6
    with pytest.raises(ValidationError, match="encoder-glitch"):
        p.inject_fault("smoke")


def test_mass_damper_plant_is_refused():
    plant = PlantFile(name="md", model="mass-damper", params={"m": 13, "b": 61, "k_m": 31})
    with pytest.raises(ValidationError, match="flexible-two-mass"):
        SimPlant(plant)


def test_example_file_is_the_default_plant():
    from pathlib import Path

    text = (Path(__file__).parents[2] / "examples" / "sim-stage.yaml").read_text()
    assert load_document(text, expected_kind="plant") == default_plant()


# --------------------------------------------------------------------------- like the seed


def _ramp(t_s: float) -> float:
    return min(max(t_s, 0.0), 1.0)  # 0 -> 1 m in 1 s (the appendix's yt(1001:end)-1)


def test_seed_ramp_gives_cm_residual_vibration_and_tracks():
    # seed: unshaped baseline vibration 10.1 cm; the move must not trip the
    # 0.25 m following-error limit nor the 1.25 m/s encoder limit
    plant = SimPlant()
    r = _pd_run(plant, _ramp, 5000)
    vib = np.max(np.abs(r["tip"][1000:] - 1.0))
    assert 0.05 < vib < 0.2
    assert np.max(np.abs(r["err"])) < 0.25
    assert plant.ok, plant.reason
    assert np.max(np.abs(r["u"])) == 10.0  # the move does saturate the amplifier


@pytest.mark.parametrize(("tip_mass_kg", "min_reduction"), [(1.481, 0.94), (2.599, 0.90)])
def test_seed_shaper_reduces_vibration(tip_mass_kg, min_reduction):
    # ZV(2.500 Hz, 0.0178) * ZVD(1.829 Hz, 0.0582) of Table 3, closed forms (Singhose);
    # the seed's hardware: at least 94% less vibration for every load tried
    def zv(fd, z):
        k = math.exp(-z * math.pi / math.sqrt(1 - z * z))
        return [(0.0, 1 / (1 + k)), (0.5 / fd, k / (1 + k))]

    def zvd(fd, z):
        k = math.exp(-z * math.pi / math.sqrt(1 - z * z))
        d = (1 + k) ** 2
        return [(0.0, 1 / d), (0.5 / fd, 2 * k / d), (1 / fd, k * k / d)]

    imp = [(t1 + t2, a1 * a2) for t1, a1 in zv(2.5, 0.0178) for t2, a2 in zvd(1.829, 0.0582)]
    t_end = 1.0 + imp[-1][0]
    plants = [SimPlant(), SimPlant()]
    for p in plants:
        p.set_tip_mass(tip_mass_kg)
    shaped = _pd_run(plants[0], lambda t: sum(a * _ramp(t - ti) for ti, a in imp), 6000)
    unshaped = _pd_run(plants[1], _ramp, 6000)
    vib_s = np.max(np.abs(shaped["tip"][round(t_end * 1000) :] - 1.0))
    vib_u = np.max(np.abs(unshaped["tip"][1000:] - 1.0))
    assert 1.0 - vib_s / vib_u >= min_reduction


def test_free_response_near_table3_unloaded():
    # Table 3: unloaded f_d 2.500 Hz, ζ 0.0178 (initial tip displacement, PD running)
    plant = SimPlant()
    plant.displace_tip(0.02)
    r = _pd_run(plant, lambda t: 0.0, 4000)
    f_d, zeta = _peaks_decrement(r["accel"], 1e-3, 6)
    assert f_d == pytest.approx(2.5, rel=0.02)
    assert 0.01 < zeta < 0.03
