"""Specified-insensitivity shapers.

Reference: Singhose, Seering & Singer, "Input shaping for vibration reduction with
specified insensitivity to modeling errors" (1996): an SI shaper keeps V <= V_tol
over the requested band and is shorter than an EI-family shaper covering it.
Coverage is checked here on a grid independent of the one the optimiser uses.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import ValidationError
from common.shapers import insensitive_band, residual_vibration, si, three_hump_ei, two_hump_ei


def _scaled_to_cover(design, lo, hi, zeta, v_tol=0.05):
    """An EI-family shaper time-scaled so its V <= v_tol band sits over [lo, hi]."""
    seq = design(1.0, zeta, v_tol)
    b1, b2 = insensitive_band(seq, 1.0, zeta, v_tol)
    if b2 / b1 < hi / lo:
        return None
    return seq.scaled_in_time(np.sqrt((b1 / lo) * (b2 / hi)))


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.2])
@pytest.mark.parametrize("band", [(1.9, 2.1), (1.6, 2.4), (1.2, 3.0)])
def test_si_covers_its_band(band, zeta):
    seq = si(band, zeta, 0.05)
    f = np.linspace(band[0], band[1], 10007)
    assert np.max(residual_vibration(seq, f, zeta)) <= 0.05 * (1 + 1e-9)
    assert seq.amplitude_sum == pytest.approx(1.0, abs=1e-12)
    assert np.all(seq.amplitudes >= 0)


@pytest.mark.parametrize("zeta", [0.0, 0.05])
def test_si_is_shorter_than_the_3hump_ei_over_the_same_band(zeta):
    # A band (high/low 2.6) the 2-hump EI cannot cover but the 3-hump EI can.
    lo, hi = 1.1, 2.9
    assert _scaled_to_cover(two_hump_ei, lo, hi, zeta) is None
    ehump3 = _scaled_to_cover(three_hump_ei, lo, hi, zeta)
    f = np.linspace(lo, hi, 5001)
    assert np.max(residual_vibration(ehump3, f, zeta)) <= 0.05 * (1 + 1e-9)
    seq = si((lo, hi), zeta, 0.05)
    assert seq.duration_s < 0.97 * ehump3.duration_s


def test_si_with_one_frequency_covers_plus_minus_10_percent():
    from common.schemas import parse_document
    from common.shapers import design_shaper

    shaper = parse_document(
        {"kind": "shaper", "name": "s", "modes": [{"method": "si", "freq_hz": 4.0, "zeta": 0.02}]}
    )
    seq = design_shaper(shaper)
    f = np.linspace(3.6, 4.4, 2001)
    assert np.max(residual_vibration(seq, f, 0.02)) <= 0.05 * (1 + 1e-9)


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (((2.0, 1.0), 0.0, 0.05), "band_hz"),
        (((1.0, 4.0), 0.0, 0.05), "band_hz"),
        (((1.0, 2.0), 0.5, 0.05), "zeta"),
        (((1.0, 2.0), 0.0, 0.9), "v_tol"),
    ],
)
def test_si_refuses_bad_inputs(args, field):
    with pytest.raises(ValidationError) as info:
        si(*args)
    assert info.value.field == field


@pytest.mark.slow
@settings(max_examples=12, deadline=None)
@given(f=st.floats(0.2, 50.0), zeta=st.floats(0.0, 0.3), half_width=st.floats(0.02, 0.4))
def test_si_property_over_frequency_and_damping(f, zeta, half_width):
    band = (f * (1 - half_width), f * (1 + half_width))
    seq = si(band, zeta, 0.05)
    assert seq.amplitude_sum == pytest.approx(1.0, abs=1e-12)
    assert seq.times_s[0] == 0.0
    grid = np.linspace(band[0], band[1], 4001)
    assert np.max(residual_vibration(seq, grid, zeta)) <= 0.05 * (1 + 1e-9)
