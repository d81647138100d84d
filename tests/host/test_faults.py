"""The host when a target dies, hangs or comes back, and when the host itself restarts."""

from __future__ import annotations

import signal
import time

import httpx
import pytest

from host.http_client import HostClient
from tests._loop_procs import LAYOUT_ARGS
from tests._wait import wait_for as _wait
from tests.host.conftest import EXAMPLES, SHORT_MOVE, TOKEN, kill_stack, start_stack

pytestmark = pytest.mark.slow


def _online(client: HostClient) -> bool:
    return client.targets()[0]["online"]


@pytest.mark.parametrize("layout", ["single", "split"])
def test_target_killed_during_a_move_then_restarted(tmp_path, layout):
    """With ``--loop-process`` the loop process outlives the killed service: it holds
    the stage and faults ``host_lost`` (docs/target.md), and the restarted service
    attaches to it, so the stage is reset before the next move."""
    fresh_stack = start_stack(tmp_path / "stack", target_args=LAYOUT_ARGS[layout])
    try:
        _killed_during_a_move_then_restarted(fresh_stack, layout)
    finally:
        kill_stack(fresh_stack)


def _killed_during_a_move_then_restarted(fresh_stack, layout: str) -> None:
    with HostClient(fresh_stack.base_url, TOKEN) as c:
        start = c.status()["position_m"]
        # 0.5 m at 0.1 m/s: five seconds of motion, plenty to kill it in the middle.
        move = c.start_move(start + 0.5, velocity_m_s=0.1, dwell_s=0.5)
        _wait(lambda: c.status().get("move") is not None, 5.0)
        time.sleep(0.3)
        fresh_stack.kill("target", signal.SIGKILL)
        # docs/ARCHITECTURE.md#host-host (presence): /targets shows the change within 2 s.
        assert _wait(lambda: not _online(c), 2.0) <= 2.0
        assert "liveliness" in c.targets()[0]["reason"]
        rec = c.wait_move(move["id"], timeout_s=5.0)
        assert rec["state"] == "failed"
        assert "offline" in rec["reason"] and "sim1" in rec["reason"]
        # The host keeps serving, and refuses moves to the offline target with the reason.
        assert httpx.get(f"{fresh_stack.base_url}/health").status_code == 200
        assert httpx.get(f"{fresh_stack.base_url}/runs").status_code == 200
        r = httpx.post(
            f"{fresh_stack.base_url}/moves",
            json={"position_m": 0.1},
            headers={"Authorization": f"Bearer {TOKEN}"},
        )
        assert r.status_code == 409 and "offline" in r.json()["detail"]["message"]

        if layout == "split":
            time.sleep(2.0)  # past host_lost_s (1 s): the loop has stopped the move
        fresh_stack.start_target()
        assert c.wait_online("sim1", timeout_s=30.0) == "sim1"
        # The target recovers the run the kill truncated; the host pulls it once it is back.
        _wait(lambda: move["run_id"] in [r["run_id"] for r in c.runs_list()], 15.0, 0.2)
        assert c.get_move(move["id"])["run_stored"]
        if layout == "split":
            st = c.status()
            assert st["state"] == "FAULT" and st["fault"]["code"] == "host_lost", st
            c.reset()
        pos = c.status()["position_m"]
        done = c.move(pos + 0.1, **SHORT_MOVE)
        assert done["state"] == "done" and done["run_stored"], done


def test_hung_target_goes_offline_within_two_seconds(fresh_stack):
    with HostClient(fresh_stack.base_url, TOKEN) as c:
        proc = fresh_stack._procs["target"]
        proc.send_signal(signal.SIGSTOP)
        try:
            # A stopped process keeps its token until the lease; the silent status is seen
            # first (offline_after_s 1.5 s after the last ~10 Hz status).
            assert _wait(lambda: not _online(c), 2.0) <= 2.0
        finally:
            proc.send_signal(signal.SIGCONT)
        _wait(lambda: _online(c), 10.0)
        assert c.status()["state"] == "ACTIVE"


def test_registry_and_runs_persist_across_a_host_restart(fresh_stack):
    with HostClient(fresh_stack.base_url, TOKEN) as c:
        for kind, name in (("controller", "seed-pd"), ("shaper", "pickplace"), ("plant", "table2")):
            c.upload(kind, (EXAMPLES / f"{name}.yaml").read_text())
        pos = c.status()["position_m"]
        done = c.move(pos + 0.1, **SHORT_MOVE)
        assert done["state"] == "done"
    fresh_stack.kill("host", signal.SIGKILL)
    fresh_stack.start_host()
    fresh_stack.wait_ready(30.0)
    with HostClient(fresh_stack.base_url, TOKEN) as c:
        assert [i["name"] for i in c.list_items("controller")] == ["seed-pd"]
        assert [i["name"] for i in c.list_items("plant")] == ["table2"]
        shaper = c.get_item("shaper", "pickplace")
        assert len(shaper["impulses"]) == 6
        runs = [r["run_id"] for r in c.runs_list()]
        assert done["run_id"] in runs
        again = c.get_move(done["id"])  # finished moves are kept on disk too
        assert again["state"] == "done" and again["metrics"] == done["metrics"]
        assert c.deploy(controller="seed-pd", shaper="pickplace")["active"]["shaper"] == "pickplace"
