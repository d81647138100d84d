"""Impulse sequences, multi-mode design from a ShaperFile, and deployment validation."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.errors import ValidationError
from common.schemas import ShaperFile, load_document, parse_document
from common.shapers import (
    ImpulseSequence,
    convolve,
    design_shaper,
    residual_vibration,
    shaper_summary,
    validate_shaper,
    zv,
    zvd,
)


def _file(*modes, **extra) -> ShaperFile:
    return parse_document({"kind": "shaper", "name": "t", "modes": list(modes), **extra})


# --------------------------------------------------------------------------- impulses


def test_sequence_sorts_merges_and_shifts_to_zero():
    seq = ImpulseSequence([0.3, 0.1, 0.3], [0.25, 0.5, 0.25])
    assert seq.times_s.tolist() == pytest.approx([0.0, 0.2])
    assert seq.amplitudes.tolist() == [0.5, 0.5]
    with pytest.raises(ValueError):
        seq.times_s[0] = 1.0  # immutable


@pytest.mark.parametrize(
    ("times", "amps", "field"),
    [([-0.1, 0.0], [0.5, 0.5], "times_s"), ([0.0], [np.nan], "amplitudes"), ([], [], "times_s")],
)
def test_sequence_rejects_bad_input(times, amps, field):
    with pytest.raises(ValidationError) as info:
        ImpulseSequence(times, amps)
    assert info.value.field == field


def test_convolution_of_modes_cancels_both():
    # Seed eq. (8): the ZV ⊗ ZVD shaper has zero vibration at both modes; duration adds.
    a, b = zv(2.5, 0.0178), zvd(1.83, 0.0582)
    seq = convolve(a, b)
    assert seq.duration_s == pytest.approx(a.duration_s + b.duration_s)
    assert seq.n_impulses == 6
    assert float(residual_vibration(seq, 2.5, 0.0178)) < 1e-12
    assert float(residual_vibration(seq, 1.83, 0.0582)) < 1e-12
    # V of a convolution is the product of the V's (independent check).
    f = np.linspace(0.1, 10, 50)
    assert_allclose(
        residual_vibration(seq, f, 0.03),
        residual_vibration(a, f, 0.03) * residual_vibration(b, f, 0.03),
        atol=1e-12,
    )
    # Convolution merges coincident impulses: ZV ⊗ ZV at the same mode is ZVD.
    assert_allclose(convolve(zv(2.0, 0.05), zv(2.0, 0.05)).amplitudes, zvd(2.0, 0.05).amplitudes)


def test_residual_vibration_against_direct_formula():
    # Singhose's V(ω, ζ) written out term by term for a 3-impulse sequence.
    seq = ImpulseSequence([0.0, 0.21, 0.5], [0.3, 0.5, 0.2])
    f, z = 1.7, 0.12
    w, wd = 2 * np.pi * f, 2 * np.pi * f * np.sqrt(1 - z * z)
    c = sum(
        a * np.exp(z * w * t) * np.cos(wd * t)
        for t, a in zip(seq.times_s, seq.amplitudes, strict=True)
    )
    s = sum(
        a * np.exp(z * w * t) * np.sin(wd * t)
        for t, a in zip(seq.times_s, seq.amplitudes, strict=True)
    )
    ref = np.exp(-z * w * 0.5) * np.hypot(c, s)
    assert float(residual_vibration(seq, f, z)) == pytest.approx(ref, rel=1e-13)


# --------------------------------------------------------------------------- files


def test_damped_frequency_and_natural_frequency_give_the_same_shaper():
    zeta = 0.0582
    by_damped = design_shaper(_file({"method": "zvd", "damped_freq_hz": 1.829, "zeta": zeta}))
    by_natural = design_shaper(
        _file({"method": "zvd", "freq_hz": 1.829 / np.sqrt(1 - zeta**2), "zeta": zeta})
    )
    assert_allclose(by_damped.times_s, by_natural.times_s, rtol=1e-14)
    assert by_damped.duration_s == pytest.approx(1 / 1.829, rel=1e-14)  # one damped period


def test_custom_shaper_accepted_within_1e_9():
    ok = _file(
        {
            "method": "custom",
            "impulses": [
                {"time_s": 0, "amplitude": 0.5},
                {"time_s": 0.2, "amplitude": 0.5 + 5e-10},
            ],
        }
    )
    assert validate_shaper(ok).n_impulses == 2


@pytest.mark.parametrize(
    ("mode", "field"),
    [
        (
            {
                "method": "custom",
                "impulses": [
                    {"time_s": 0, "amplitude": 0.5},
                    {"time_s": 0.2, "amplitude": 0.5 + 2e-9},
                ],
            },
            "modes.0.impulses",
        ),
        (
            {"method": "custom", "impulses": [{"time_s": 0.1, "amplitude": 1.0}]},
            "modes.0.impulses",
        ),
        ({"method": "ei", "freq_hz": 2.0, "zeta": 0.35}, "modes.0.zeta"),
        ({"method": "ei", "freq_hz": 2.0, "zeta": 0.05, "v_tol": 0.3}, "modes.0.v_tol"),
        ({"method": "zvd", "freq_hz": 2.0, "zeta": 0.05, "v_tol": 0.05}, "modes.0.v_tol"),
        ({"method": "si", "band_hz": [1.0, 5.0], "zeta": 0.0}, "modes.0.band_hz"),
        ({"method": "zv", "freq_hz": 0.01, "zeta": 0.0}, "modes"),  # 50 s > 30 s
    ],
)
def test_validate_shaper_refuses(mode, field):
    with pytest.raises(ValidationError) as info:
        validate_shaper(_file(mode))
    assert info.value.field == field
    assert field in info.value.message or "duration" in info.value.message


@pytest.mark.parametrize(
    "mode",
    [
        {"method": "zv", "freq_hz": 2.0, "zeta": 1.0},  # schema: zeta < 1
        {"method": "custom", "impulses": [{"time_s": -0.1, "amplitude": 1.0}]},  # time >= 0
        {"method": "zv", "freq_hz": 2.0, "damped_freq_hz": 2.0},  # exactly one frequency
    ],
)
def test_schema_refuses_before_design(mode):
    with pytest.raises(ValidationError) as info:
        _file(mode)
    assert info.value.field.startswith("modes.0")


def test_every_method_validates_from_a_file():
    text = """
kind: shaper
name: all
modes:
  - {method: zv, freq_hz: 1.0, zeta: 0.01}
  - {method: zvd, damped_freq_hz: 1.2, zeta: 0.02}
  - {method: zvdd, freq_hz: 1.4, zeta: 0.03}
  - {method: mzv, freq_hz: 1.6, zeta: 0.04}
  - {method: ei, freq_hz: 1.8, zeta: 0.05, v_tol: 0.03}
  - {method: 2hump-ei, freq_hz: 2.0, zeta: 0.06}
  - {method: 3hump-ei, freq_hz: 2.2, zeta: 0.07}
  - {method: um-zv, freq_hz: 9.0, zeta: 0.01}
"""
    seq = validate_shaper(load_document(text, "shaper"))
    assert seq.amplitude_sum == pytest.approx(1.0, abs=1e-12)


def test_shaper_summary_is_json_ready():
    import json

    summary = shaper_summary(
        _file(
            {"method": "zv", "damped_freq_hz": 2.5, "zeta": 0.0178},
            {"method": "zvd", "damped_freq_hz": 1.829, "zeta": 0.0582},
        ),
        n_points=51,
    )
    json.dumps(summary, allow_nan=False)
    assert set(summary) == {"impulses", "duration_s", "modes", "sensitivity"}
    assert [m["method"] for m in summary["modes"]] == ["zv", "zvd"]
    assert all(m["v_at_mode"] < 1e-12 for m in summary["modes"])
    assert len(summary["sensitivity"]["freq_hz"]) == 51
    assert [c["zeta"] for c in summary["sensitivity"]["curves"]] == [0.0178, 0.0582]
    assert summary["sensitivity"]["curves"][0]["v"][0] == pytest.approx(1.0)  # V(0) = 1


def test_summary_and_validation_of_a_custom_shaper_without_frequency():
    shaper = _file(
        {
            "method": "custom",
            "impulses": [{"time_s": 0.0, "amplitude": 0.5}, {"time_s": 0.25, "amplitude": 0.5}],
        }
    )
    assert validate_shaper(shaper).duration_s == 0.25
    summary = shaper_summary(shaper, n_points=21)
    assert summary["modes"][0]["freq_hz"] is None
    # Two equal impulses 0.25 s apart cancel 2 Hz exactly (ZV at 2 Hz, ζ = 0).
    freqs = summary["sensitivity"]["freq_hz"]
    v = summary["sensitivity"]["curves"][0]["v"]
    assert freqs[-1] == pytest.approx(20.0)
    assert v[freqs.index(2.0)] == pytest.approx(0.0, abs=1e-12)


def test_no_solution_is_a_validation_error_naming_zeta():
    # 3-hump EI with V_tol 20 % has no solution of its constraints at ζ = 0.25
    # (the solution branch from ζ = 0 ends near ζ = 0.14).
    with pytest.raises(ValidationError) as info:
        validate_shaper(_file({"method": "3hump-ei", "freq_hz": 2.0, "zeta": 0.25, "v_tol": 0.2}))
    assert info.value.field == "modes.0.zeta"
    assert "lower zeta or v_tol" in info.value.message


def test_modes_above_nyquist_are_refused_given_the_loop_rate():
    shaper = _file({"method": "zv", "freq_hz": 600.0, "zeta": 0.0})
    validate_shaper(shaper)  # fine as math
    with pytest.raises(ValidationError, match="Nyquist") as info:
        validate_shaper(shaper, sample_rate_hz=1000.0)
    assert info.value.field == "modes.0.freq_hz"
    band = _file({"method": "si", "band_hz": [300.0, 520.0], "zeta": 0.0})
    with pytest.raises(ValidationError, match="520 Hz"):
        validate_shaper(band, sample_rate_hz=1000.0)
