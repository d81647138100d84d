"""System identification (pipelines.sysid.linear) on data simulated independently.

Reference data come from python-control (``c2d`` + ``feedback`` +
``forced_response``, i.e. the appendix's ``lsim(feedback(Cz*Gz,1,1,1), yd, t)``),
not from the code under test. Parameter values: the seed's Table 2 (flexible
model) and Table 1 (mass–damper); controller: the seed's eq. (2),
C(z) = 2750 (z − 0.95)/z at 1 kHz; move: 0 → 1 m ramp in 1 s, Tf = 3.5 s as
in the appendix; encoder: 5 µm rms noise, then 1 µm quantisation (the seed's
encoder resolution).
"""

from __future__ import annotations

import json

import control as ct
import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.errors import ValidationError
from common.lab_defaults import SEED_PD_DEN, SEED_PD_NUM, TABLE2_PARAMS
from common.schemas import load_document
from pipelines.sysid.linear import (
    APPENDIX_BOUNDS,
    appendix_x0_clipped,
    identify_flexible,
    identify_mass_damper,
)
from pipelines.sysid.sim import modal_lsim
from tests._eq3 import eq3

TABLE2 = dict(TABLE2_PARAMS)  # the seed lab report, Table 2
TABLE1 = {"m": 13.0, "b": 61.0, "k_m": 31.0}
TS = 1e-3


def _control_plant(p):
    return ct.ss(*eq3(p))


def _control_closed_loop(p):
    Gz = ct.c2d(_control_plant(p), TS)
    Cz = ct.ss(ct.tf(list(SEED_PD_NUM), list(SEED_PD_DEN), TS))
    return ct.feedback(Gz * Cz, np.array([[1.0, 0.0]]))


def _encoder(y, seed):
    rng = np.random.default_rng(seed)
    return np.round((y + rng.normal(0.0, 5e-6, y.size)) / 1e-6) * 1e-6


@pytest.fixture(scope="module")
def ramp_run():
    t = np.arange(3501) * TS
    ref = np.clip(t, 0.0, 1.0)
    y = ct.forced_response(_control_closed_loop(TABLE2), t, ref).outputs[0]
    return t, ref, _encoder(y, seed=1)


def _control_modes(p):
    """Closed-loop modes from python-control's poles, s = ln(z)/T (the appendix's d2c)."""
    s = np.log(_control_closed_loop(p).poles().astype(complex)) / TS
    osc = sorted((abs(x) / (2 * np.pi), -x.real / abs(x)) for x in s if x.imag > 1e-6)
    return osc


def test_modal_lsim_matches_python_control():
    # exactness of the fast simulator against python-control's state recursion
    sys = _control_closed_loop(TABLE2)
    t = np.arange(3501) * TS
    ref = np.clip(t, 0.0, 1.0)
    ref_out = ct.forced_response(sys, t, ref).outputs
    ours = modal_lsim(sys.A, sys.B, sys.C, sys.D, ref)
    assert_allclose(ours, ref_out, atol=1e-11)


def test_flexible_with_tip_mass_fixed_recovers_table2(ramp_run):
    t, ref, y = ramp_run
    res = identify_flexible(t, ref, y, fix={"m_t": 1.5})
    assert res.scale_source == "fixed m_t"
    for k, v in TABLE2.items():
        assert res.params[k] == pytest.approx(v, rel=0.05), k
    # closed-loop modes within 2 % of python-control's for the true model
    want = _control_modes(TABLE2)
    got = [(m["freq_hz"], m["zeta"]) for m in res.modes]
    assert len(got) == len(want) == 2
    for (f, z), (fw, zw) in zip(got, want, strict=True):
        assert f == pytest.approx(fw, rel=0.02)
        assert z == pytest.approx(zw, rel=0.02)
    # residual ≈ the 5 µm noise + quantisation (√(5² + 1/12) µm)
    assert res.fit["rmse_m"] == pytest.approx(np.sqrt(5e-6**2 + 1e-12 / 12), rel=0.1)
    assert res.fit["r2"] > 0.9999
    # Table 2's b_b = 45 is the appendix's UB: reported, naming the bound
    assert res.fit["at_bounds"] == ["b_b at its upper bound 45"]
    assert res.fit["bounds_hit"] == {"b_b": "upper"}
    assert any("b_b at its upper bound 45" in n for n in res.notes)


@pytest.mark.slow
def test_default_bounds_are_wide_and_the_box_is_a_preset(ramp_run):
    """The appendix's box is a preset; the default bounds (physical, on the tip mass's
    scale) leave Table 2 inside, so nothing ends at a bound."""
    t, ref, y = ramp_run
    res = identify_flexible(t, ref, y, fix={"m_t": 1.5}, bounds_preset="default")
    assert res.fit["at_bounds"] == []
    assert res.fit["sources"]["m_t"] == "fixed" and res.fit["sources"]["k_t"] == "ramps"
    for k, v in TABLE2.items():
        assert res.params[k] == pytest.approx(v, rel=0.05), k
    lo, hi = res.fit["bounds"]["k_t"]  # 0.3-30 Hz with the base held, at m_t 1.5 kg
    assert lo == pytest.approx(1.5 * (2 * np.pi * 0.3) ** 2)
    assert hi == pytest.approx(1.5 * (2 * np.pi * 30.0) ** 2)


def test_bounds_errors_name_the_parameter(ramp_run):
    t, ref, y = ramp_run
    with pytest.raises(ValidationError, match=r"bounds\.k_t = \[400, 300\] is empty") as err:
        identify_flexible(t, ref, y, bounds={"k_t": (400.0, 300.0)})
    assert err.value.field == "bounds.k_t"
    with pytest.raises(ValidationError, match="unknown bounds parameter 'kt'"):
        identify_flexible(t, ref, y, bounds={"kt": (1.0, 2.0)})
    with pytest.raises(ValidationError, match="bounds preset 'wide'"):
        identify_flexible(t, ref, y, bounds_preset="wide")


def test_confidence_intervals_cover_the_truth_about_95_percent(ramp_run):
    # Monte Carlo over 20 noise draws: the Jacobian intervals should cover the true
    # Table 2 values ~95 % of the time (b_b's bound widened so no bound is active)
    t, ref, _ = ramp_run
    y = ct.forced_response(_control_closed_loop(TABLE2), t, ref).outputs[0]
    hits, widths = [], []
    for seed in range(10, 30):
        res = identify_flexible(
            t, ref, _encoder(y, seed), fix={"m_t": 1.5}, bounds={"b_b": (0.0, 100.0)}
        )
        for k in ("m_b", "b_b", "b_t", "k_t", "k_m"):
            lo, hi = res.confidence_95[k]
            hits.append(lo <= TABLE2[k] <= hi)
            widths.append((hi - lo) / TABLE2[k])
        # without a fix: intervals on the ratios, along the ratios only
        res = identify_flexible(t, ref, _encoder(y, seed), bounds={"b_b": (0.0, 100.0)})
        for k in ("m_b", "m_t", "b_b", "b_t", "k_t"):
            lo, hi = res.confidence_95[f"{k}/k_m"]
            truth = TABLE2[k] / TABLE2["k_m"]
            hits.append(lo <= truth <= hi)
            widths.append((hi - lo) / truth)
    assert 0.85 <= np.mean(hits) <= 1.0
    assert max(widths) < 0.01  # and they are informative (< 1 % wide)


def test_flexible_without_fix_reports_identified_ratios(ramp_run):
    t, ref, y = ramp_run
    res = identify_flexible(t, ref, y)
    assert res.fixed == {}
    assert set(res.identifiable) == {"m_b/k_m", "m_t/k_m", "b_b/k_m", "b_t/k_m", "k_t/k_m"}
    for k in ("m_b", "m_t", "b_b", "b_t", "k_t"):
        assert res.identifiable[f"{k}/k_m"] == pytest.approx(TABLE2[k] / TABLE2["k_m"], rel=0.05)
    assert any("ratios" in n and "m_b/k_m" in n for n in res.notes)
    # the physical values are only a point picked from the bounds (m_t in [1.48, 1.49])
    assert res.scale_source == "bounds"
    assert APPENDIX_BOUNDS["m_t"][0] <= res.params["m_t"] <= APPENDIX_BOUNDS["m_t"][1]
    # no confidence interval on unidentified physical parameters
    assert "m_b" not in res.confidence_95
    # the modes are scale-free: same as the true model's
    want = _control_modes(TABLE2)
    for m, (fw, _zw) in zip(res.modes, want, strict=True):
        assert m["freq_hz"] == pytest.approx(fw, rel=0.02)


def test_frequency_constraint_is_met(ramp_run):
    # the appendix's nonlcon: ceq = fd − 2.5 on eig(d2c(Gz)), the plant's oscillatory pole
    t, ref, y = ramp_run
    res = identify_flexible(t, ref, y, fix={"m_t": 1.5}, freq_constraint_hz=2.5)
    poles = _control_plant(res.params).poles()
    fd_hz = max(p.imag for p in poles) / (2 * np.pi)
    assert fd_hz == pytest.approx(2.5, abs=1e-4)
    assert abs(res.fit["constraint_residual_hz"]) < 1e-4
    # Table 2's own plant mode is 2.491 Hz (python-control), so the constraint costs fit
    free = identify_flexible(t, ref, y, fix={"m_t": 1.5})
    assert res.fit["cost"] > free.fit["cost"]


def test_skipped_ticks_are_filled(ramp_run):
    # the target skips a late tick (docs/target.md#timing): two samples missing from the record
    t, ref, y = ramp_run
    keep = np.ones(t.size, dtype=bool)
    keep[[700, 1500]] = False
    res = identify_flexible(t[keep], ref[keep], y[keep], fix={"m_t": 1.5})
    assert any("2 skipped tick(s)" in n for n in res.notes)
    assert res.fit["n_samples"] == t.size
    for k, v in TABLE2.items():
        assert res.params[k] == pytest.approx(v, rel=0.05), k


def test_appendix_x0_is_clipped_into_its_bounds():
    x0 = appendix_x0_clipped()
    assert x0["k_t"] == 390.0  # appendix X0 3400 > UB 390
    assert x0["m_t"] == 1.49 and x0["b_b"] == 45.0
    assert x0["m_b"] == 8.0


@pytest.fixture(scope="module")
def step_run():
    # seed's "Preliminary System ID": constant voltage, open loop, Table 1 model
    t = np.arange(2001) * TS
    u = np.full(t.size, 0.5)
    G = ct.c2d(ct.tf([TABLE1["k_m"]], [TABLE1["m"], TABLE1["b"], 0.0]), TS)
    y = ct.forced_response(G, t, u).outputs
    return t, u, _encoder(y, seed=2)


def test_mass_damper_with_mass_fixed_recovers_table1(step_run):
    t, u, y = step_run
    res = identify_mass_damper(t, u, y, fix={"m": 13.0})
    for k, v in TABLE1.items():
        assert res.params[k] == pytest.approx(v, rel=0.02), k


def test_mass_damper_without_fix_gives_ratios(step_run):
    t, u, y = step_run
    res = identify_mass_damper(t, u, y)
    assert res.identifiable["m/k_m"] == pytest.approx(13.0 / 31.0, rel=0.02)
    assert res.identifiable["b/k_m"] == pytest.approx(61.0 / 31.0, rel=0.02)
    assert any("m/k_m, b/k_m" in n for n in res.notes)


def test_bad_inputs_name_the_field(ramp_run):
    t, ref, y = ramp_run
    with pytest.raises(ValidationError, match="unknown fix"):
        identify_flexible(t, ref, y, fix={"mass": 1.0})
    t_bad = t.copy()
    t_bad[100:] += 0.0005  # half a period: not a skipped tick
    with pytest.raises(ValidationError, match="uniformly"):
        identify_flexible(t_bad, ref, y)
    with pytest.raises(ValidationError, match="base_m"):
        identify_flexible(t, ref, y[:-1])


def test_cli_json_and_plant_file(ramp_run, tmp_path):
    import pandas as pd
    from typer.testing import CliRunner

    from host.cli.main import app

    t, ref, y = ramp_run
    csv = tmp_path / "ramp.csv"
    pd.DataFrame({"t_s": t, "ref_m": ref, "base_m": y}).to_csv(csv, index=False)
    plant = tmp_path / "plant.yaml"
    out = CliRunner().invoke(
        app,
        ["analyze", "sysid", str(csv), "--model", "flexible", "--fix", "m_t=1.5",
         "--json", "--out", str(plant)],
    )  # fmt: skip
    assert out.exit_code == 0, out.output
    data = json.loads(out.stdout)
    assert set(data) >= {"model", "params", "fit", "identifiable", "confidence_95", "modes"}
    assert data["controller_source"].startswith("seed PD")
    assert data["params"]["k_t"] == pytest.approx(333.0, rel=0.05)
    doc = load_document(plant.read_text(), expected_kind="plant")
    assert doc.params["m_t"] == 1.5
    assert doc.params["k_m"] == pytest.approx(13.0, rel=0.05)
    bad = CliRunner().invoke(app, ["analyze", "sysid", str(csv), "--model", "rigid"])
    assert bad.exit_code == 2


def test_identify_run_reads_an_mcap_run_and_its_controller(tmp_path):
    """A real MCAP run (target Recorder) of Table 2 with m_t = 1.481 kg (the appendix's
    weighed tip) and the seed's PD recorded in its metadata."""
    from pipelines.sysid.runs import identify_run
    from tests.pipelines.test_scheduler import record

    path = record(tmp_path, "stage1-20261213T000000-ramp", tip_mass_kg=1.481, seed=1)
    res, info = identify_run(path, "flexible", fix={"m_t": 1.481}, t_max_s=3.5)
    assert info["controller_source"] == "run metadata"
    assert info["n_samples"] == 3501
    want = dict(TABLE2, m_t=1.481)
    for k, v in want.items():
        assert res.params[k] == pytest.approx(v, rel=0.05), k
