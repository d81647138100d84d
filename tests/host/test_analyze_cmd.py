"""``lsctl analyze decrement|freqresp|design-shaper`` and ``lsctl report``: --json shapes.

Shapes from docs/cli.md#json-output: decrement ``{"damped_freq_hz", "zeta",
"log_decrement", "cycles": [...]}`` (plus ``regimes`` and ``fit``); shapers
``{"impulses": [{"time_s", "amplitude"}...], "duration_s"}``. Inputs are CSV files
(docs/cli.md#csv-input) of synthetic free responses with known f_d and ζ (seed
Table 3) and of a chirp through a known second-order mode.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
from numpy.testing import assert_allclose
from scipy import signal
from typer.testing import CliRunner

from host.cli.main import app
from tests.pipelines._signals import free_response

runner = CliRunner()


def _free_csv(path, fd_hz, zeta, seed=0):
    t, x, _ = free_response(
        np.random.default_rng(seed), damped_freq_hz=fd_hz, zeta_stopped=zeta, t_stop_s=None
    )
    pd.DataFrame({"t_s": t, "accel_v": x}).to_csv(path, index=False)
    return path


def _json(args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_decrement_json(tmp_path):
    csv = _free_csv(tmp_path / "free.csv", 2.5, 0.0178)
    out = _json(["analyze", "decrement", csv, "--json", "--cutoff-hz", "20"])
    assert {"damped_freq_hz", "zeta", "log_decrement", "cycles", "regimes", "fit"} <= set(out)
    assert_allclose(out["damped_freq_hz"], 2.5, rtol=0.01)
    assert_allclose(out["zeta"], 0.0178, rtol=0.10)
    assert_allclose(out["fit"]["zeta"], 0.0178, rtol=0.10)
    assert {"t_s", "amplitude", "period_s", "log_decrement", "zeta"} <= set(out["cycles"][0])
    table = runner.invoke(app, ["analyze", "decrement", str(csv)])
    assert table.exit_code == 0 and "regimes" in table.stdout


def test_decrement_bad_column_is_a_usage_error(tmp_path):
    csv = _free_csv(tmp_path / "free.csv", 2.5, 0.0178)
    result = runner.invoke(app, ["analyze", "decrement", str(csv), "--column", "u_v"])
    assert result.exit_code == 2 and "column" in result.output


def test_freqresp_json_and_plot(tmp_path):
    wn = 2 * np.pi * 2.5
    num, den, _ = signal.cont2discrete(([wn**2], [1, 2 * 0.05 * wn, wn**2]), 1e-3)
    t = np.arange(0, 40, 1e-3)
    u = 0.01 * signal.chirp(t, 0.3, t[-1], 8.0)
    csv = tmp_path / "chirp.csv"
    pd.DataFrame({"t_s": t, "ref_m": u, "base_m": signal.lfilter(num.ravel(), den, u)}).to_csv(
        csv, index=False
    )
    png = tmp_path / "bode.png"
    out = _json(["analyze", "freqresp", csv, "--json", "--plot", png])
    assert {"input", "freq_hz", "outputs", "modes"} <= set(out)
    assert set(out["outputs"]) == {"base_m"}
    assert {"magnitude_db", "phase_deg", "coherence"} <= set(out["outputs"]["base_m"])
    (mode,) = out["modes"]
    assert {"freq_hz", "damped_freq_hz", "zeta"} <= set(mode)
    assert_allclose(mode["freq_hz"], 2.5, rtol=0.02)
    assert png.stat().st_size > 10_000


def test_design_shaper_json_and_yaml(tmp_path):
    unloaded = _free_csv(tmp_path / "unloaded.csv", 2.5, 0.0178, seed=1)
    loaded = _free_csv(tmp_path / "loaded.csv", 1.829, 0.0582, seed=2)
    yaml_path = tmp_path / "shaper.yaml"
    out = _json(
        ["analyze", "design-shaper", unloaded, loaded, "--out", yaml_path, "--name", "pp", "--json"]
    )
    assert {"impulses", "duration_s", "shaper", "explanation"} <= set(out)
    assert {"time_s", "amplitude"} == set(out["impulses"][0])
    assert [m["method"] for m in out["shaper"]["modes"]] == ["zv", "zvd"]  # the seed's choice
    assert_allclose(out["duration_s"], 0.2 + 1 / 1.829, rtol=0.01)
    from common.schemas import load_document

    doc = load_document(yaml_path.read_text(), expected_kind="shaper")
    assert doc.name == "pp" and len(doc.modes) == 2


def test_design_shaper_reads_the_chosen_regime(tmp_path):
    # a free response whose decay switches from zeta 0.06 (base moving) to 0.0178
    # (base held) at 1.6 s, as the seed's Figure 8; --regime picks which one
    t, x, base = free_response(np.random.default_rng(3), damped_freq_hz=1.829)
    csv = tmp_path / "loaded.csv"
    pd.DataFrame({"t_s": t, "accel_v": x, "base_m": base}).to_csv(csv, index=False)
    zeta = {}
    for regime in ("first", "primary"):
        out = _json(["analyze", "design-shaper", csv, "--regime", regime, "--json"])
        (mode,) = out["measured_modes"]
        assert_allclose(mode["damped_freq_hz"], 1.829, rtol=0.02)
        zeta[regime] = mode["zeta"]
    assert_allclose(zeta["first"], 0.06, rtol=0.25)
    assert_allclose(zeta["primary"], 0.0178, rtol=0.25)
    bad = runner.invoke(app, ["analyze", "design-shaper", str(csv), "--regime", "last"])
    assert bad.exit_code == 2 and "regime 'last' is not one of first, primary" in bad.output


def test_report_json(tmp_path):
    t = np.arange(0, 5, 1e-3)
    ref = np.clip(t - 0.5, 0, 1)
    from common.models import FlexibleParams, simulate_closed_loop
    from pipelines.sensitivity import SEED_PD

    sim = simulate_closed_loop(FlexibleParams(), SEED_PD, ref)
    csv = tmp_path / "run.csv"
    pd.DataFrame(
        {"t_s": t, "ref_raw_m": ref, "ref_m": ref, "base_m": sim.base_m, "tip_m": sim.tip_m}
    ).to_csv(csv, index=False)
    out = _json(["report", csv, "--out", tmp_path / "rep", "--mass-points", "5", "--json"])
    assert out["run"]["metrics"]["residual_vibration_m"] > 0.05
    assert (tmp_path / "rep" / "report.html").exists()
