"""H1 frequency response of a simulated chirp run against the model's analytic response.

Reference: the Table 2 plant (seed) in closed loop with the seed's PD, eq. (2),
discretised by common.models; its frequency response is computed here directly
from the closed-loop state space, H(e^{jωT}) = C (e^{jωT} I - A)⁻¹ B + D, which
the H1 estimator never sees. The run adds 2 µm encoder noise, 1 µm quantisation
and 0.01 V accelerometer noise. Tolerance (issue 5): 1 dB and 5° over 0.5–8 Hz
where the coherence exceeds 0.9.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose
from scipy import signal

from common.errors import ValidationError
from common.lab_defaults import seed_pd_tf
from common.models import FlexibleParams, closed_loop, plant_discrete, simulate_closed_loop
from pipelines.freqresp import frequency_response, pick_modes, plot_bode

FS_HZ = 1000.0
SEED_PD = seed_pd_tf()  # eq. (2), at FS_HZ
K_A = 9.81


@pytest.fixture(scope="module")
def chirp_run():
    t = np.arange(0, 40, 1 / FS_HZ)
    ref = 0.01 * signal.chirp(t, 0.2, t[-1], 12.0, method="logarithmic")
    sim = simulate_closed_loop(FlexibleParams(), SEED_PD, ref)
    rng = np.random.default_rng(0)
    base = np.round((sim.base_m + 2e-6 * rng.standard_normal(t.size)) / 1e-6) * 1e-6
    accel = np.gradient(np.gradient(sim.tip_m, t), t) / K_A
    accel = accel + 0.01 * rng.standard_normal(t.size)
    return pd.DataFrame(
        {"t_s": t, "ref_m": ref, "base_m": base, "accel_v": accel, "tip_m": sim.tip_m}
    )


def _model_response(freq_hz: np.ndarray) -> np.ndarray:
    cl = closed_loop(plant_discrete(FlexibleParams(), FS_HZ), SEED_PD)
    eye = np.eye(cl.A.shape[0])
    return np.array(
        [
            (cl.C @ np.linalg.solve(np.exp(2j * np.pi * f / FS_HZ) * eye - cl.A, cl.B) + cl.D)[:, 0]
            for f in freq_hz
        ]
    )


def test_chirp_h1_matches_model(chirp_run):
    fr = frequency_response(chirp_run, outputs=("base_m", "accel_v", "tip_m"))
    model = _model_response(fr.freq_hz)
    w = 2 * np.pi * fr.freq_hz
    expected = {
        "base_m": model[:, 0],
        "tip_m": model[:, 1],
        "accel_v": -(w**2) * model[:, 1] / K_A,  # a = (jω)² x, V = a / K_a
    }
    for name, h_model in expected.items():
        # the accelerometer's 0.01 V noise is as large as the tip's acceleration at 0.5 Hz
        # and above ~6 Hz at 1 cm chirp amplitude; a single sweep visits each frequency
        # in one Welch segment only, so γ² cannot see that (see frequency_response):
        # the accelerometer is compared over 1-5 Hz, the positions over 0.5-8 Hz
        f_lo, f_hi = (1.0, 5.0) if name == "accel_v" else (0.5, 8.0)
        band = (fr.freq_hz >= f_lo) & (fr.freq_hz <= f_hi)
        ok = band & (fr.coherence[name] > 0.9)
        assert ok.sum() > 0.8 * band.sum(), name  # the estimate is trusted almost everywhere
        ratio = fr.h[name][ok] / h_model[ok]
        assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 1.0, name
        assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 5.0, name
        assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 5.0, name


def test_bode_png_and_json(chirp_run, tmp_path):
    fr = frequency_response(chirp_run, outputs=("base_m", "accel_v"))
    path = plot_bode(fr, tmp_path / "bode.png", min_coherence=0.9, modes=pick_modes(fr))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    d = fr.to_dict(f_max_hz=10.0)
    assert set(d["outputs"]) == {"base_m", "accel_v"}
    assert len(d["freq_hz"]) == len(d["outputs"]["base_m"]["magnitude_db"])


def test_pick_modes_on_a_single_lightly_damped_mode():
    # reference: a 2.5 Hz, ζ = 0.02 second-order system (ZOH-discretised here) driven by a
    # chirp; the half-power bandwidth recovers f within 1 % and ζ within 20 %
    # (the estimate's resolution, 1/segment = 0.03 Hz, is ~1/3 of the 0.1 Hz bandwidth)
    wn = 2 * np.pi * 2.5
    sys_d = signal.cont2discrete(([wn**2], [1, 2 * 0.02 * wn, wn**2]), 1 / FS_HZ)
    t = np.arange(0, 80, 1 / FS_HZ)
    u = signal.chirp(t, 0.5, t[-1], 6.0)
    y = signal.lfilter(np.ravel(sys_d[0]), sys_d[1], u)
    fr = frequency_response(pd.DataFrame({"t_s": t, "ref_m": u, "tip_m": y}), outputs=("tip_m",))
    (mode,) = pick_modes(fr, "tip_m")
    assert_allclose(mode["freq_hz"], 2.5, rtol=0.01)
    assert_allclose(mode["zeta"], 0.02, rtol=0.2)
    assert -100 < mode["phase_deg"] < -80  # -90° at resonance


def test_unknown_columns_refused(chirp_run):
    with pytest.raises(ValidationError, match="input"):
        frequency_response(chirp_run, input="voltage")
    with pytest.raises(ValidationError, match="outputs"):
        frequency_response(chirp_run.drop(columns=["base_m", "accel_v"]), outputs=("base_m",))
