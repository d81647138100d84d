"""``lsctl shaper design`` / ``lsctl shaper show`` through the real Typer app.

References: docs/cli.md#shapers (``--json`` is exactly ``{"impulses": [{"time_s",
"amplitude"}...], "duration_s"}``, times from 0) and host/cli/common_opts.py (bad
input exits 2 with the field named on stderr); impulse values from the seed's
appendix formulas (ZVD: [1, 2K, K²]/(1+K)² at 0, Td/2, Td).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from host.cli.main import app

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "pickplace.yaml"


@pytest.fixture
def runner():
    try:
        return CliRunner(mix_stderr=False)
    except TypeError:  # click >= 8.2 keeps stderr apart already
        return CliRunner()


def test_design_json_is_exactly_the_contract(runner):
    res = runner.invoke(
        app,
        [
            "shaper",
            "design",
            "--method",
            "zvd",
            "--damped-freq",
            "1.829",
            "--zeta",
            "0.0582",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert set(data) == {"impulses", "duration_s"}
    assert all(set(i) == {"time_s", "amplitude"} for i in data["impulses"])
    K = math.exp(-0.0582 * math.pi / math.sqrt(1 - 0.0582**2))
    expected = [
        (0.0, 1 / (1 + K) ** 2),
        (0.5 / 1.829, 2 * K / (1 + K) ** 2),
        (1 / 1.829, K * K / (1 + K) ** 2),
    ]
    got = [(i["time_s"], i["amplitude"]) for i in data["impulses"]]
    assert len(got) == 3
    for (t, a), (t_ref, a_ref) in zip(got, expected, strict=True):
        assert t == pytest.approx(t_ref, rel=1e-12, abs=1e-15)
        assert a == pytest.approx(a_ref, rel=1e-12)
    assert data["duration_s"] == pytest.approx(1 / 1.829, rel=1e-12)


def test_design_table_and_out_file(runner, tmp_path):
    out = tmp_path / "ei.yaml"
    res = runner.invoke(
        app,
        [
            "shaper",
            "design",
            "--method",
            "ei",
            "--freq",
            "2",
            "--zeta",
            "0.05",
            "--v-tol",
            "0.05",
            "--out",
            str(out),
            "--name",
            "ei2",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "duration_s" in res.stdout and "insensitivity" in res.stdout
    shown = runner.invoke(app, ["shaper", "show", str(out), "--json"])
    assert shown.exit_code == 0, shown.output
    assert len(json.loads(shown.stdout)["impulses"]) == 3
    assert "kind: shaper" in out.read_text()


def test_si_band(runner):
    res = runner.invoke(
        app,
        ["shaper", "design", "--method", "si", "--band", "1.5", "2.5", "--zeta", "0.02", "--json"],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["impulses"][0]["time_s"] == 0.0
    assert sum(i["amplitude"] for i in data["impulses"]) == pytest.approx(1.0, abs=1e-12)


def test_show_seed_example_and_plot(runner, tmp_path):
    png = tmp_path / "s.png"
    res = runner.invoke(app, ["shaper", "show", str(EXAMPLE), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    assert "6 taps" not in res.stdout  # exact splitting: more taps than impulses
    assert "0.746747" in res.stdout  # 747 ms, the seed's duration
    assert png.stat().st_size > 1000
    data = json.loads(runner.invoke(app, ["shaper", "show", str(EXAMPLE), "--json"]).stdout)
    assert len(data["impulses"]) == 6


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--method", "zv", "--freq", "2", "--zeta", "1.5"], "zeta"),
        (["--method", "ei", "--freq", "2", "--zeta", "0.05", "--v-tol", "0.5"], "v_tol"),
        (["--method", "zvd", "--freq", "2", "--zeta", "0", "--v-tol", "0.05"], "v_tol"),
        (["--method", "zv", "--freq", "2", "--damped-freq", "2", "--zeta", "0"], "freq_hz"),
        (["--method", "zv", "--freq", "-2", "--zeta", "0"], "freq_hz"),
        (["--method", "nope", "--freq", "2", "--zeta", "0"], "method"),
        (["--method", "zv", "--freq", "700", "--zeta", "0"], "Nyquist"),
        (["--method", "zv", "--freq", "2"], "--zeta"),  # required: docs/cli.md#commands
    ],
)
def test_bad_input_exits_2_naming_the_field(runner, args, field):
    res = runner.invoke(app, ["shaper", "design", *args, "--json"])
    assert res.exit_code == 2
    assert field in res.stderr
    assert res.stdout == ""


def test_show_bad_file_exits_2(runner, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "kind: shaper\nname: x\nmodes:\n  - {method: zv, freq_hz: 2, zeta: 0.1, extra: 1}\n"
    )
    res = runner.invoke(app, ["shaper", "show", str(bad)])
    assert res.exit_code == 2
    assert "modes.0.extra" in res.stderr
