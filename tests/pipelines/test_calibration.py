"""Accelerometer calibration (the appendix's "Accelerometer Calibration Routine").

Reference: a free response of known initial displacement x_0 and known
calibration constant, generated here: the acceleration of x(t) = x_0 e^{-σt} cos ω_d t
is computed analytically and converted to volts with V = a / K_a + bias + noise
(the simulator's accelerometer model, common/schemas.AccelerometerParams).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from common.errors import ValidationError
from pipelines.calibration import calibrate_accelerometer, tip_position_from_accel

K_A = 9.81  # m/s² per V
X0_M = 0.05 * 0.0254  # the appendix's 0.05 in


def _accel_free_response(zeta=0.0178, fd_hz=2.5, noise_v=0.002, seed=0):
    t = np.arange(0, 6, 0.001)
    wd = 2 * np.pi * fd_hz
    sigma = zeta * wd / np.sqrt(1 - zeta**2)
    x = X0_M * np.exp(-sigma * t) * np.cos(wd * t)
    # x'' of e^{-σt} cos ω t, exactly
    a = (
        X0_M
        * np.exp(-sigma * t)
        * ((sigma**2 - wd**2) * np.cos(wd * t) + 2 * sigma * wd * np.sin(wd * t))
    )
    v = a / K_A + 0.002 + noise_v * np.random.default_rng(seed).standard_normal(t.size)
    return t, x, v


def test_calibration_constant_and_tip_position():
    t, x, v = _accel_free_response()
    cal = calibrate_accelerometer(t, v, X0_M, damped_freq_hz=2.5)
    # |a(0)| = x0 (ω_d² - σ²) ≈ x0 ω_d² (1 - ζ²): K_a within 1 %
    assert_allclose(cal.k_a_m_s2_per_v, K_A, rtol=0.01)
    pos = tip_position_from_accel(v, cal.k_a_m_s2_per_v, 2.5, sample_rate_hz=1000.0)
    # matches the true deflection about its trend line within 6 % of x0: the harmonic
    # approximation a = -ω_d² x neglects the quadrature term 2σω_d (2ζ = 3.6 % here)
    err = np.abs(pos - signal.detrend(x))
    assert np.max(err) < 0.06 * X0_M
    assert np.sqrt(np.mean(err**2)) < 0.02 * X0_M


def test_frequency_from_spectrum_when_not_given():
    t, _, v = _accel_free_response(fd_hz=1.829, zeta=0.0582)
    cal = calibrate_accelerometer(t, v, X0_M)
    assert_allclose(cal.damped_freq_hz, 1.829, rtol=0.01)


def test_appendix_sign_convention_flips_position():
    _, _, v = _accel_free_response()
    ours = tip_position_from_accel(v, K_A, 2.5, sample_rate_hz=1000.0)
    theirs = tip_position_from_accel(v, K_A, 2.5, sample_rate_hz=1000.0, accel_sign=-1)
    assert_allclose(theirs, -ours)


def test_zero_displacement_refused():
    t, _, v = _accel_free_response()
    with pytest.raises(ValidationError, match="x0_m"):
        calibrate_accelerometer(t, v, 0.0)
