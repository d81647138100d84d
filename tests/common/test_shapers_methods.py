"""Shaper methods: published values, constraints for damped modes, limits.

References:
- Singhose, Seering & Singer (1994, 1997) and Vaughan, Yano & Singhose, "Comparison
  of robust input shapers", J. Sound Vib. 315 (2008): insensitivity at V_tol = 5 %,
  ζ = 0 (also listed by the CRAWLAB input-shaping toolbox): ZV 0.06, EI 0.399,
  2-hump EI 0.726, 3-hump EI 0.965; durations in periods (ECOSYSTEM.md).
- Singhose's curve fits for damped UM-ZV / UM-ZVD impulse times, as published in
  J. J. Potter's `inputshaping` module (2014): t_i = (c0 + c1 ζ + c2 ζ² + c3 ζ³) T_n.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from common.errors import ValidationError
from common.shapers import (
    METHODS,
    ei,
    insensitivity,
    mzv,
    residual_vibration,
    three_hump_ei,
    two_hump_ei,
    um_zv,
    um_zvd,
    zv,
    zvd,
    zvdd,
)

DESIGNED = [name for name, info in METHODS.items() if info.design is not None]
ZERO_AT_MODE = {"zv", "zvd", "zvdd", "mzv", "um-zv", "um-zvd", "2hump-ei"}
HUMP_AT_MODE = {"ei", "3hump-ei"}  # V = V_tol exactly at the design frequency


def _design(name, f, zeta):
    return METHODS[name].design(f, zeta)


# --------------------------------------------------------------------------- published values


@pytest.mark.parametrize(
    ("method", "published"),
    [("zv", 0.06), ("ei", 0.399), ("2hump-ei", 0.726), ("3hump-ei", 0.965)],
)
def test_published_insensitivity_at_5_percent(method, published):
    # Vaughan, Yano & Singhose 2008 / CRAWLAB toolbox, ζ = 0, V_tol = 5 %. Tolerance
    # 0.002 (ZV: 0.005, the table gives two digits): the table's rounding and grid.
    seq = _design(method, 3.0, 0.0)
    width = insensitivity(seq, 3.0, 0.0, 0.05)
    assert width == pytest.approx(published, abs=0.005 if method == "zv" else 0.002)


def test_zv_insensitivity_matches_its_closed_form():
    # Undamped ZV: V(r) = |cos(π r / 2)| <= V_tol for |r - 1| <= (2/π) asin(V_tol).
    width = insensitivity(zv(1.0), 1.0, 0.0, 0.05)
    assert width == pytest.approx(4 / math.pi * math.asin(0.05), abs=1e-9)


def test_ei_insensitivity_matches_its_closed_form():
    # Undamped EI: V = |(1+V)/2 cos θ + (1-V)/2|, θ = π r; band edges where the
    # expression equals +V_tol: cos θ = (3V - 1)/(1 + V).
    v = 0.05
    theta = math.acos((3 * v - 1) / (1 + v))
    assert insensitivity(ei(1.0, 0.0, v), 1.0, 0.0, v) == pytest.approx(
        2 * (1 - theta / math.pi), abs=1e-9
    )


@pytest.mark.parametrize("method", DESIGNED)
def test_duration_in_periods_at_zero_damping(method):
    # ECOSYSTEM.md / Vaughan et al. 2008: ZV 0.5, MZV 0.75, ZVD 1, EI 1, ZVDD 1.5,
    # 2-hump EI 1.5, 3-hump EI 2; UM-ZV 1/3 and UM-ZVD 0.7323 (Singhose 1994).
    f = 2.0
    seq = _design(method, f, 0.0)
    assert seq.duration_s * f == pytest.approx(METHODS[method].duration_periods, abs=1e-3)
    assert seq.n_impulses == METHODS[method].n_impulses


def test_closed_forms_match_the_appendix_formulas():
    # Seed appendix: K = exp(-ζπ/sqrt(1-ζ²)); ZV [1, K]/(1+K); ZVD [1, 2K, K²]/(1+K)².
    zeta = 0.0582
    K = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    fd = 1.829
    f = fd / math.sqrt(1 - zeta**2)
    assert_allclose(zvd(f, zeta).amplitudes, np.array([1, 2 * K, K * K]) / (1 + K) ** 2)
    assert_allclose(zvd(f, zeta).times_s, [0, 0.5 / fd, 1 / fd], rtol=1e-14)
    assert_allclose(zv(f, zeta).amplitudes, np.array([1, K]) / (1 + K))
    assert_allclose(zvdd(f, zeta).amplitudes, np.array([1, 3 * K, 3 * K**2, K**3]) / (1 + K) ** 3)


def test_mzv_undamped_amplitudes():
    # Singhose's MZV, ζ = 0: A = [1 - 1/√2, √2 - 1, 1 - 1/√2] at [0, 3T/8, 3T/4].
    a1 = 1 - 1 / math.sqrt(2)
    seq = mzv(1.0)
    assert_allclose(seq.amplitudes, [a1, math.sqrt(2) - 1, a1], rtol=1e-12)
    assert_allclose(seq.times_s, [0, 0.375, 0.75], rtol=1e-12)


@pytest.mark.parametrize("zeta", [0.0, 0.1, 0.2, 0.3])
def test_um_shapers_match_singhose_curve_fits(zeta):
    # Curve fits of Singhose (as in Potter's inputshaping.py), in natural periods T_n.
    def cubic(c, z):
        return c[0] + c[1] * z + c[2] * z**2 + c[3] * z**3

    fits_zv = [(0.16724, 0.27242, 0.20345, 0), (0.33323, 0.00533, 0.17914, 0.20125)]
    fits_zvd = [
        (0.08945, 0.28411, 0.23013, 0.16401),
        (0.36613, -0.08833, 0.24048, 0.17001),
        (0.64277, 0.29103, 0.23262, 0.43784),
        (0.73228, 0.00992, 0.49385, 0.38633),
    ]
    f = 1.0  # T_n = 1 s
    assert_allclose(um_zv(f, zeta).times_s[1:], [cubic(c, zeta) for c in fits_zv], atol=2e-3)
    assert_allclose(um_zvd(f, zeta).times_s[1:], [cubic(c, zeta) for c in fits_zvd], atol=4e-3)
    assert um_zv(f, zeta).amplitudes.tolist() == [1.0, -1.0, 1.0]
    assert um_zvd(f, zeta).amplitudes.tolist() == [1.0, -1.0, 1.0, -1.0, 1.0]


def test_undamped_um_zv_is_exact():
    # Singhose 1994: UM-ZV, ζ = 0: impulses 1, -1, 1 at 0, T/6, T/3 exactly.
    assert_allclose(um_zv(1.0).times_s, [0, 1 / 6, 1 / 3], atol=1e-12)


# --------------------------------------------------------------------------- properties


@pytest.mark.parametrize("method", DESIGNED)
@settings(max_examples=25, deadline=None)
@given(
    f=st.floats(0.2, 50.0),
    zeta=st.floats(0.0, 0.3),
)
def test_every_method_keeps_the_final_value_and_cancels_the_mode(method, f, zeta):
    zeta = min(zeta, METHODS[method].zeta_max)  # 3-hump EI: 0.25 (see methods.py)
    seq = _design(method, f, zeta)
    assert seq.amplitude_sum == pytest.approx(1.0, abs=1e-12)
    assert seq.times_s[0] == 0.0 and np.all(np.diff(seq.times_s) > 0)
    if not METHODS[method].negative:
        assert np.all(seq.amplitudes > 0)
    v = float(residual_vibration(seq, f, zeta))
    if method in ZERO_AT_MODE:
        assert v < 1e-9
    else:  # the EI family: the hump at the mode is V_tol (5 % by default)
        assert v == pytest.approx(0.05, abs=1e-9)
    # Duration scales with the period: within 40 % of the undamped value for ζ <= 0.3.
    nominal = METHODS[method].duration_periods / (f * math.sqrt(1 - zeta**2))
    assert 0.6 * nominal < seq.duration_s < 1.4 * nominal


@pytest.mark.parametrize("method", ["ei", "2hump-ei", "3hump-ei"])
@pytest.mark.parametrize("zeta", [0.02, 0.1, 0.25, 0.3])
def test_damped_ei_family_keeps_its_shape(method, zeta):
    # The constraints the numerical solution meets: V <= V_tol around the mode with
    # humps of exactly V_tol and zeros between them (Singhose et al. 1997).
    zeta = min(zeta, METHODS[method].zeta_max)
    seq = _design(method, 1.0, zeta)
    r = np.linspace(0.1, 3.0, 58001)
    v = residual_vibration(seq, r, zeta)
    inner = np.arange(1, r.size - 1)
    peaks = inner[(v[inner] > v[inner - 1]) & (v[inner] > v[inner + 1])]
    dips = inner[(v[inner] < v[inner - 1]) & (v[inner] < v[inner + 1])]
    zeros = r[dips[v[dips] < 1e-3]]
    n_humps = METHODS[method].n_impulses - 2
    assert len(zeros) >= n_humps + 1
    humps = peaks[(r[peaks] > zeros[0]) & (r[peaks] < zeros[n_humps])]
    assert len(humps) == n_humps
    assert_allclose(v[humps], 0.05, atol=1e-5)  # grid resolution
    assert np.all(v[(r >= zeros[0]) & (r <= zeros[n_humps])] <= 0.05 + 1e-9)


@pytest.mark.parametrize("v_tol", [0.001, 0.02, 0.1, 0.2])
def test_ei_respects_v_tol(v_tol):
    seq = ei(2.0, 0.05, v_tol)
    assert float(residual_vibration(seq, 2.0, 0.05)) == pytest.approx(v_tol, abs=1e-9)


# --------------------------------------------------------------------------- limits


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: ei(1.0, 0.31), "zeta"),
        (lambda: three_hump_ei(1.0, 0.26), "zeta"),
        (lambda: zv(1.0, 1.0), "zeta"),
        (lambda: zv(1.0, -0.1), "zeta"),
        (lambda: ei(1.0, 0.0, 0.5), "v_tol"),
        (lambda: ei(1.0, 0.0, 0.0), "v_tol"),
        (lambda: two_hump_ei(-1.0, 0.0), "freq_hz"),
        (lambda: three_hump_ei(float("nan"), 0.0), "freq_hz"),
        (lambda: um_zvd(1.0, 0.5), "zeta"),
    ],
)
def test_out_of_range_inputs_name_field_and_bound(call, field):
    with pytest.raises(ValidationError) as info:
        call()
    assert info.value.field == field
    assert field in info.value.message


def test_v_tol_is_refused_by_methods_without_it():
    from common.shapers import check_mode_inputs

    with pytest.raises(ValidationError, match="v_tol does not apply") as info:
        check_mode_inputs("zvd", 1.0, 0.0, 0.05)
    assert info.value.field == "v_tol"
    with pytest.raises(ValidationError, match="not one of") as info:
        check_mode_inputs("zzv", 1.0, 0.0)
    assert info.value.field == "method"


def test_table_lists_every_method_spelled_as_in_files():
    from typing import get_args

    from common.schemas import ShaperMethod

    assert set(METHODS) == set(get_args(ShaperMethod))
