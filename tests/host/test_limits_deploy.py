"""Limits from the registry: ``POST /limits``, ``POST /deploy {"limits"}``, ``lsctl deploy``.

A real target and a real uvicorn host on loopback (``fresh_stack``: the test
changes the target's limits, so it runs on a stack of its own).
"""

from __future__ import annotations

import httpx
import pytest

from host.http_client import HostClient
from tests.host.conftest import EXAMPLES, TOKEN

pytestmark = pytest.mark.slow
AUTH = {"Authorization": f"Bearer {TOKEN}"}

#: Travel shortened to 0.6 m; everything else as examples/limits.yaml.
SHORT = "kind: limits\nname: short\ntravel_min_m: -0.05\ntravel_max_m: 0.6\n"


def _error(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    return r.json()["detail"]


def test_limits_upload_deploy_and_refused_move(fresh_stack):
    base = fresh_stack.base_url
    with HostClient(base, TOKEN, timeout_s=30.0) as c, httpx.Client(base_url=base) as http:
        before = c.status()
        assert before["limits_file"]["travel_max_m"] == pytest.approx(1.45)
        here_m = before["position_m"]
        assert -0.05 < here_m < 0.6

        # Bad files: 422 naming the field, nothing stored, nothing deployed.
        for body, ctype, field in [
            ("name: bad\ntravel_min_m: 1\ntravel_max_m: 0.5\n", "application/yaml", "travel_max_m"),
            ('{"name": "bad", "velocity_max_m_s": -1}', "application/json", "velocity_max_m_s"),
            ("name: bad\ntravel_mx: 1\n", "application/yaml", "travel_mx"),
        ]:
            r = http.post("/limits", content=body, headers={**AUTH, "Content-Type": ctype})
            assert _error(r, 422)["field"] == field, r.text
        assert c.list_items("limits") == []
        assert _error(http.post("/limits", content=SHORT), 401)["field"] == "Authorization"
        d = _error(http.post("/deploy", json={"limits": "bad"}, headers=AUTH), 404)
        assert d["field"] == "limits" and "bad" in d["message"]
        assert c.status()["limits_file"] == before["limits_file"]

        # Upload (YAML), list, get.
        assert c.upload("limits", SHORT) == {"kind": "limits", "name": "short", "created": True}
        assert [it["name"] for it in c.list_items("limits")] == ["short"]
        doc = c.get_item("limits", "short")
        assert doc["kind"] == "limits" and doc["document"]["travel_max_m"] == 0.6

        # Limits whose travel leaves out the base: refused by the host, nothing changed.
        c.upload("limits", {"name": "far", "travel_min_m": here_m + 0.2, "travel_max_m": 1.4})
        d = _error(http.post("/deploy", json={"limits": "far"}, headers=AUTH), 422)
        assert d["field"] == "limits.travel_min_m", d
        assert c.status()["active"]["limits"] == "default"

        # Deploy: status limits_file is the new file, and a move past its travel is
        # refused by the host naming the limit (before anything reaches the target).
        out = c.deploy(limits="short")
        assert out["active"]["limits"] == "short"
        st = c.status()
        assert st["active"]["limits"] == "short"
        assert st["limits_file"]["travel_max_m"] == pytest.approx(0.6)
        r = http.post("/moves", json={"position_m": 0.8}, headers=AUTH)
        d = _error(r, 422)
        assert d["field"] == "position_m" and "travel_max_m 0.6" in d["message"], d
        assert c.status()["state"] == "ACTIVE" and c.status()["move"] is None

        # `lsctl deploy limits.yaml`: a kind: limits file uploads and deploys.
        out = c.deploy_file(EXAMPLES / "limits.yaml")
        assert out["uploaded"] == [{"kind": "limits", "name": "default", "created": True}]
        assert out["active"]["limits"] == "default"
        assert c.status()["limits_file"]["travel_max_m"] == pytest.approx(1.45)
