"""``lsctl model modes`` (host/cli/model_cmd.py).

References: the seed's Table 2 plant with eq. (2) at 1 kHz; the reference modes are
computed in the test through python-control (c2d, feedback, poles, ln(z)/T).
"""

from __future__ import annotations

import json
from pathlib import Path

import control
import numpy as np
import pytest
from typer.testing import CliRunner

from host.cli.main import app

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PLANT = str(EXAMPLES / "table2.yaml")
SEED_PD = str(EXAMPLES / "seed-pd.yaml")
runner = CliRunner()


def _reference_modes(closed: bool) -> list[tuple[float, float, float]]:
    mb, mt, bb, bt, kt, km = 12.8, 1.5, 45, 3.2, 333, 13
    A = [
        [0, 1, 0, 0],
        [-kt / mb, -(bt + bb) / mb, kt / mb, bt / mb],
        [0, 0, 0, 1],
        [kt / mt, bt / mt, -kt / mt, -bt / mt],
    ]
    g = control.ss(A, [[0], [km / mb], [0], [0]], [[1, 0, 0, 0], [0, 0, 1, 0]], [[0], [0]])
    if closed:
        gz = control.c2d(g, 0.001)
        cl = control.feedback(
            control.series(control.tf([2750, -2612.5], [1, 0], 0.001), gz),
            np.array([[1.0, 0.0]]),
        )
        s = np.log(control.poles(cl).astype(complex)) / 0.001
    else:
        s = control.poles(g).astype(complex)
    return sorted(
        (abs(x) / (2 * np.pi), x.imag / (2 * np.pi), -x.real / abs(x)) for x in s if x.imag > 1e-6
    )


@pytest.mark.parametrize("closed", [True, False], ids=["closed-loop", "open-loop"])
def test_modes_json_shape_and_values(closed):
    args = ["model", "modes", "--plant", PLANT, "--json"]
    if closed:
        args += ["--controller", SEED_PD, "--sample-rate", "1000"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert list(data) == ["modes"]
    ref = _reference_modes(closed)
    assert len(data["modes"]) == len(ref) == (2 if closed else 1)
    for mode, (fn, fd, zeta) in zip(data["modes"], ref, strict=True):
        assert list(mode) == ["freq_hz", "damped_freq_hz", "zeta"]
        assert mode["freq_hz"] == pytest.approx(fn, rel=1e-9)
        assert mode["damped_freq_hz"] == pytest.approx(fd, rel=1e-9)
        assert mode["zeta"] == pytest.approx(zeta, rel=1e-8)
    freqs = [m["freq_hz"] for m in data["modes"]]
    assert freqs == sorted(freqs)


def test_modes_table():
    result = runner.invoke(app, ["model", "modes", "--plant", PLANT, "--controller", SEED_PD])
    assert result.exit_code == 0, result.output
    assert "closed loop (order 5)" in result.stdout
    assert "1.718932" in result.stdout and "2.598066" in result.stdout  # python-control values


def test_modes_with_another_tip_mass_lowers_the_frequency():
    # heavier tip, lower mode (the seed's loaded case: 2.50 -> 1.83 Hz measured)
    base = runner.invoke(app, ["model", "modes", "--plant", PLANT, "--json"])
    loaded = runner.invoke(app, ["model", "modes", "--plant", PLANT, "--tip-mass", "2.3", "--json"])
    f0 = json.loads(base.stdout)["modes"][0]["freq_hz"]
    f1 = json.loads(loaded.stdout)["modes"][0]["freq_hz"]
    assert f1 < f0


def test_sample_rate_mismatch_is_a_usage_error(tmp_path):
    result = runner.invoke(
        app,
        ["model", "modes", "--plant", PLANT, "--controller", SEED_PD, "--sample-rate", "500"],
    )
    assert result.exit_code == 2
    assert "sample_rate_hz 1000" in result.stderr
    wrong_kind = runner.invoke(app, ["model", "modes", "--plant", SEED_PD])
    assert wrong_kind.exit_code == 2
    assert "expected kind 'plant'" in wrong_kind.stderr
