"""Vibration report and the seed's Figure 15 experiment on the model.

References:
- Figure 15 / the appendix's "Vibration Sensitivity Routine": Table 2 model with
  the seed's PD (eq. 2), desired position 0 → 1 m in 1 s (``yt(1001:end)-1``),
  the ZV⊗ZVD shaper of examples/pickplace.yaml (Table 3 modes); the seed reports
  "the shaper removed at least 94 % of vibration for all loading conditions",
  tip masses 1.481–2.599 kg (its weighed loads) → ≤ 6 % of the unshaped baseline.
  The unshaped baseline, 10.1 cm in the seed's hardware data, is ~11 cm on the model.
- The report's runs are simulated here on the same linear model (with encoder
  quantisation and accelerometer noise) and recorded as real MCAP files by the
  target's recorder.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from common import lab_defaults as lab
from common.models import FlexibleParams, simulate_closed_loop
from common.schemas import load_document
from pipelines.report import REPORT_FILES, write_report
from pipelines.sensitivity import SEED_PD, shape_reference, tip_mass_sensitivity
from tests._runfiles import closed_loop_samples, record_run, seed_metadata

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PICKPLACE = load_document((EXAMPLES / "pickplace.yaml").read_text(), expected_kind="shaper")
SEED_LOADS_KG = np.array(list(lab.SEED_LOADS_KG.values()))


def _ramp(duration_s: float = 5.0, start_s: float = 0.0) -> np.ndarray:
    t = np.arange(0, duration_s, 1e-3)
    return np.clip(t - start_s, 0.0, 1.0)


def test_figure15_shaper_keeps_vibration_below_6pct():
    params = FlexibleParams(m_t=1.481)  # the appendix's weighed unloaded tip
    masses = np.concatenate([np.linspace(1.48, 2.6, 15), SEED_LOADS_KG])
    sens = tip_mass_sensitivity(params, SEED_PD, _ramp(6.0), PICKPLACE, tip_masses_kg=masses)
    assert 0.08 < sens["baseline_vibration_m"] < 0.13
    assert max(sens["vibration_pct"]) <= 6.0
    # unshaped at the same masses: the shaper is what makes the difference
    unshaped = tip_mass_sensitivity(params, SEED_PD, _ramp(6.0), None, tip_masses_kg=masses)
    assert min(unshaped["vibration_pct"]) > 50.0


def _simulated_run(shaper, seed: int, tip_mass_kg: float = 1.481) -> np.ndarray:
    ref_raw = _ramp(5.0, start_s=0.5)
    ref = shape_reference(ref_raw, shaper, 1000.0)
    sim = simulate_closed_loop(FlexibleParams(m_t=tip_mass_kg), SEED_PD, ref)
    rng = np.random.default_rng(seed)
    return closed_loop_samples(sim, ref_raw, ref, rng=rng, accel_noise_v=0.01, accel_offset_v=0.002)


def _record(
    run_dir: Path, run_id: str, samples: np.ndarray, shaper_yaml: str, tip_mass_kg: float = 1.481
) -> Path:
    meta = seed_metadata(
        run_id, tag="report-test", tip_mass_kg=tip_mass_kg, shaper_yaml=shaper_yaml
    )
    record_run(run_dir, run_id, samples, metadata=meta)
    return run_dir / f"{run_id}.mcap"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs")
    shaped = _record(
        run_dir,
        "stage1-20261213T000000-shaped",
        _simulated_run(PICKPLACE, 1),
        (EXAMPLES / "pickplace.yaml").read_text(),
    )
    unshaped = _record(run_dir, "stage1-20261213T000001-unshaped", _simulated_run(None, 2), "")
    loaded = _record(
        run_dir,
        "stage1-20261213T000002-loaded",
        _simulated_run(PICKPLACE, 3, tip_mass_kg=2.599),
        (EXAMPLES / "pickplace.yaml").read_text(),
        tip_mass_kg=2.599,
    )
    return shaped, unshaped, loaded


def test_report_writes_png_html_json(runs, tmp_path):
    shaped, unshaped, loaded = runs
    summary = write_report(shaped, unshaped, tmp_path / "report", [loaded], n_mass_points=25)
    for name in REPORT_FILES:
        path = tmp_path / "report" / name
        assert path.exists() and path.stat().st_size > 1000, name
    for png in summary["files"]["png"]:
        assert Path(png).read_bytes()[:4] == b"\x89PNG"
    page = (tmp_path / "report" / "report.html").read_text()
    # self-contained: every PNG embedded, no external references
    assert (
        len(re.findall(r'src="data:image/png;base64,', page)) == len(summary["files"]["png"]) == 4
    )
    assert "http" not in page
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    run_m, base_m = data["run"]["metrics"], data["baseline"]["metrics"]
    # the seed's result on the model: ≥ 94 % removed (ground truth and accelerometer)
    assert data["reduction_pct"]["residual_vibration"] >= 94.0
    assert data["reduction_pct"]["residual_vibration_accel"] >= 85.0
    assert 0.08 < base_m["residual_vibration_m"] < 0.13
    # accelerometer estimate of the unshaped vibration within 20 % of ground truth
    assert abs(base_m["residual_vibration_accel_m"] / base_m["residual_vibration_m"] - 1) < 0.2
    # the cost of shaping: slower rise (seed: "an increase in rise time")
    assert run_m["rise_time_s"] > base_m["rise_time_s"]
    assert data["run"]["shaper"] == "pickplace" and data["sensitivity"]["frequency"] is not None
    assert len(data["sensitivity"]["tip_mass"]["tip_mass_kg"]) == 25
    # the seed's loads: the fully loaded tip (2.599 kg) also keeps ≤ 6 % of the baseline
    assert [x["tip_mass_kg"] for x in data["loads"]] == [1.481, 2.599]
    assert all(x["vibration_pct"] <= 6.0 for x in data["loads"])
    assert "Tip loads" in page


def test_report_of_a_csv_run_without_baseline(runs, tmp_path):
    from pipelines.io import load_any

    df = load_any(runs[0]).samples
    csv = tmp_path / "shaped.csv"
    df.to_csv(csv, index=False)
    summary = write_report(csv, None, tmp_path / "out", shaper=PICKPLACE, n_mass_points=5)
    assert summary["baseline"] is None and summary["reduction_pct"]["residual_vibration"] is None
    assert summary["run"]["metrics"]["residual_vibration_m"] < 0.01
    assert isinstance(pd.read_json(tmp_path / "out" / "report.json", typ="series"), pd.Series)


def _frame(ref_raw: np.ndarray, shaper, start_m: float = 0.0, sign: float = 1.0) -> pd.DataFrame:
    """A linear-model move from ``start_m`` by ``sign`` x 1 m (its mirror when sign < 0)."""
    ref = shape_reference(ref_raw, shaper, 1000.0)
    sim = simulate_closed_loop(FlexibleParams(m_t=1.481), SEED_PD, ref)
    return pd.DataFrame(
        {
            "t_s": sim.t_s + 10.0,  # a run's clock does not start at 0
            "ref_raw_m": start_m + sign * ref_raw,
            "ref_m": start_m + sign * ref,
            "base_m": start_m + sign * sim.base_m,
            "tip_m": start_m + sign * sim.tip_m,
        }
    )


def test_aligned_deflection_starts_at_the_arrival_and_follows_the_move():
    from pipelines.metrics import move_metrics
    from pipelines.report import aligned_deflection

    ramp = _ramp(6.0, start_s=0.5)
    up = _frame(ramp, None)
    down = _frame(ramp, None, start_m=1.0, sign=-1.0)  # the same move the other way
    shaped = _frame(ramp, PICKPLACE, start_m=1.0, sign=-1.0)
    series = {}
    for name, df in (("up", up), ("down", down), ("shaped", shaped)):
        m = move_metrics(df)
        a = aligned_deflection(df, m, {})
        # time 0 is the sample where the (shaped) reference arrived, the metric's window
        i0 = int(np.argmin(np.abs(a.t_s)))
        assert a.t_s[i0] == pytest.approx(0.0, abs=1e-9)
        t_arrive = m["move_start_s"] + m["ref_arrival_s"]
        assert df["t_s"].iloc[i0] == pytest.approx(t_arrive, abs=1e-9)
        # and the residual vibration is the largest deflection from there on
        assert np.max(a.deflection_m[i0:]) == pytest.approx(m["residual_vibration_m"], rel=1e-12)
        series[name] = a
    assert series["up"].direction == 1.0 and series["down"].direction == -1.0
    # flipped: the run moving down overlays the one moving up exactly
    np.testing.assert_allclose(series["down"].deflection_m, series["up"].deflection_m, atol=1e-12)
    np.testing.assert_array_equal(series["down"].t_s, series["up"].t_s)
    # the shaped reference arrives later (the 747 ms ZV x ZVD): aligned, it starts earlier
    lag_s = series["up"].t_s[0] - series["shaped"].t_s[0]
    assert lag_s == pytest.approx(0.747, abs=2e-3)
    # both show a deflection past the final position of the same sign after arrival
    after = series["up"].t_s >= 0
    assert np.max(series["up"].deflection_m[after]) > 10 * np.max(
        series["shaped"].deflection_m[series["shaped"].t_s >= 0]
    )


def test_report_says_what_the_overlay_shows(runs, tmp_path):
    shaped, unshaped, _loaded = runs
    summary = write_report(shaped, unshaped, tmp_path / "r", n_mass_points=5)
    assert [d["label"] for d in summary["tip_deflection"]] == ["run", "baseline"]
    assert all(d["source"] == "ground truth" for d in summary["tip_deflection"])
    assert (tmp_path / "r" / "tip_deflection.png").read_bytes()[:4] == b"\x89PNG"


def test_figure_html_is_inline(tmp_path):
    from pipelines.plots import plot_tip_deflection
    from pipelines.report import figure_html

    t = np.linspace(-1, 2, 301)
    png = plot_tip_deflection([("a", t, 1e-3 * np.sin(t), "ground truth")], tmp_path / "x.png")
    tag = figure_html(png, "tip deflection", "m_t 1.481 kg")
    assert tag.startswith('<figure><img alt="tip deflection" src="data:image/png;base64,')
    assert "<figcaption>m_t 1.481 kg</figcaption>" in tag
