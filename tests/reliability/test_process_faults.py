"""Fault matrix, processes: the host killed during a move, the host–target network cut.

Each test says what happened to the stage (where it is, amplifier, fault), the move
(its end state), the recording (listed, complete, SHA-256) and the host (what it
reports, whether it recovers by itself). The target's side is seen with an observer
Zenoh session of the test's own, straight on the target.

Elsewhere (not repeated here): the target killed during a move
(``tests/host/test_faults.py::test_target_killed_during_a_move_then_restarted``, and
at most the last second lost: ``tests/target/test_service.py::
test_kill9_during_a_move_loses_at_most_the_last_second``), a hung target
(``tests/host/test_faults.py::test_hung_target_goes_offline_within_two_seconds``,
extended in ``test_hung_target.py``), the pipeline killed during an analysis
(``tests/pipelines/test_scheduler.py::test_worker_killed_midway_each_run_analysed_once``,
``test_scheduler_sigkilled_midway_restart_analyses_each_once``).
"""

from __future__ import annotations

import hashlib
import signal
import time

import httpx
import pytest

from common.schemas import LimitsFile, WatchdogParams
from host.http_client import HostClient
from tests._relay import Relay
from tests.host.conftest import TOKEN, kill_stack, start_stack
from tests.reliability.conftest import (
    SLOW_MOVE,
    close_observer,
    move_ended,
    observe,
    run_entry,
    wait_for,
)

pytestmark = pytest.mark.slow

#: "Arrived" [m]: the seed's PD (no integral) holds a few mm off the goal against the
#: sim stage's Coulomb friction and stiction (docs/simulated-stage.md).
ARRIVED_M = 5e-3


def _deploy_watchdog(obs, action: str, timeout_s: float = 1.0) -> None:
    limits = LimitsFile(
        name=f"wd-{action}", watchdog=WatchdogParams(action=action, timeout_s=timeout_s)
    )
    active = obs.call("deploy", {"limits": limits.model_dump(mode="json")})["active"]
    assert active["limits"] == f"wd-{action}"


def _safe_and_still(obs, timeout_s: float = 3.0) -> dict:
    """Status once the stage has come to rest: |velocity| small for 0.3 s."""
    t_end = time.monotonic() + timeout_s
    prev = obs.status()["position_m"]
    while True:
        time.sleep(0.3)
        st = obs.status()
        if abs(st["position_m"] - prev) < 1e-4 or time.monotonic() > t_end:
            return st
        prev = st["position_m"]


def _host_pulls(c: HostClient, run_id: str, timeout_s: float = 20.0) -> dict:
    wait_for(lambda: run_id in [r["run_id"] for r in c.runs_list()], timeout_s, 0.2)
    return c.run(run_id)


def _verify_stored(stack, c: HostClient, run_id: str, target_sha: str, tmp_path) -> None:
    """The host's copy is byte-for-byte the target's: SHA-256 of GET /runs/{id}/mcap."""
    path = c.runs_pull(run_id, tmp_path / "pulled")
    assert hashlib.sha256(path.read_bytes()).hexdigest() == target_sha


@pytest.mark.parametrize("action", ["stop", "finish"])
def test_host_killed_during_a_move(rstack, tmp_path, action):
    obs = observe(rstack)
    try:
        _deploy_watchdog(obs, action)
        with HostClient(rstack.base_url, TOKEN) as c:
            start = c.status()["position_m"]
            goal = start + 0.5
            mv = c.start_move(goal, **SLOW_MOVE)
            wait_for(lambda: obs.status().get("move") is not None, 5.0)
            time.sleep(0.5)
        rstack.kill("host", signal.SIGKILL)
        t_kill = time.monotonic()
        st = obs.wait_status(lambda s: move_ended(s, mv["run_id"]), 15.0, 0.02)
        ended_after_s = time.monotonic() - t_kill
        last = st["last_move"]
        st = _safe_and_still(obs)
        entry = run_entry(obs, mv["run_id"])
        if action == "stop":
            # Host token gone after its 1 s lease, watchdog 1 s, then a controlled stop.
            assert last["state"] == "aborted", last
            assert "host" in last["reason"], last
            assert ended_after_s < 4.5, ended_after_s
            assert st["state"] == "FAULT" and st["fault"]["code"] == "host_lost"
            assert not st["amp_enabled"] and st["u_v"] == 0.0
            # Stopped short of the goal, inside travel, and at rest.
            assert start < st["position_m"] < goal
        else:
            # The move runs out: the stage arrives and stays ACTIVE.
            assert last["state"] == "done", last
            assert st["state"] == "ACTIVE" and st["amp_enabled"]
            assert abs(st["position_m"] - goal) < ARRIVED_M
        # The recording: closed, listed complete with its SHA-256 (an aborted move's
        # run too: it holds the samples up to the stop).
        assert entry is not None and entry["complete"] and entry["sha256"], entry

        # A new host pulls the run by itself (it lists it; nobody asks), verified.
        rstack.start_host()
        rstack.wait_ready(30.0)
        with HostClient(rstack.base_url, TOKEN) as c:
            stored = _host_pulls(c, mv["run_id"])
            assert stored["sha256"] == entry["sha256"]
            _verify_stored(rstack, c, mv["run_id"], entry["sha256"], tmp_path)
            if action == "stop":
                c.reset()
            done = c.move(c.status()["position_m"] - 0.1, velocity_m_s=1.0, dwell_s=0.2)
            assert done["state"] == "done" and done["run_stored"], done
    finally:
        close_observer(obs)


def test_network_cut_for_five_seconds_during_a_move(tmp_path):
    """Host → relay → target; the relay drops every connection for 5 s mid-move."""
    from host.stack import free_port

    zenoh_port = free_port()
    relay = Relay(zenoh_port)
    stack = start_stack(
        tmp_path / "stack",
        zenoh_port=zenoh_port,
        host_args=["--zenoh", relay.endpoint],
    )
    obs = observe(stack)
    try:
        _deploy_watchdog(obs, "finish")
        with HostClient(stack.base_url, TOKEN) as c:
            assert relay.connections >= 1  # the host's link goes through the relay
            start = c.status()["position_m"]
            goal = start + 0.5
            mv = c.start_move(goal, **SLOW_MOVE)
            wait_for(lambda: obs.status().get("move") is not None, 5.0)
            time.sleep(0.5)
            seq_before = obs.status()["timing"]["ticks"]
            t_cut = time.monotonic()
            relay.cut()
            # The host sees the target go away (lease 1 s; status silent 1.5 s) ...
            wait_for(lambda: not c.targets()[0]["online"], 4.0, 0.05)
            # ... while the target, seen directly, keeps moving and recording.
            mid = obs.status()
            assert mid["move"] is not None and mid["state"] == "ACTIVE"
            assert mid["recorder"]["writing"] and mid["recorder"]["ok"]
            # The host failed the move while the target was unreachable (it could not
            # know better), with the outcome pending until the target is back ...
            rec = c.wait_move(mv["id"], timeout_s=5.0)
            assert rec["state"] == "failed" and rec["outcome_pending"], rec
            assert "went offline" in rec["reason"] and "unreachable from" in rec["outage"]
            time.sleep(max(0.0, 5.0 - (time.monotonic() - t_cut)))
            relay.restore()
            # ... it reconnects by itself ...
            t_back = wait_for(lambda: c.targets()[0]["online"], 15.0, 0.1)
            assert t_back < 15.0
            # ... and reconciles the move with the target's record: done, with the
            # metrics of its run, and a note of the outage.
            wait_for(lambda: not c.get_move(mv["id"])["outcome_pending"], 30.0, 0.1)
            rec = c.get_move(mv["id"])
            assert rec["state"] == "done" and rec["reason"] == "", rec
            assert rec["run_stored"] and rec["run_error"] == "", rec
            assert "unreachable from" in rec["outage"] and " to " in rec["outage"], rec
            assert "outcome from the target's record" in rec["outage"], rec
            assert rec["metrics"] is not None and rec["metrics"]["rise_time_s"] is not None
            # ... and the run is transferred afterwards, complete, verified.
            st = obs.wait_status(lambda s: move_ended(s, mv["run_id"]), 15.0)
            assert st["last_move"]["state"] == "done", st["last_move"]
            assert abs(st["position_m"] - goal) < ARRIVED_M
            entry = run_entry(obs, mv["run_id"])
            stored = _host_pulls(c, mv["run_id"])
            if entry is None:
                # the host's reconnect sync was first: it pulled the run, verified its
                # SHA-256 against the target's listing and acked it (the target then
                # deletes its copy only after that verified ack)
                sha = stored["sha256"]
            else:
                assert entry["complete"] and entry["sha256"], entry
                sha = entry["sha256"]
            assert stored["sha256"] == sha
            _verify_stored(stack, c, mv["run_id"], sha, tmp_path)
            # The recording went on through the cut: every tick of the move is in it.
            from pipelines.io import load_mcap

            data = load_mcap(tmp_path / "pulled" / f"{mv['run_id']}.mcap")
            seq = data.samples["seq"].to_numpy()
            assert seq[0] < seq_before and (seq[1:] - seq[:-1] == 1).all()
            assert seq[-1] - seq[0] + 1 == len(seq) > 5000
            # The reconciled metrics are those of this run (the pipeline on the copy).
            from host.moves import compute_metrics

            assert rec["metrics"] == compute_metrics(
                str(tmp_path / "pulled" / f"{mv['run_id']}.mcap")
            )
            assert c.run(mv["run_id"])["metrics"] == rec["metrics"]
            assert relay.refused >= 0 and relay.accepted >= 2  # it did reconnect via the relay
            done = c.move(goal - 0.1, velocity_m_s=1.0, dwell_s=0.2)
            assert done["state"] == "done" and done["run_stored"], done
            assert httpx.get(f"{stack.base_url}/health").status_code == 200
    finally:
        close_observer(obs)
        kill_stack(stack)
        relay.close()
