"""Move records after an outage: reconciled with the target's own record when it is back.

A target that goes offline during a move fails it at once on the host (it cannot
tell a cut from a crash), with ``outcome_pending``. When the target is back, the
move takes the target's outcome: ``done`` with its run's metrics after a network
cut (``test_process_faults.py::test_network_cut_for_five_seconds_during_a_move``),
also when the host itself was restarted meanwhile (the pending record is on disk);
``failed`` for good when a single-process target was killed and restarted (it has no
record); with the loop in a process of its own (``--loop-process``) the loop held the
stage, stopped the move after ``host_lost_s`` without its service (``aborted``, FAULT
``host_lost``), and the restarted service attached to it has that record.
"""

from __future__ import annotations

import json
import signal
import time

import httpx
import pytest

from common.schemas import LimitsFile, WatchdogParams
from host.http_client import HostClient
from tests._loop_procs import LAYOUT_ARGS
from tests._relay import Relay
from tests.host.conftest import TOKEN, kill_stack, start_stack
from tests.reliability.conftest import SLOW_MOVE, close_observer, observe, wait_for

pytestmark = pytest.mark.slow


def _deploy_finish_watchdog(obs) -> None:
    """The move runs out when the host is lost (watchdog ``finish``)."""
    limits = LimitsFile(name="wd-finish", watchdog=WatchdogParams(action="finish", timeout_s=1.0))
    obs.call("deploy", {"limits": limits.model_dump(mode="json")})


def _health_ok(base_url: str) -> bool:
    try:
        return httpx.get(f"{base_url}/health", timeout=1.0).status_code == 200
    except httpx.HTTPError:
        return False


def test_host_restarted_during_a_cut_reconciles_the_persisted_move(tmp_path):
    from host.stack import free_port

    zenoh_port = free_port()
    relay = Relay(zenoh_port)
    stack = start_stack(
        tmp_path / "stack", zenoh_port=zenoh_port, host_args=["--zenoh", relay.endpoint]
    )
    obs = observe(stack)
    try:
        _deploy_finish_watchdog(obs)
        with HostClient(stack.base_url, TOKEN) as c:
            goal = c.status()["position_m"] + 0.5
            mv = c.start_move(goal, **SLOW_MOVE)
            wait_for(lambda: obs.status().get("move") is not None, 5.0)
            time.sleep(0.5)
            t_cut = time.monotonic()
            relay.cut()
            wait_for(lambda: c.get_move(mv["id"])["outcome_pending"], 5.0, 0.05)
        # The host dies during the cut and comes back while the target is unreachable.
        stack.kill("host", signal.SIGKILL)
        stack.start_host()
        wait_for(lambda: _health_ok(stack.base_url), 30.0, 0.1)
        with HostClient(stack.base_url, TOKEN) as c:
            rec = c.get_move(mv["id"])  # reloaded from <data-dir>/moves/
            assert rec["state"] == "failed" and rec["outcome_pending"], rec
            time.sleep(max(0.0, 5.0 - (time.monotonic() - t_cut)))
            relay.restore()
            wait_for(lambda: not c.get_move(mv["id"])["outcome_pending"], 40.0, 0.1)
            rec = c.get_move(mv["id"])
            assert rec["state"] == "done" and rec["run_stored"], rec
            assert rec["metrics"] is not None and rec["metrics"]["settling_time_s"] is not None
            assert "outcome from the target's record" in rec["outage"], rec
            assert c.run(mv["run_id"])["metrics"] == rec["metrics"]
        # What is on disk says the same (a third host would load the reconciled move).
        saved = json.loads((tmp_path / "stack" / "host" / "moves" / f"{mv['id']}.json").read_text())
        assert saved["state"] == "done" and not saved["outcome_pending"]
        assert saved["metrics"] == rec["metrics"] and saved["outage"] == rec["outage"]
    finally:
        close_observer(obs)
        kill_stack(stack)
        relay.close()


@pytest.mark.parametrize("layout", ["single", "split"])
def test_target_killed_and_restarted_leaves_the_move_failed(tmp_path, layout):
    stack = start_stack(tmp_path / "stack", target_args=LAYOUT_ARGS[layout])
    try:
        with HostClient(stack.base_url, TOKEN) as c:
            start = c.status()["position_m"]
            mv = c.start_move(start + 0.5, **SLOW_MOVE)
            wait_for(lambda: c.status().get("move") is not None, 5.0)
            time.sleep(0.3)
            stack.kill("target", signal.SIGKILL)
            wait_for(lambda: c.get_move(mv["id"])["state"] == "failed", 5.0, 0.05)
            assert c.get_move(mv["id"])["outcome_pending"]
            if layout == "split":
                # A service back within host_lost_s (1 s) finds the move going on and it
                # ends done; restarted later, as here, it finds it stopped.
                time.sleep(2.0)
            stack.start_target()
            assert c.wait_online("sim1", timeout_s=30.0) == "sim1"
            wait_for(lambda: not c.get_move(mv["id"])["outcome_pending"], 30.0, 0.1)
            rec = c.get_move(mv["id"])
            if layout == "single":
                # The restarted target has no record of how the move ended: it stays failed.
                assert rec["state"] == "failed" and "offline" in rec["reason"], rec
                assert "no record of the move" in rec["outage"], rec
                assert rec["metrics"] is None
            else:
                # The loop process held the stage and stopped the move once its service
                # was lost for host_lost_s; the restarted service attached to it and
                # answers with that record.
                assert rec["state"] == "aborted", rec
                assert "outcome from the target's record" in rec["outage"], rec
                st = c.status()
                assert st["state"] == "FAULT" and st["fault"]["code"] == "host_lost", st
                assert st["last_move"]["run_id"] == mv["run_id"]
    finally:
        kill_stack(stack)
