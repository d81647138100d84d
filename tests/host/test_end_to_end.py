"""The host end to end: a real uvicorn server, a real target process, plain HTTP.

curl-equivalent calls (httpx) deploy the seed's files, start a shaped move, poll
it, download the run and read the MCAP with the ``mcap`` library itself.
"""

from __future__ import annotations

import itertools
import json
import time

import httpx
import pytest
from mcap.reader import make_reader

from common import sample_pb
from tests.host.conftest import EXAMPLES, SHORT_MOVE, TOKEN

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _poll(url: str, move_id: str, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rec = httpx.get(f"{url}/moves/{move_id}").json()
        if rec["state"] in ("done", "failed", "aborted"):
            return rec
        time.sleep(0.05)
    raise AssertionError(f"move {move_id} did not end: {rec}")


def test_deploy_move_poll_download(stack, tmp_path):
    url = stack.base_url
    for kind, name in (("controller", "seed-pd"), ("shaper", "pickplace"), ("plant", "table2")):
        text = (EXAMPLES / f"{name}.yaml").read_bytes()
        r = httpx.post(
            f"{url}/{kind}s", content=text, headers={**AUTH, "Content-Type": "application/yaml"}
        )
        assert r.status_code == 201, r.text
        assert r.json()["name"] == name
    r = httpx.post(
        f"{url}/deploy",
        json={"controller": "seed-pd", "shaper": "pickplace", "plant": "table2"},
        headers=AUTH,
    )
    assert r.status_code == 200, r.text
    assert r.json()["active"]["shaper"] == "pickplace"
    status = httpx.get(f"{url}/status").json()
    assert status["state"] == "ACTIVE"
    assert status["active"]["controller"] == "seed-pd"
    # The session's stack is shared: a move another test started may still be running.
    deadline = time.monotonic() + 30.0
    while status["move"] is not None:
        assert time.monotonic() < deadline, status
        time.sleep(0.05)
        status = httpx.get(f"{url}/status").json()
    # ... and the stage may still settle after it: start once the base stands still.
    start_m = None
    while start_m != status["position_m"]:
        assert time.monotonic() < deadline, status
        start_m = status["position_m"]
        time.sleep(0.2)
        status = httpx.get(f"{url}/status").json()

    r = httpx.post(
        f"{url}/moves",
        json={"position_m": start_m + 0.1, "shaper": "pickplace", "tag": "e2e", **SHORT_MOVE},
        headers=AUTH,
    )
    assert r.status_code == 202, r.text
    accepted = r.json()
    assert set(accepted) == {"id", "state", "run_id"}
    assert accepted["state"] in ("queued", "running")
    rec = _poll(url, accepted["id"])
    assert rec["state"] == "done", rec
    assert rec["run_stored"], rec["run_error"]
    metrics = rec["metrics"]
    for key in ("residual_vibration_m", "rise_time_s", "settling_time_s", "peak_following_error_m"):
        assert key in metrics, metrics
    # The reference ends exactly on the commanded position; it starts where the base is
    # at the move's first tick, which a stage still settling from an earlier move may
    # have left since the status read (the seed's loaded mode, ~1 mm after a 0.1 m move).
    assert metrics["final_m"] == pytest.approx(start_m + 0.1, abs=1e-9)
    assert metrics["step_m"] == pytest.approx(0.1, abs=2e-3)

    runs = httpx.get(f"{url}/runs").json()["runs"]
    run_id = accepted["run_id"]
    assert run_id in [r["run_id"] for r in runs]
    info = httpx.get(f"{url}/runs/{run_id}").json()
    assert info["stage_id"] == "sim1" and info["metrics"] == metrics

    r = httpx.get(f"{url}/runs/{run_id}/mcap")
    assert r.status_code == 200
    path = tmp_path / "run.mcap"
    path.write_bytes(r.content)
    assert len(r.content) == info["size_bytes"]

    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        assert meta["lsctl.run"]["move_id"] == accepted["id"]
        assert meta["lsctl.run"]["tag"] == "e2e"
        events = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/events"])]
        payloads = [m.data for _s, _c, m in reader.iter_messages(topics=["/samples"])]
    samples = sample_pb.decode_payloads(payloads)  # the viewable per-tick channel
    types = [e["type"] for e in events]
    assert "move_start" in types and "move_end" in types
    end = next(e for e in events if e["type"] == "move_end")
    assert end["move_id"] == accepted["id"] and end["state"] == "done"
    # The reference of the recorded samples goes from the start to the target position.
    assert samples[0]["ref_raw_m"] == pytest.approx(start_m, abs=1e-6)
    assert samples[-1]["ref_raw_m"] == pytest.approx(start_m + 0.1, abs=1e-9)
    assert samples[-1]["ref_m"] == pytest.approx(start_m + 0.1, abs=1e-6)  # shaped, arrived
    # ~1 kHz for the ramp (0.1 s), the shaper (0.747 s) and the dwell (0.4 s).
    assert len(samples) >= 1000


def test_shaper_detail_has_impulses_and_sensitivity(client):
    client.upload("shaper", (EXAMPLES / "pickplace.yaml").read_text())
    out = client.get_item("shaper", "pickplace")
    # The seed's ZV (x) ZVD: 2 x 3 = 6 impulses over 747 ms (docs/cli.md#the-seed-scenario).
    assert len(out["impulses"]) == 6
    assert out["duration_s"] == pytest.approx(0.747, abs=1e-3)
    assert sum(i["amplitude"] for i in out["impulses"]) == pytest.approx(1.0, abs=1e-9)
    sens = out["sensitivity"]
    assert len(sens["freq_hz"]) == len(sens["curves"][0]["v"])
    assert sens["curves"][0]["v"][0] == pytest.approx(1.0, abs=1e-9)  # V(0) = sum of amplitudes


def test_targets_status_health_and_docs(stack, client):
    targets = client.targets()
    assert [t["id"] for t in targets] == ["sim1"] and targets[0]["online"]
    assert client.health()["targets_online"] == 1
    st = client.status()
    assert set(st["timing"]) >= {"ticks", "overruns", "lateness_us", "tet_us"}
    assert set(st["timing"]["tet_us"]) >= {"p50", "p99", "max"}
    assert httpx.get(f"{stack.base_url}/docs").status_code == 200
    spec = httpx.get(f"{stack.base_url}/openapi.json").json()
    paths = set(spec["paths"])
    for p in (
        "/health",
        "/targets",
        "/status",
        "/estop",
        "/stop",
        "/reset",
        "/controllers",
        "/controllers/{name}",
        "/shapers",
        "/shapers/{name}",
        "/plants",
        "/plants/{name}",
        "/deploy",
        "/moves",
        "/moves/{move_id}",
        "/runs",
        "/runs/{run_id}",
        "/runs/{run_id}/mcap",
        "/runs/{run_id}/report",
        "/runs/{run_id}/report.json",
        "/telemetry/stream",
    ):
        assert p in paths, p
    for path, item in spec["paths"].items():
        for method, op in item.items():
            assert (
                "200" in op["responses"] or "201" in op["responses"] or "202" in op["responses"]
            ), (method, path)


def test_stop_aborts_a_move_and_estop_reset(client):
    pos = client.status()["position_m"]
    started = client.start_move(pos + 0.3, velocity_m_s=0.1, dwell_s=0.2, shaper=None)
    import time

    time.sleep(0.3)
    client.stop()
    rec = client.wait_move(started["id"], timeout_s=30)
    assert rec["state"] == "aborted", rec
    assert "stop" in rec["reason"]
    # An aborted move's run is either pulled or, closed as not complete, left on the target.
    assert rec["run_stored"] or "not complete" in rec["run_error"], rec
    client.estop()
    assert client.status()["state"] == "FAULT"
    from common.errors import StateError

    with pytest.raises(StateError, match="FAULT"):
        client.start_move(pos, **SHORT_MOVE)
    client.reset()
    assert client.status()["state"] == "ACTIVE"


def test_telemetry_stream_is_decimated(client):
    points = []
    for event in client.telemetry(timeout_s=3.0):
        assert event["target"] == "sim1"
        points.extend(event["points"])
        if len(points) >= 150:
            break
    ts = [p["t_s"] for p in points[-100:]]
    gaps = [b - a for a, b in itertools.pairwise(ts)]
    # 50 Hz after decimation of the 1 kHz samples: 20 ms apart (never closer).
    assert min(gaps) >= 0.02 - 1e-9
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(0.02, abs=1.5e-3)


def test_report_written_by_the_pipeline_is_served(stack, client):
    """The pipeline writes ``<host data dir>/reports/<run_id>/`` (where its scheduler
    puts reports when pointed at the host's data directory); the host serves it."""
    from pipelines.report import write_report

    pos = client.status()["position_m"]
    rec = client.move(pos + 0.1, shaper=None, tag="report", **SHORT_MOVE)
    assert rec["state"] == "done"
    run_id = rec["run_id"]
    from common.errors import NotFoundError

    with pytest.raises(NotFoundError, match=r"no report\.html yet"):
        client._json("GET", f"/runs/{run_id}/report")
    host_dir = stack.config.data_dir / "host"
    write_report(host_dir / "runs" / f"{run_id}.mcap", out_dir=host_dir / "reports" / run_id)
    assert "report.json" in client.run(run_id)["report"]
    summary = client.report_json(run_id)
    assert summary["run"]["run_id"] == run_id
    page = httpx.get(f"{stack.base_url}/runs/{run_id}/report")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "<html" in page.text.lower()


def test_move_deploys_its_shaper_first_and_acked_runs_leave_the_target(stack, client):
    client.upload("shaper", (EXAMPLES / "pickplace.yaml").read_text())
    client.deploy(clear_shaper=True)
    assert client.status()["active"]["shaper"] is None
    pos = client.status()["position_m"]
    rec = client.move(pos + 0.05, shaper="pickplace", **SHORT_MOVE)
    assert rec["state"] == "done" and rec["run_stored"], rec["run_error"]
    assert client.status()["active"]["shaper"] == "pickplace"
    # The MCAP's move_start says the move ran through the shaper.
    path = stack.config.data_dir / "host" / "runs" / f"{rec['run_id']}.mcap"
    with open(path, "rb") as f:
        starts = [
            json.loads(m.data)
            for _s, _c, m in make_reader(f).iter_messages(topics=["/events"])
            if json.loads(m.data)["type"] == "move_start"
        ]
    assert starts[0]["shaped"] is True
    # After the verified pull the host acked: the target deleted its copy.
    target_runs = stack.config.data_dir / "target" / "runs"
    assert not list(target_runs.glob(f"{rec['run_id']}*.mcap*"))
