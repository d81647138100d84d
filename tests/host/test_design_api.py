"""``POST /controllers/design`` against a real host process (and target), and the CLI agreeing.

References: the seed's Table 1 plant and eq. (2) (placing eq. (2)'s closed-loop
pair must give back K 2750, a 0.95); the CLI's ``lsctl design controller --json``
for the same request (the same function underneath).
"""

from __future__ import annotations

import json

import httpx
import pytest
from typer.testing import CliRunner

from host.cli.main import app
from tests.host.conftest import EXAMPLES, TOKEN

pytestmark = pytest.mark.slow  # the module's stack fixture starts a target and a host

AUTH = {"Authorization": f"Bearer {TOKEN}"}
SEED_PAIR = "0.99445299+0.01724463j"  # eq. (2) with Table 1 at 1 kHz
TABLE1 = {"model": "mass-damper", "name": "table1-mass-damper",
          "params": {"m": 13, "b": 61, "k_m": 31}}  # fmt: skip


def _post(stack, body, headers=AUTH):
    return httpx.post(f"{stack.base_url}/controllers/design", json=body, headers=headers,
                      timeout=30.0)  # fmt: skip


def test_design_by_registry_name_gives_back_eq_2(stack):
    text = (EXAMPLES / "table1-mass-damper.yaml").read_bytes()
    r = httpx.post(f"{stack.base_url}/plants", content=text,
                   headers={**AUTH, "Content-Type": "application/yaml"})  # fmt: skip
    assert r.status_code == 201, r.text
    r = _post(stack, {"plant": "table1-mass-damper", "poles": [SEED_PAIR], "name": "api-seed"})
    assert r.status_code == 200, r.text
    out = r.json()
    num = out["controller"]["num"]
    assert num[0] == pytest.approx(2750.0, rel=1e-5) and -num[1] / num[0] == pytest.approx(0.95)
    assert out["controller"]["kind"] == "controller" and out["saved"] is False
    assert out["summary"]["closed_loop"]["stable"] is True
    assert "kind: controller" in out["yaml"]
    # not saved: the registry does not have it
    assert httpx.get(f"{stack.base_url}/controllers/api-seed").status_code == 404


def test_inline_plant_save_and_deploy(stack):
    """Design on Table 2 inline, store it, and deploy it to the running target."""
    plant = {"params": {"m_b": 12.8, "m_t": 1.5, "b_b": 45, "k_t": 333, "b_t": 3.2, "k_m": 13},
             "name": "table2-inline"}  # fmt: skip
    r = _post(stack, {"plant": plant, "freq_hz": 1.5, "zeta": 0.5, "name": "api-pd",
                      "save": True})  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.json()["saved"] is True and r.json()["created"] is True
    got = httpx.get(f"{stack.base_url}/controllers/api-pd")
    assert got.status_code == 200
    assert got.json()["document"]["num"] == r.json()["controller"]["num"]
    r = httpx.post(f"{stack.base_url}/deploy", json={"controller": "api-pd"}, headers=AUTH,
                   timeout=30.0)  # fmt: skip
    assert r.status_code == 200, r.text
    assert r.json()["active"]["controller"] == "api-pd"


def test_cli_json_and_api_agree(stack, tmp_path):
    plant_file = tmp_path / "t1.yaml"
    plant_file.write_text((EXAMPLES / "table1-mass-damper.yaml").read_text())
    res = CliRunner().invoke(
        app,
        ["design", "controller", "--plant", str(plant_file), "--wn", "2.5", "--zeta", "0.6",
         "--form", "lead", "--move-m", "0.5", "--velocity", "0.8", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    cli = json.loads(res.stdout)
    r = _post(stack, {"plant": TABLE1, "freq_hz": 2.5, "zeta": 0.6, "form": "lead",
                      "move_m": 0.5, "velocity_m_s": 0.8})  # fmt: skip
    assert r.status_code == 200, r.text
    api = r.json()["summary"]
    assert api.keys() == cli.keys()
    assert _same(api, cli)


def _same(a, b) -> bool:
    """Equal structure and numbers to 1e-12 relative (two processes, same code)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        return all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        assert len(a) == len(b)
        return all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15)
        return True
    assert a == b
    return True


@pytest.mark.parametrize(
    ("body", "status", "field", "words"),
    [
        ({"freq_hz": 2, "zeta": 0.5}, 422, "plant", ["plant", "required"]),
        ({"plant": TABLE1, "freq_hz": 2}, 422, "body", ["go together"]),
        ({"plant": TABLE1, "freq_hz": 2, "zeta": 0.5, "poles": [SEED_PAIR]}, 422, "body",
         ["exactly one"]),
        ({"plant": TABLE1, "freq_hz": 2, "zeta": 1.5}, 422, "zeta", ["zeta"]),
        ({"plant": TABLE1, "freq_hz": 2, "zeta": 0.5, "form": "xyz"}, 422, "form", ["form"]),
        ({"plant": TABLE1, "freq_hz": 2, "zeta": 0.5, "gain": 3}, 422, "gain", ["unknown key"]),
        ({"plant": TABLE1, "poles": ["abc"]}, 422, "poles.0", ["complex"]),
        ({"plant": TABLE1, "poles": [SEED_PAIR, 0.5]}, 422, "poles", ["pair"]),
        ({"plant": TABLE1, "poles": ["0.2633+0.1438j"]}, 422, "poles", ["unstable"]),
        ({"plant": "no-such-plant", "freq_hz": 2, "zeta": 0.5}, 404, None, ["no-such-plant"]),
        ({"plant": {"name": "p", "params": {"m_b": 1}}, "freq_hz": 2, "zeta": 0.5}, 422,
         "plant", ["params", "missing"]),
        ({"plant": {"name": "p", "model": "mass-damper", "params": {"m": 13, "b": 61,
          "k_m": 31}}, "freq_hz": 2, "zeta": 0.5, "sample_rate_hz": -1}, 422,
         "sample_rate_hz", ["greater than 0"]),
    ],
    ids=["no-plant", "wn-alone", "both", "zeta", "form", "unknown", "bad-pole", "too-many",
         "unstable", "unknown-plant", "bad-plant", "rate"],
)  # fmt: skip
def test_bad_input_is_4xx_naming_the_field(stack, body, status, field, words):
    r = _post(stack, body)
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    if field is not None:
        assert detail["field"] == field, detail
    for w in words:
        assert w in detail["message"], detail
    if "unstable" in words:
        assert detail["type"] == "UnstableError" and detail["poles"]


def test_token_is_required(stack):
    body = {"plant": TABLE1, "freq_hz": 2, "zeta": 0.5}
    assert _post(stack, body, headers={}).status_code == 401
    assert _post(stack, body, headers={"Authorization": "Bearer wrong"}).status_code == 403
