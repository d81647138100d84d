"""Log decrement (seed eqs. 4–5) on synthetic free responses with known f_d and ζ.

Reference values: the parameters the signals are generated with
(tests/pipelines/_signals.py); the two-regime shape is the seed's Figure 8
observation. Tolerances are the issue's: f within 1 %, ζ within 10 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.errors import ValidationError
from pipelines.decrement import log_decrement, zeta_from_log_decrement
from tests.pipelines._signals import free_response


def test_eq5_against_closed_form():
    # eq. (5) inverts δ = 2πζ/√(1-ζ²) exactly (the decrement of a damped sinusoid)
    zeta = np.array([0.0178, 0.0582, 0.2])
    delta = 2 * np.pi * zeta / np.sqrt(1 - zeta**2)
    assert_allclose(zeta_from_log_decrement(delta), zeta, rtol=1e-12)


@pytest.mark.parametrize("fd_hz, zeta", [(2.5, 0.0178), (1.829, 0.0582)])  # seed Table 3
def test_single_regime_recovers_table3_modes(fd_hz, zeta):
    rng = np.random.default_rng(3)
    t, x, _ = free_response(rng, damped_freq_hz=fd_hz, zeta_stopped=zeta, t_stop_s=None)
    res = log_decrement(t, x)
    assert res.detected_by == "none" and len(res.regimes) == 1
    assert_allclose(res.damped_freq_hz, fd_hz, rtol=0.01)
    assert_allclose(res.zeta, zeta, rtol=0.10)
    # per-cycle values follow eq. 4 and eq. 5
    c = res.cycles[0]
    assert_allclose(c.log_decrement, math.log(c.amplitude / res.cycles[1].amplitude))
    assert_allclose(c.zeta, zeta_from_log_decrement(c.log_decrement))


@pytest.mark.parametrize("use_base", [False, True])
def test_two_regimes_reported_separately(use_base):
    rng = np.random.default_rng(4)
    t, x, base = free_response(rng, zeta_moving=0.06, zeta_stopped=0.0178, t_stop_s=1.6)
    res = log_decrement(t, x, base_m=base if use_base else None)
    assert res.detected_by == ("base" if use_base else "change_point")
    moving, stopped = res.regimes
    assert (moving.name, stopped.name) == ("base_moving", "base_stopped")
    assert_allclose([moving.damped_freq_hz, stopped.damped_freq_hz], 2.5, rtol=0.01)
    assert_allclose(moving.zeta, 0.06, rtol=0.10)
    assert_allclose(stopped.zeta, 0.0178, rtol=0.10)
    assert 1.0 < stopped.t_start_s < 2.3  # the switch is at 1.6 s
    # top-level values are the longest regime's (here the structural one, as Table 3)
    assert stopped.n_cycles > moving.n_cycles and res.zeta == stopped.zeta
    d = res.to_dict()
    assert set(d) >= {"damped_freq_hz", "zeta", "log_decrement", "cycles", "regimes"}


def test_one_regime_over_two_regime_data_is_biased():
    # why regimes matter: forcing one line mixes the two rates (ζ off by far more than 10 %)
    rng = np.random.default_rng(4)
    t, x, _ = free_response(rng, zeta_moving=0.06, zeta_stopped=0.0178, t_stop_s=1.6)
    res = log_decrement(t, x, detect_regimes=False)
    assert abs(res.zeta / 0.0178 - 1) > 0.3 and abs(res.zeta / 0.06 - 1) > 0.3


def test_offset_and_filter_do_not_bias():
    # a 2 V accelerometer bias and 50 Hz interference removed by the 20 Hz filter
    rng = np.random.default_rng(5)
    t, x, _ = free_response(rng, t_stop_s=None, offset=2.0)
    x = x + 0.2 * np.sin(2 * np.pi * 50 * t)
    res = log_decrement(t, x, cutoff_hz=20.0)
    assert_allclose(res.damped_freq_hz, 2.5, rtol=0.01)
    assert_allclose(res.zeta, 0.0178, rtol=0.10)


def test_no_oscillation_is_refused():
    t = np.arange(0, 2, 0.001)
    with pytest.raises(ValidationError):
        log_decrement(t, np.random.default_rng(0).standard_normal(t.size) * 1e-3 + 1.0)


def test_simulated_stage_free_response_shows_both_regimes():
    # The simulated stage (target.sim_plant: stiction, Coulomb and viscous track friction,
    # 1 µm encoder, noisy accelerometer) with the seed's PD holding the base: a 5 cm tip
    # release moves the base at first (fast decay), then stiction holds it and only the
    # spring damps the tip. Reference: Table 3's unloaded mode, 2.500 Hz and ζ 0.0178,
    # which the simulator is built to reproduce once the base has stopped.
    from common.controllers import ControllerStepper, DiscreteTF
    from target.sim_plant import SimPlant

    plant = SimPlant()
    plant.set_tip_mass(1.481)
    plant.reset(base_m=0.5, tip_offset_m=0.05)
    pd_ctrl = ControllerStepper(DiscreteTF((2750.0, -2612.5), (1.0, 0.0), 1000.0))
    n = 8000
    t, base, accel = np.arange(n) / 1000.0, np.empty(n), np.empty(n)
    for k in range(n):
        base[k], accel[k] = plant.base_m, plant.accel_v
        plant.step(pd_ctrl.step(0.5 - plant.base_m))
    res = log_decrement(t, accel, base_m=base)
    assert res.detected_by == "base"
    moving, stopped = res.regimes
    assert moving.zeta > 2 * stopped.zeta
    assert_allclose(stopped.damped_freq_hz, 2.5, rtol=0.01)
    assert_allclose(stopped.zeta, 0.0178, rtol=0.10)


# --------------------------------------------------------------------------- headline f_d


def _decay(rng, fd_hz, zeta, noise, offset, duration_s=8.0, fs=1000.0):
    t = np.arange(0.0, duration_s, 1.0 / fs)
    sigma = zeta * 2 * np.pi * fd_hz / math.sqrt(1 - zeta**2)
    phase = rng.uniform(0, 2 * np.pi)
    x = np.exp(-sigma * t) * np.cos(2 * np.pi * fd_hz * t + phase) + offset
    return t, x + noise * rng.standard_normal(t.size), sigma


def _crossing_std_rel(fd_hz, sigma, noise, t_end_s, fs=1000.0, cutoff_hz=20.0):
    """Predicted relative 1-σ error of f_d from a line through the zero crossings.

    After the 20 Hz low-pass the noise is σ_f = σ·√(2 f_c/f_s); a crossing at t_k is
    timed to σ_f/(A_k ω_d) (A_k = e^(−σ t_k), the slope there A_k ω_d); the crossings
    are ≥ 1/(2 f_d) apart, far beyond the filtered noise's correlation time, so
    independent; the least-squares slope h of t_k = t_0 + k h has var Σ c_k² var(t_k)
    with c_k = (k − k̄)/Σ(k − k̄)², and δf/f = δh/h.
    """
    sf = noise * math.sqrt(2 * cutoff_hz / fs)
    tk = np.arange(0.0, t_end_s, 0.5 / fd_hz)
    var_t = (sf / (np.exp(-sigma * tk) * 2 * np.pi * fd_hz)) ** 2
    k = np.arange(tk.size, dtype=float)
    c = (k - k.mean()) / np.sum((k - k.mean()) ** 2)
    return math.sqrt(float(np.sum(c**2 * var_t))) / (0.5 / fd_hz)


def test_headline_damped_frequency_with_hidden_parameters():
    """Random f_d, ζ, noise and offset (seeded) from the issue's ranges (1.6–4.2 Hz,
    ζ 0.004–0.04, 0.5–5 % noise): the headline f_d of ``lsctl analyze decrement``
    (pipelines.free_response.analyze_free_response) against the truth, within 6 σ of
    the zero-crossing estimator's predicted accuracy (plus 2e-4 for what the model
    of the estimator leaves out: the crossings' window, the midline's estimate)."""
    import pandas as pd

    from pipelines.free_response import analyze_free_response

    rng = np.random.default_rng(15)
    worst = 0.0
    for _ in range(12):
        fd, zeta = rng.uniform(1.6, 4.2), rng.uniform(0.004, 0.04)
        noise, offset = rng.uniform(0.005, 0.05), rng.uniform(-0.5, 0.5)
        t, x, sigma = _decay(rng, fd, zeta, noise, offset)
        out = analyze_free_response(pd.DataFrame({"t_s": t, "accel_v": x}))
        regime = out["regimes"][out["primary_regime"]]
        t_end = regime["t_end_s"] - regime["t_start_s"]
        tol = 6 * _crossing_std_rel(fd, sigma, noise, t_end) + 2e-4
        err = out["damped_freq_hz"] / fd - 1
        worst = max(worst, abs(err) / tol)
        assert abs(err) < tol, (fd, zeta, noise, err, tol)
        assert out["cycles"] and all("period_s" in c for c in out["cycles"])  # the table stays
    assert worst < 1.0


def test_headline_beats_the_peak_periods_on_the_issues_case():
    """Issue 15's case, a clean 1.83 Hz decay with 3 % noise: the peak-to-peak periods
    (the per-cycle table, the seed's method) scatter by ~1 %; the headline f_d is within
    0.1 % on every seed."""
    import pandas as pd

    from pipelines.free_response import analyze_free_response

    period_errs = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        t, x, _ = _decay(rng, 1.83, 0.02, 0.03, 0.0)
        out = analyze_free_response(pd.DataFrame({"t_s": t, "accel_v": x}))
        assert out["damped_freq_hz"] == pytest.approx(1.83, rel=1e-3)
        periods = [c["period_s"] for c in out["cycles"] if c["period_s"] is not None]
        period_errs += [abs(1 / (p * 1.83) - 1) for p in periods]
    assert max(period_errs) > 3e-3  # the per-cycle estimate is the coarse one


def _parity_crossing_std_rel(fd_hz, sigma_1_s, noise, t_start_s, t_end_s, fs=1000.0, fc=20.0):
    """Predicted relative 1-σ error of f_d from the crossings a quarter period either side
    of a regime's first and last peaks, fitted by t_k = t_0 + k h ± Δ (one intercept per
    direction); each crossing timed to σ_f / (A_k ω_d) as in :func:`_crossing_std_rel`,
    independent; var(h) the [1, 1] element of (XᵀX)⁻¹ Xᵀ diag(var t_k) X (XᵀX)⁻¹."""
    sf = noise * math.sqrt(2 * fc / fs)
    tk = np.arange(t_start_s - 0.25 / fd_hz, t_end_s + 0.25 / fd_hz + 1e-9, 0.5 / fd_hz)
    var_t = (sf / (np.exp(-sigma_1_s * tk) * 2 * np.pi * fd_hz)) ** 2
    k = np.arange(tk.size, dtype=float)
    x = np.column_stack([np.ones_like(k), k, np.where(k % 2 > 0.5, 1.0, -1.0)])
    inv = np.linalg.inv(x.T @ x)
    cov = inv @ x.T @ np.diag(var_t) @ x @ inv
    return math.sqrt(cov[1, 1]) / (0.5 / fd_hz)


@pytest.mark.parametrize("zeta_moving", [0.08, 0.12])
def test_a_two_cycle_first_regime_with_an_offset(zeta_moving):
    """The loaded stage's first regime: two fast-decaying cycles of 1.88 Hz (ζ 0.08 as
    the simulated stage's 2.599 kg pluck), then the base stops (ζ 0.0134), with a 0.3
    offset (30 % of the first amplitude) and 1 % noise. Its three or four crossings hold
    too few whole cycles for a midline of their own, and an offset's error alternates the
    half periods; the f_d is within 6 σ of the crossings' predicted noise plus 5e-4 (the
    estimator's error without noise, measured -2.1e-4 to -2.7e-4: the window meets the
    envelope's kink at the switch), and does not depend on the offset."""
    fd = 1.88
    sigma = zeta_moving * 2 * np.pi * fd / math.sqrt(1 - zeta_moving**2)
    for seed in range(10):
        rng = np.random.default_rng(seed)
        t, x, base = free_response(
            rng, damped_freq_hz=fd, zeta_moving=zeta_moving, zeta_stopped=0.0134, t_stop_s=1.3
        )
        first = log_decrement(t, x, base_m=base).regimes[0]
        assert first.name == "base_moving" and first.n_cycles == 2
        tol = 6 * _parity_crossing_std_rel(fd, sigma, 0.01, first.t_start_s, first.t_end_s)
        assert abs(first.damped_freq_hz / fd - 1) < tol + 5e-4, (seed, first.damped_freq_hz, tol)
    rng = np.random.default_rng(0)
    t, x, base = free_response(
        rng,
        damped_freq_hz=fd,
        zeta_moving=zeta_moving,
        zeta_stopped=0.0134,
        t_stop_s=1.3,
        noise=0.0,
        offset=0.0,
    )
    f_by_offset = [
        log_decrement(t, x + offset, base_m=base).regimes[0].damped_freq_hz
        for offset in (0.0, 0.3, -0.5)
    ]
    assert_allclose(f_by_offset, f_by_offset[0], rtol=1e-9)
