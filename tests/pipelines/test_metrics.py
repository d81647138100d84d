"""move_metrics on a constructed move whose metrics are known by construction.

The signal (1 kHz): reference ramps 0 → 1 m over [0.9, 1.9] s; the base ramps
over [1.0, 2.0] s (10 % at 1.1 s, 90 % at 1.9 s: rise time 0.8 s), then sits at
+5 cm on [2.0, 2.3) s, -3 cm on [2.3, 2.6) s and +1 cm after (last exit from the
±2 cm band at 2.6 s: settling 1.7 s from the move start at 0.9 s; overshoot 5 cm);
following error 0.1 m during the ramps. Tip: base plus a 12 cm spike at 2.5 s
(where the base is at 0.97 m: residual vibration 9 cm).
Accelerometer: the acceleration of a 3 cm, 2.5 Hz sinusoid after arrival,
converted with K_a = 9.81 m/s²/V (the residual the accelerometer should see).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from common.errors import ValidationError
from pipelines.metrics import accel_calibration_from_meta, move_metrics


def _constructed(direction: float = 1.0) -> pd.DataFrame:
    t = np.round(np.arange(0, 5, 0.001), 9)
    ref = np.clip(t - 0.9, 0, 1)
    base = np.clip(t - 1.0, 0, 1)
    base = np.where((t >= 2.0) & (t < 2.3), 1.05, base)
    base = np.where((t >= 2.3) & (t < 2.6), 0.97, base)
    base = np.where(t >= 2.6, 1.01, base)
    tip = base + np.where(np.abs(t - 2.5) < 1e-6, 0.12, 0.0)
    wd = 2 * np.pi * 2.5
    x = np.where(t >= 1.9, 0.03 * np.sin(wd * (t - 1.9)), 0.0)
    accel_v = -(wd**2) * x / 9.81
    return pd.DataFrame(
        {
            "t_s": t,
            "ref_raw_m": direction * ref,
            "ref_m": direction * ref,
            "base_m": direction * base,
            "tip_m": direction * tip,
            "accel_v": direction * accel_v,
        }
    )


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_known_metrics(direction):
    m = move_metrics(_constructed(direction), {})
    assert_allclose(m["step_m"], direction)
    assert_allclose(m["move_start_s"], 0.9, atol=1e-9)
    assert_allclose(m["ref_arrival_s"], 1.0, atol=1.5e-3)
    assert_allclose(m["rise_time_s"], 0.8, atol=1e-6)
    assert_allclose(m["settling_time_s"], 1.7, atol=1.5e-3)
    assert_allclose(m["tip_settling_time_s"], 1.7, atol=1.5e-3)
    assert_allclose(m["overshoot_m"], 0.05, atol=1e-12)
    assert_allclose(m["overshoot_pct"], 5.0, atol=1e-9)
    assert_allclose(m["peak_following_error_m"], 0.1, atol=1e-9)
    assert_allclose(m["residual_vibration_m"], 0.09, atol=1e-9)
    assert_allclose(m["residual_vibration_accel_m"], 0.03, rtol=0.05)
    assert_allclose(m["accel_damped_freq_hz"], 2.5, rtol=0.01)


def test_without_ground_truth_or_accelerometer():
    df = _constructed()
    df["tip_m"] = np.nan  # hardware: no ground truth
    m = move_metrics(df.drop(columns=["accel_v"]))
    assert m["residual_vibration_m"] is None and m["residual_vibration_accel_m"] is None
    assert_allclose(m["rise_time_s"], 0.8, atol=1e-6)


def test_calibration_from_plant_yaml():
    # the simulator's accelerometer constant travels in the run's plant file
    plant = "kind: plant\nsim:\n  accelerometer: {calibration_m_s2_per_v: 4.9}\n"
    assert accel_calibration_from_meta({"plant": plant}) == 4.9
    assert accel_calibration_from_meta({"accel_k_a_m_s2_per_v": "2.0", "plant": plant}) == 2.0
    assert accel_calibration_from_meta({}) == 9.81


def test_no_net_move_gives_empty_metrics():
    # a chirp or a hold: the host still calls move_metrics after it
    df = _constructed()
    df["ref_raw_m"] = 0.0
    df["ref_m"] = 0.0
    m = move_metrics(df)
    assert m["step_m"] == 0.0 and m["rise_time_s"] is None and "note" in m
    assert_allclose(m["peak_following_error_m"], 1.05)


def test_record_ending_before_arrival():
    df = _constructed().iloc[:1500]  # the reference arrives at 1.9 s
    m = move_metrics(df)
    assert m["residual_vibration_m"] is None and m["ref_arrival_s"] is None
    assert "note" in m


def test_missing_columns_refused():
    with pytest.raises(ValidationError, match="base_m"):
        move_metrics(_constructed().drop(columns=["base_m"]))
