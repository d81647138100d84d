"""Damped-sinusoid fit, the second free-response estimator, against the decrement.

Reference values: the parameters of the generated signals (tests/pipelines/_signals.py).
Which estimator wins when:
- heavy noise (rms 30–60 % of the initial amplitude): the fit (it uses every
  sample; the decrement only the peaks) — shown below over several seeds;
- the seed's two-regime decay: the decrement (its change point splits the
  regimes; one sinusoid over the whole record averages the two rates); the fit is
  accurate again once run per regime on the decrement's boundaries.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipelines.decrement import log_decrement
from pipelines.fit import fit_damped_sinusoid, fit_regimes
from tests.pipelines._signals import free_response


def test_fit_recovers_mode_with_uncertainty():
    rng = np.random.default_rng(10)
    t, x, _ = free_response(rng, damped_freq_hz=1.829, zeta_stopped=0.0582, t_stop_s=None)
    fit = fit_damped_sinusoid(t, x, t_start_s=0.0)
    assert_allclose(fit.damped_freq_hz, 1.829, rtol=0.01)
    assert_allclose(fit.zeta, 0.0582, rtol=0.10)
    # the 1-σ uncertainty is small but not zero, and the truth lies within 4σ
    assert 0 < fit.zeta_std < 0.01 * fit.zeta
    assert abs(fit.zeta - 0.0582) < 4 * fit.zeta_std
    assert abs(fit.damped_freq_hz - 1.829) < 4 * fit.damped_freq_hz_std
    assert_allclose(fit.offset, 0.3, atol=0.01)


@pytest.mark.parametrize("noise", [0.3, 0.6])
def test_fit_wins_under_heavy_noise(noise):
    fit_err, dec_err = [], []
    for seed in range(4):
        t, x, _ = free_response(np.random.default_rng(seed), t_stop_s=None, noise=noise)
        fit = fit_damped_sinusoid(t, x, t_start_s=0.0)
        assert_allclose(fit.damped_freq_hz, 2.5, rtol=0.01)
        assert_allclose(fit.zeta, 0.0178, rtol=0.10)
        fit_err.append(abs(fit.zeta / 0.0178 - 1))
        dec_err.append(abs(log_decrement(t, x).zeta / 0.0178 - 1))
    assert np.mean(fit_err) < np.mean(dec_err)


def test_two_regimes_need_the_decrement_boundaries():
    rng = np.random.default_rng(4)
    t, x, _ = free_response(rng, zeta_moving=0.06, zeta_stopped=0.0178, t_stop_s=1.6)
    whole = fit_damped_sinusoid(t, x, t_start_s=0.0)
    assert abs(whole.zeta / 0.0178 - 1) > 0.3 and abs(whole.zeta / 0.06 - 1) > 0.2
    dec = log_decrement(t, x)
    fits = fit_regimes(t, x, dec)
    assert all(f is not None for f in fits)
    assert_allclose([f.damped_freq_hz for f in fits], 2.5, rtol=0.01)
    assert_allclose(fits[0].zeta, 0.06, rtol=0.10)
    assert_allclose(fits[1].zeta, 0.0178, rtol=0.10)
