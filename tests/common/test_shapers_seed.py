"""The seed's ZV ⊗ ZVD shaper, reproduced from its MATLAB appendix.

Reference: the lab report in shared/seed/, "Shaper Design & Control System Setup
Routine" (Td=[0.4 0.5467]; z=[0.0178 0.0582]; K=exp(-z*pi/sqrt(1-z^2));
k2=floor((1/2)*(Td/Ts))+1; k3=2*k2-1; Shapernum=conv(ZVnum,ZVDnum)) and the text
of "Input Shaping": "6 pulses over 747 ms ... 747 elements".
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.schemas import load_document
from common.shapers import (
    ShaperStepper,
    design_shaper,
    discretize,
    discretize_shaper,
    residual_vibration,
    validate_shaper,
    zv,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "pickplace.yaml"


def _appendix_shapernum() -> np.ndarray:
    """The appendix's MATLAB, line by line (1-based indices kept, shifted on assignment)."""
    Ts = 0.001
    Td = [0.4, 0.5467]
    z = [0.0178, 0.0582]
    # ZV shaper for unload frequency
    K = math.exp(-z[0] * math.pi / math.sqrt(1 - z[0] ** 2))
    k1 = 1
    k2 = math.floor((1 / 2) * (Td[0] / Ts)) + 1
    A1 = 1 / (1 + K)
    A2 = K / (1 + K)
    ZVnum = np.zeros(k2)
    ZVnum[k1 - 1] = A1
    ZVnum[k2 - 1] = A2
    # ZVD shaper for load frequency
    K = math.exp(-z[1] * math.pi / math.sqrt(1 - z[1] ** 2))
    k1 = 1
    k2 = math.floor((1 / 2) * (Td[1] / Ts)) + 1
    k3 = 2 * k2 - 1
    A1 = 1 / (1 + K) ** 2
    A2 = 2 * K / (1 + K) ** 2
    A3 = K**2 / (1 + K) ** 2
    ZVDnum = np.zeros(k3)
    ZVDnum[k1 - 1] = A1
    ZVDnum[k2 - 1] = A2
    ZVDnum[k3 - 1] = A3
    return np.convolve(ZVnum, ZVDnum)


@pytest.fixture(scope="module")
def seed_file():
    return load_document(EXAMPLE.read_text(), "shaper")


def test_example_file_is_the_seed_shaper(seed_file):
    # docs/cli.md#files-a-user-writes: zv at f_d 2.500 Hz ζ 0.0178, zvd at f_d 1.829 Hz ζ 0.0582.
    assert seed_file.name == "pickplace"
    assert [(m.method, m.damped_freq_hz, m.zeta) for m in seed_file.modes] == [
        ("zv", 2.5, 0.0178),
        ("zvd", 1.829, 0.0582),
    ]
    assert seed_file.discretization == "exact"


def test_floor_rounding_reproduces_the_appendix(seed_file):
    reference = _appendix_shapernum()
    taps = discretize_shaper(seed_file, 1000.0, "floor")
    # The seed's text: 6 non-zero taps, 747 elements.
    assert np.count_nonzero(reference) == 6 and reference.size == 747
    assert taps.n_taps == 6
    assert taps.length == 747
    assert_allclose(taps.to_fir(), reference, rtol=0, atol=1e-15)
    assert taps.delays.tolist() == [0, 200, 273, 473, 546, 746]


def test_continuous_shaper_is_six_impulses_over_747_ms(seed_file):
    seq = design_shaper(seed_file)
    assert seq.n_impulses == 6
    # 0.2 s + 1/1.829 s (Table 3 periods): 0.7467 s, "6 pulses over 747 ms".
    assert seq.duration_s == pytest.approx(0.2 + 1 / 1.829, abs=1e-12)
    assert seq.amplitude_sum == pytest.approx(1.0, abs=1e-15)


def test_exact_splitting_leaves_no_vibration_at_both_modes(seed_file):
    taps = discretize_shaper(seed_file, 1000.0, "exact")
    as_impulses = taps.as_impulses()  # taps treated as impulses at their sample times
    for mode in seed_file.modes:
        v = float(residual_vibration(as_impulses, mode.natural_freq_hz, mode.zeta))
        assert v < 1e-4, (mode.method, v)
    assert taps.amplitudes.sum() == pytest.approx(1.0, abs=1e-14)


def _v_by_hand(delays, amps, fs, f_hz):
    """|Σ a_j exp(iω k_j/fs)| for an undamped mode: V computed independently of the library."""
    w = 2 * math.pi * f_hz
    return abs(
        sum(
            a * complex(math.cos(w * k / fs), math.sin(w * k / fs))
            for k, a in zip(delays, amps, strict=True)
        )
    )


@pytest.mark.parametrize("fs", [1000.0, 100.0])
def test_exact_splitting_beats_floor_for_zv_at_the_loaded_mode(fs):
    # ZV at 1.829 Hz, ζ = 0: second impulse at T/2 = 0.27337 s, between samples.
    seq = zv(1.829, 0.0)
    x = seq.times_s[1] * fs
    k, alpha = math.floor(x), x - math.floor(x)
    v_floor_ref = _v_by_hand([0, k], [0.5, 0.5], fs, 1.829)
    v_exact_ref = _v_by_hand([0, k, k + 1], [0.5, 0.5 * (1 - alpha), 0.5 * alpha], fs, 1.829)
    # Analytic: an impulse late by Δ leaves V = |sin(ωΔ/2)|.
    delta = seq.times_s[1] - k / fs
    assert v_floor_ref == pytest.approx(abs(math.sin(2 * math.pi * 1.829 * delta / 2)), rel=1e-9)
    floor = discretize(seq, fs, "floor").as_impulses()
    exact = discretize(seq, fs, "exact").as_impulses()
    assert float(residual_vibration(floor, 1.829)) == pytest.approx(v_floor_ref, rel=1e-9)
    assert float(residual_vibration(exact, 1.829)) == pytest.approx(v_exact_ref, rel=1e-6)
    assert v_exact_ref < v_floor_ref / 25
    if fs == 100.0:
        # ECOSYSTEM.md "Input-shaping references", 10 ms: rounding 2.0 %, splitting ~0.07 %.
        assert v_floor_ref == pytest.approx(0.020, rel=0.05)
        assert v_exact_ref == pytest.approx(7e-4, rel=0.1)


def test_stepper_from_file_runs_the_seed_shaper(seed_file):
    from scipy.signal import lfilter

    validate_shaper(seed_file)
    stepper = ShaperStepper.from_file(seed_file, 1000.0)
    assert stepper.n_taps == 10  # 6 impulses, 4 of them between samples, split in two
    ramp = np.clip(np.arange(3000) / 1000.0, 0.0, 1.0)  # the seed's 0 → 1 m in 1 s
    out = np.array([stepper.step(float(x)) for x in ramp])
    assert_allclose(out, lfilter(stepper.taps.to_fir(), [1.0], ramp), rtol=0, atol=1e-12)
    assert out[-1] == pytest.approx(1.0, abs=1e-12)
