"""The REST endpoints the web console added: run series, report on demand, tune jobs,
and the e-stop that needs no token. A real target and a real uvicorn host on loopback.
"""

from __future__ import annotations

import time

import httpx
import pytest

from host.http_client import HostClient
from tests.host.conftest import SHORT_MOVE, TOKEN

pytestmark = pytest.mark.slow
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def done_move(client) -> dict:
    """One finished short move of the shared stack (its run is in the store)."""
    pos = client.status()["position_m"]
    rec = client.move(pos + 0.1, **SHORT_MOVE, tag="console-api")
    assert rec["state"] == "done" and rec["run_stored"], rec
    return rec


def test_estop_needs_no_token_but_reset_does(stack, client):
    base = stack.base_url
    # A page of another origin cannot e-stop through a visitor's browser.
    r = httpx.post(f"{base}/estop", headers={"Origin": "http://evil.example"}, timeout=10)
    assert r.status_code == 403 and r.json()["detail"]["field"] == "Origin", r.text
    assert client.status()["state"] == "ACTIVE"
    # No token, and a wrong one: the e-stop happens all the same.
    for headers in ({}, {"Authorization": "Bearer wrong-token-0000"}, {"Origin": base}):
        r = httpx.post(f"{base}/estop", headers=headers, timeout=10)
        assert r.status_code == 200, (headers, r.text)
        assert [t["target"] for t in r.json()["targets"]] == ["sim1"]
        st = client.status()
        assert st["state"] == "FAULT" and st["fault"]["code"] == "estop", st
        assert st["amp_enabled"] is False
        # Leaving FAULT needs the token.
        r = httpx.post(f"{base}/reset", timeout=10)
        assert r.status_code == 401 and r.json()["detail"]["field"] == "Authorization"
        assert client.status()["state"] == "FAULT"
        client.reset()
        assert client.status()["state"] == "ACTIVE"


def test_series_is_the_run_aligned_at_the_reference_arrival(stack, client, done_move):
    run_id = done_move["run_id"]
    metrics = client.run(run_id)["metrics"]
    r = httpx.get(f"{stack.base_url}/runs/{run_id}/series?max_points=20000", timeout=30)
    assert r.status_code == 200, r.text
    s = r.json()
    n = s["n_samples"]
    assert s["stride"] == 1 and len(s["t_s"]) == n == len(s["ref_m"]) == len(s["u_v"])
    assert s["aligned_at"] == "ref_arrival" and s["deflection_source"] == "ground truth"
    assert s["t0_s"] == pytest.approx(metrics["move_start_s"] + metrics["ref_arrival_s"])
    assert s["move"]["tag"] == "console-api" and s["shaper"] is None
    assert s["tip_mass_kg"] == pytest.approx(1.5)  # Table 2's m_t: the move named none
    after = [i for i, t in enumerate(s["t_s"]) if t >= -1e-9]
    # From the arrival on, the reference is at its final value ...
    assert all(abs(s["ref_m"][i] - metrics["final_m"]) < 1e-9 for i in after)
    # ... and the largest deflection past it is the residual vibration: the same
    # max(sign * (tip - final)) over the same samples (pipelines.metrics.move_metrics),
    # so equal to rounding.
    peak = max(s["tip_deflection_m"][i] for i in after)
    assert peak == pytest.approx(metrics["residual_vibration_m"], abs=1e-12)

    r = httpx.get(f"{stack.base_url}/runs/{run_id}/series?max_points=50", timeout=30)
    small = r.json()
    assert len(small["t_s"]) <= 50 and small["stride"] == -(-n // 50)


@pytest.mark.parametrize(
    ("path", "status", "field"),
    [
        ("/runs/nope-000/series", 404, "run_id"),
        ("/runs/-bad/series", 422, "run_id"),
        ("/runs/{run}/series?max_points=5", 422, "max_points"),
    ],
)
def test_series_errors_name_the_field(stack, done_move, path, status, field):
    url = stack.base_url + path.replace("{run}", done_move["run_id"])
    r = httpx.get(url, timeout=10)
    assert r.status_code == status, r.text
    assert r.json()["detail"]["field"] == field


def test_report_is_made_on_demand(stack, done_move):
    base, run_id = stack.base_url, done_move["run_id"]
    assert httpx.post(f"{base}/runs/{run_id}/report", timeout=10).status_code == 401
    r = httpx.post(f"{base}/runs/{run_id}/report?baseline=nope-1", headers=AUTH, timeout=10)
    assert r.status_code == 404 and r.json()["detail"]["field"] == "baseline"
    r = httpx.post(f"{base}/runs/{run_id}/report", headers=AUTH, timeout=120)
    assert r.status_code == 200, r.text
    assert set(r.json()["report"]) == {"report.html", "report.json"}
    page = httpx.get(f"{base}/runs/{run_id}/report", timeout=10)
    assert page.status_code == 200 and "<html" in page.text.lower()


def _wait_job(http: httpx.Client, job_id: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    lines: list[str] = []
    while True:
        job = http.get(f"/tune/{job_id}", params={"since": len(lines)}).json()
        lines += [line["text"] for line in job["lines"]]
        if job["state"] not in ("queued", "running"):
            return {**job, "all_lines": lines}
        assert time.monotonic() < deadline, (job["state"], lines[-5:])
        time.sleep(0.3)


def test_tune_job_runs_the_procedure_through_the_rest_api(fresh_stack):
    """A short tune (Table 3 modes, the step test, one verification load) as a job: its
    lines, table, files and runs; a second job is refused while it runs; a cancelled job
    ends so."""
    small = {
        "target": "sim1",
        "measure_modes": False,  # the seed's Table 3 modes; the open-loop step stays
        "sysid": False,
        "verify_loads_kg": [1.481],
        "distance_m": 0.2,
        "dwell_s": 1.5,
    }
    with httpx.Client(base_url=fresh_stack.base_url, timeout=30, headers=AUTH) as http:
        r = http.post("/tune", json={})
        assert r.status_code == 422 and r.json()["detail"]["field"] == "target"
        r = http.post("/tune", json={**small, "pluck_m": 5.0})  # TuneConfig's own check
        assert r.status_code == 422 and r.json()["detail"]["field"] == "pluck_m", r.text
        r = http.post("/tune", json={**small, "verify_loads_kg": [1.5, -1.0]})
        assert r.status_code == 422 and r.json()["detail"]["field"] == "verify_loads_kg.1"
        r = http.post("/tune", json={**small, "target": "ghost"})
        assert r.status_code == 404 and r.json()["detail"]["field"] == "target"
        assert httpx.post(f"{fresh_stack.base_url}/tune", json=small).status_code == 401
        assert http.get("/tune").json()["jobs"] == []

        r = http.post("/tune", json=small)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        busy = http.post("/tune", json=small)
        assert busy.status_code == 409 and busy.json()["detail"]["field"] == "tune"
        job = _wait_job(http, job_id, 240.0)
        assert job["state"] == "done", (job["error"], job["all_lines"][-5:])
        assert job["n_lines"] == len(job["all_lines"]) >= 3
        assert any("shaper tuned" in line for line in job["all_lines"])
        (load,) = job["result"]["loads"]
        assert load["tip_mass_kg"] == pytest.approx(1.481)
        assert load["shaped_vibration_m"] < load["unshaped_vibration_m"]
        assert "tune.json" in job["files"]
        tune_json = http.get(f"/tune/{job_id}/files/tune.json")
        assert tune_json.status_code == 200 and tune_json.json()["loads"]
        assert http.get(f"/tune/{job_id}/files/nope.json").status_code == 404
        assert http.get(f"/tune/{job_id}/files/..%2Ftoken").status_code in (404, 422)
        stored = {run["run_id"] for run in http.get("/runs").json()["runs"]}
        assert len(job["runs"]) >= 3 and set(job["runs"]) <= stored  # step, unshaped, shaped
        with HostClient(fresh_stack.base_url, TOKEN) as c:
            assert c.status()["active"]["shaper"] == "tuned"

        r = http.post("/tune", json=small)
        assert r.status_code == 202
        cancelled = http.post(f"/tune/{r.json()['id']}/cancel")
        assert cancelled.status_code == 200
        job = _wait_job(http, r.json()["id"], 120.0)
        assert job["state"] == "cancelled" and job["error"]["message"], job
        assert http.get("/tune/t000000000000").status_code == 404
