"""``lsctl design controller`` and ``lsctl design predict`` (host/cli/design_cmd.py).

References: the seed's Table 1 (mass–damper) and Table 2 (flexible) plants and
its eq. (2), C(z) = 2750 (z − 0.95)/z at 1 kHz; closed-loop poles recomputed in
the test with python-control (``control.feedback``, ``control.poles``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import control
import numpy as np
import pytest
from typer.testing import CliRunner

from host.cli.main import app

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
TABLE1 = str(EXAMPLES / "table1-mass-damper.yaml")
TABLE2 = str(EXAMPLES / "table2.yaml")
# the closed-loop pair of eq. (2) with Table 1 at 1 kHz (control.feedback, see below)
SEED_PAIR = "0.99445299+0.01724463j"
runner = CliRunner()


def _run(*args: str):
    return runner.invoke(app, ["design", *args])


def _closed_poles(num, den, plant_yaml: str) -> np.ndarray:
    """python-control: poles of feedback(C G, 1) on the ZOH plant of ``plant_yaml``."""
    from common.models import params_from_plant, plant_discrete
    from common.schemas import load_document

    p = plant_discrete(params_from_plant(load_document(Path(plant_yaml).read_text())), 1000.0)
    g = control.ss(p.A, p.B, p.C[0:1], p.D[0:1], 0.001)
    c = control.ss(control.tf(num, den, 0.001))
    return np.asarray(control.poles(control.feedback(c * g, 1)), dtype=complex)


def test_seed_pair_gives_back_eq_2_and_a_deployable_file(tmp_path):
    out = tmp_path / "ctrl" / "seed.yaml"
    plots = tmp_path / "plots"
    res = _run(
        "controller", "--plant", TABLE1, "--poles", SEED_PAIR, "--out", str(out),
        "--plots", str(plots), "--json",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    num = summary["controller"]["num"]
    assert num[0] == pytest.approx(2750.0, rel=1e-5)  # eq. (2)
    assert -num[1] / num[0] == pytest.approx(0.95, rel=1e-6)
    assert summary["out"] == str(out)
    assert set(summary["plots"]) == {"root_locus", "bode", "responses"}
    for path in summary["plots"].values():
        data = Path(path).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    # the file is a controller the target accepts with this plant
    from common.models import check_stability
    from common.schemas import load_document

    doc = load_document(out.read_text(), "controller")
    plant = load_document(Path(TABLE1).read_text(), "plant")
    poles = check_stability(doc, plant)
    ref = _closed_poles(list(doc.num), list(doc.den), TABLE1)
    assert max(np.min(np.abs(ref - p)) for p in poles) < 1e-9
    reported = np.array([complex(*p) for p in summary["closed_loop"]["poles_z"]])
    assert max(np.min(np.abs(ref - p)) for p in reported) < 1e-9
    assert summary["move"]["peak_u_v"] < 10.0 and summary["move"]["saturates"] is False


def test_wn_zeta_on_table2_places_the_rigid_body_pair():
    """Table 2, PD for f_n 1.2 Hz ζ 0.6: python-control's closed loop has the pair (1 %)."""
    res = _run("controller", "--plant", TABLE2, "--wn", "1.2", "--zeta", "0.6", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    poles = _closed_poles(s["controller"]["num"], s["controller"]["den"], TABLE2)
    modes = []
    for p in poles[poles.imag > 1e-9]:
        sp = np.log(p) * 1000.0
        modes.append((abs(sp) / (2 * math.pi), -sp.real / abs(sp)))
    f, z = min(modes, key=lambda m: abs(m[0] - 1.2))
    assert f == pytest.approx(1.2, rel=0.01) and z == pytest.approx(0.6, rel=0.01)
    assert len(s["closed_loop"]["modes"]) == 2  # the rigid-body pair and the flexible one
    assert s["closed_loop"]["dominant"]["freq_hz"] == pytest.approx(1.2, rel=1e-6)


def test_table_output_and_s_plane_poles():
    res = _run("controller", "--plant", TABLE1, "--poles", "-10+5j", "--plane", "s")
    assert res.exit_code == 0, res.output
    for words in ("closed-loop poles", "dominant pair", "margins:", "peak"):
        assert words in res.stdout
    # s = −10 ± 5j: f_n = √125/2π = 1.7794 Hz, ζ = 10/√125 = 0.89443
    assert "f_n 1.77941 Hz, zeta 0.89443" in res.stdout


def test_forms_lead_and_pid():
    for form in ("lead", "pid"):
        res = _run("controller", "--plant", TABLE1, "--wn", "2", "--zeta", "0.7",
                   "--form", form, "--json")  # fmt: skip
        assert res.exit_code == 0, res.output
        s = json.loads(res.stdout)
        assert s["form"] == form
        assert s["closed_loop"]["dominant"]["zeta"] == pytest.approx(0.7, rel=1e-6)
        assert len(s["controller"]["den"]) == 3 if form == "pid" else 2


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--wn", "2"], ["freq_hz", "zeta"]),
        (["--wn", "2", "--zeta", "0.5", "--poles", SEED_PAIR], ["exactly one"]),
        (["--wn", "2", "--zeta", "0.5", "--form", "xyz"], ["form"]),
        (["--wn", "2", "--zeta", "1.5"], ["zeta"]),
        (["--poles", "0.2633+0.1438j"], ["unstable"]),
        (["--poles", "abc"], ["poles.0", "complex"]),
        (["--poles", SEED_PAIR, "--poles", "0.5"], ["pd", "pair"]),
    ],
    ids=["wn-alone", "both", "form", "zeta", "unstable", "bad-pole", "too-many"],
)
def test_bad_input_exits_2_naming_the_field(args, words):
    res = _run("controller", "--plant", TABLE1, *args)
    assert res.exit_code == 2, res.output
    for w in words:
        assert w in res.stderr


# --------------------------------------------------------------------------- predict


def _record(tmp_path: Path) -> Path:
    """A run file written by the target's Recorder: Table 2 + eq. (2), simulated here."""
    from common.controllers import pd_z
    from common.models import FlexibleParams
    from common.schemas import PlantFile, dump_yaml
    from common.wire import SAMPLE_DTYPE
    from pipelines.prediction import simulate_run
    from tests._runfiles import record_run

    ref = np.concatenate([np.arange(0, 300) * 1e-3 * 0.5, np.full(700, 0.15)])
    sim = simulate_run(FlexibleParams(), pd_z(2750, 0.95, 1000), ref, encoder_resolution_m=1e-6)
    samples = np.zeros(ref.size, SAMPLE_DTYPE)
    samples["seq"] = np.arange(ref.size)
    samples["t_s"] = np.arange(ref.size) * 1e-3
    samples["ref_raw_m"] = samples["ref_m"] = ref
    for key in ("base_m", "u_v", "tip_m", "base_true_m"):
        samples[key] = sim[key]
    plant = PlantFile(name="table2", params=FlexibleParams().as_dict())
    meta = {
        "run_id": "r1", "stage_id": "s", "move_id": "m", "tag": "", "sample_rate_hz": "1000.0",
        "software_version": "test", "tip_mass_kg": "", "plant": dump_yaml(plant),
        "controller": dump_yaml(pd_z(2750, 0.95, 1000).to_file("seed-pd")), "shaper": "",
        "move": "{}",
    }  # fmt: skip
    record_run(tmp_path, "r1", samples, metadata=meta)
    return tmp_path / "r1.mcap"


def test_predict_json_and_files(tmp_path):
    run = _record(tmp_path / "runs")
    out = tmp_path / "pred"
    res = _run("predict", str(run), "--encoder-resolution", "1e-6", "--out", str(out), "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["sources"] == {"plant": "run metadata", "controller": "run metadata"}
    assert s["errors"]["base_m"]["max"] < 1e-12  # same model and sensor as the recording
    assert Path(s["plot"]).read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "prediction.json").read_text())["errors"] == s["errors"]
    # an ideal sensor in the model: within the 1 µm quantisation of the recording
    res = _run("predict", str(run))
    assert res.exit_code == 0, res.output
    assert "base_m" in res.stdout and "error rms" in res.stdout
    res = _run("predict", str(run), "--json")
    assert json.loads(res.stdout)["errors"]["base_m"]["max"] < 1e-6


def test_predict_with_another_controller_file(tmp_path):
    run = _record(tmp_path / "runs")
    ctrl = tmp_path / "k.yaml"
    ctrl.write_text("kind: controller\nname: k\nnum: [3000, -2850]\nden: [1, 0]\n")
    res = _run("predict", str(run), "--controller", str(ctrl), "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["controller"] == "k" and s["sources"]["controller"] == "given"
    assert s["errors"]["base_m"]["max"] > 1e-4


def test_locus_reproduces_figure_5(tmp_path):
    """Table 1 + eq. (2): the '+' poles of the locus are python-control's closed-loop poles."""
    out = tmp_path / "fig5.png"
    res = runner.invoke(
        app,
        ["design", "locus", "--plant", TABLE1, "--controller", str(EXAMPLES / "seed-pd.yaml"),
         "--out", str(out), "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["gain"] == 2750.0
    got = np.array([complex(*p) for p in s["closed_loop_poles_z"]])
    ref = _closed_poles([2750.0, -2612.5], [1.0, 0.0], TABLE1)
    assert max(np.min(np.abs(ref - p)) for p in got) < 1e-9 and got.size == ref.size
    zeros = sorted(complex(*p).real for p in s["open_loop_zeros_z"])
    assert zeros[1] == pytest.approx(0.95)  # the PD's zero; the other is the ZOH zero near −1
    assert zeros[0] == pytest.approx(-1.0, abs=0.01)
    assert out.read_bytes()[:4] == b"\x89PNG"
