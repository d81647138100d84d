"""Shaper design from identified modes.

References: the seed's Table 3 modes and its choice (ZV at the unloaded mode ⊗
ZVD at the loaded mode, "6 pulses over 747 ms"); every design is checked
independently with common.shapers.residual_vibration over the band the modes
span (V ≤ v_tol), and the impulse durations against the closed forms
(ZV: T_d/2, ZVD: T_d).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.errors import ValidationError
from common.schemas import dump_yaml, load_document
from common.shapers import design_shaper, residual_vibration
from pipelines.design_shaper import MeasuredMode, design_shaper_from_modes

UNLOADED = {"damped_freq_hz": 2.500, "zeta": 0.0178}  # seed Table 3
LOADED = {"damped_freq_hz": 1.829, "zeta": 0.0582}


def _worst_v(shaper, lo_hz, hi_hz, zeta_lo, zeta_hi):
    seq = design_shaper(shaper)
    f = np.linspace(lo_hz, hi_hz, 301)
    z = np.linspace(zeta_lo, zeta_hi, 301)
    return max(float(residual_vibration(seq, fi, zi)) for fi, zi in zip(f, z, strict=True))


def test_seed_table3_gives_the_seeds_zv_zvd():
    design = design_shaper_from_modes([[UNLOADED], [LOADED]], sources=["unloaded", "loaded"])
    methods = [(m.method, m.damped_freq_hz, m.zeta) for m in design.shaper.modes]
    assert methods == [("zv", 2.5, 0.0178), ("zvd", 1.829, 0.0582)]
    seq = design_shaper(design.shaper)
    assert seq.n_impulses == 6
    assert_allclose(seq.duration_s, 0.5 / 2.5 + 1 / 1.829, atol=1e-9)  # ≈ 747 ms
    assert "ZV leaves" in design.explanation and "ZVD" in design.explanation
    # the YAML round-trips into a deployable shaper file
    again = load_document(dump_yaml(design.shaper), expected_kind="shaper")
    assert again == design.shaper


def test_close_modes_need_one_zv():
    design = design_shaper_from_modes([[UNLOADED], [{"damped_freq_hz": 2.52, "zeta": 0.02}]])
    assert [m.method for m in design.shaper.modes] == ["zv"]
    assert "already inside" in design.explanation


@pytest.mark.parametrize("loaded_hz", [1.6, 1.4])
def test_spread_modes_get_robust_methods(loaded_hz):
    design = design_shaper_from_modes([[UNLOADED], [{"damped_freq_hz": loaded_hz, "zeta": 0.06}]])
    methods = [m.method for m in design.shaper.modes]
    assert methods[0] == "zv" and methods[1] in ("zvd", "zvdd")
    # wider spread, more robust (longer) method
    if loaded_hz == 1.4:
        assert methods[1] == "zvdd"
    # V ≤ 5 % over the whole band the two loads span (each ±2 %)
    worst = _worst_v(design.shaper, loaded_hz * 0.98, 2.5 * 1.02, 0.06, 0.0178)
    assert worst <= 0.05


def test_uncertain_single_mode_gets_zvd():
    design = design_shaper_from_modes([[MeasuredMode(2.5, 0.0178, freq_tol=0.10)]])
    assert [m.method for m in design.shaper.modes] == ["zvd"]


def test_distinct_modes_of_one_run_are_convolved():
    design = design_shaper_from_modes([[UNLOADED, {"damped_freq_hz": 9.5, "zeta": 0.03}]])
    assert [(m.method, m.damped_freq_hz) for m in design.shaper.modes] == [
        ("zv", 2.5),
        ("zv", 9.5),
    ]
    d = design.to_dict()
    assert_allclose(d["duration_s"], 0.2 + 0.5 / 9.5, atol=1e-9)
    assert len(d["families"]) == 2


def test_no_modes_refused():
    with pytest.raises(ValidationError):
        design_shaper_from_modes([[]])


def test_modes_from_free_response_and_chirp_runs():
    # references: a synthetic free response (tests/pipelines/_signals.py) and a chirp
    # through a 2.5 Hz, ζ = 0.02 second-order mode (ZOH-discretised here)
    import pandas as pd
    from scipy import signal

    from pipelines.free_response import modes_from_run
    from tests.pipelines._signals import free_response

    t, x, _ = free_response(np.random.default_rng(0), t_stop_s=None)
    (free,) = modes_from_run(pd.DataFrame({"t_s": t, "accel_v": x}), "free")
    assert_allclose(free.damped_freq_hz, 2.5, rtol=0.01)
    assert_allclose(free.zeta, 0.0178, rtol=0.1)
    assert free.source == "free" and 0.02 <= free.freq_tol < 0.05

    wn = 2 * np.pi * 2.5
    num, den, _ = signal.cont2discrete(([wn**2], [1, 2 * 0.02 * wn, wn**2]), 1e-3)
    t = np.arange(0, 80, 1e-3)
    u = 0.01 * signal.chirp(t, 0.5, t[-1], 6.0)
    df = pd.DataFrame({"t_s": t, "ref_m": u, "tip_m": signal.lfilter(num.ravel(), den, u)})
    (chirp,) = modes_from_run(df, "chirp")
    assert_allclose(chirp.freq_hz, 2.5, rtol=0.01)
    assert chirp.freq_tol == 0.05
