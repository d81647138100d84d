"""Fault matrix, the loop in a process of its own (``--loop-process``): either process killed.

Real processes: ``python -m target --loop-process`` (the service process, real-time
clock, sim stage) starts ``python -m target.loop_proc``; the test's own Zenoh session
observes the target. Killed with SIGKILL:

- the service during a move: the loop holds the stage, stops the move after
  ``host_lost_s`` and faults ``host_lost``; a restarted service attaches to the same
  loop process and carries on, the killed service's run file intact and listed;
- the loop during a move: the service reports FAULT ``internal``, closes the run as
  not complete, refuses commands but status, and exits cleanly on SIGTERM.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time

import pytest
import zenoh

from tests.reliability.conftest import wait_for
from tests.target.conftest import (
    TargetClient,
    client_config,
    start_target_process,
    wait_alive,
)

pytestmark = pytest.mark.slow

SPLIT = ["--loop-process"]


def _client(tp) -> tuple[TargetClient, object]:
    session = zenoh.open(client_config(tp.endpoint))
    wait_alive(session, tp.stage_id, 20.0)
    return TargetClient(session, tp.stage_id), session


def _kill_pid(pid: int | None) -> None:
    if pid:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)


def _runs(client: TargetClient) -> dict:
    return {r["run_id"]: r for r in client.call("runs")["runs"]}


def test_service_killed_the_loop_holds_faults_host_lost_and_a_new_service_attaches(tmp_path):
    data = tmp_path / "t1"
    tp = start_target_process(data, virtual=False, stage_id="t1", extra=SPLIT, timeout_s=60)
    client, session = _client(tp)
    loop_pid = None
    tp2 = None
    try:
        st = client.status()
        loop_pid = st["loop_process"]["pid"]
        assert loop_pid != tp.proc.pid and st["rt"]["process"] == "loop"
        start_m = st["position_m"]
        mv = client.call("move", {"move_id": "slow", "position_m": start_m + 0.5,
                                  "velocity_m_s": 0.1, "dwell_s": 0.5})  # fmt: skip
        wait_for(lambda: client.status()["move"] is not None, 5.0)
        time.sleep(0.5)
        client.close()
        session.close()
        tp.kill(signal.SIGKILL)  # the service process only
        assert os.kill(loop_pid, 0) is None  # the loop process lives on
        time.sleep(1.0 + 1.0)  # host_lost_s (1 s default), then the controlled stop

        tp2 = start_target_process(data, virtual=False, stage_id="t1", extra=SPLIT,
                                   timeout_s=60)  # fmt: skip
        client, session = _client(tp2)
        st = client.status()
        assert st["loop_process"]["pid"] == loop_pid  # attached, not restarted
        assert st["state"] == "FAULT" and st["fault"]["code"] == "host_lost", st["fault"]
        assert st["last_move"]["run_id"] == mv["run_id"]
        assert st["last_move"]["state"] == "aborted"
        assert not st["amp_enabled"] and st["u_v"] == 0.0
        assert start_m < st["position_m"] < start_m + 0.5  # stopped short, inside travel
        # The killed service's run: its recorder closed the file with what it had (a
        # complete file, marked truncated: the move went on without it), listed.
        wait_for(lambda: mv["run_id"] in _runs(client), 20.0, 0.2)
        entry = _runs(client)[mv["run_id"]]
        assert entry["complete"] and entry["sha256"] and entry["samples"] > 100, entry
        assert entry["truncated"], entry
        # It carries on: reset holds where the stage stands, and a move runs and records.
        assert client.call("reset")["state"] == "ACTIVE"
        here = client.status()["position_m"]
        mv2 = client.call("move", {"move_id": "again", "position_m": here - 0.05,
                                   "velocity_m_s": 0.5, "dwell_s": 0.2})  # fmt: skip
        assert client.wait_move("again", 30.0)["state"] == "done"
        assert _runs(client)[mv2["run_id"]]["complete"]
    finally:
        client.close()
        session.close()
        for p in (tp, tp2):
            if p is not None:
                p.kill(signal.SIGTERM)
        time.sleep(0.5)
        _kill_pid(loop_pid)  # SIGTERM of the last service ended it; never leave one behind


def test_loop_killed_the_service_reports_fault_internal_and_closes_the_run(tmp_path):
    data = tmp_path / "t1"
    tp = start_target_process(data, virtual=False, stage_id="t1", extra=SPLIT, timeout_s=60)
    client, session = _client(tp)
    loop_pid = None
    try:
        st = client.status()
        loop_pid = st["loop_process"]["pid"]
        mv = client.call("move", {"move_id": "slow", "position_m": st["position_m"] + 0.5,
                                  "velocity_m_s": 0.1, "dwell_s": 0.5})  # fmt: skip
        wait_for(lambda: client.status()["move"] is not None, 5.0)
        time.sleep(0.5)
        os.kill(loop_pid, signal.SIGKILL)
        t_kill = time.monotonic()
        st = client.wait_status(lambda s: s["state"] == "FAULT", 5.0, 0.01)
        assert time.monotonic() - t_kill < 1.0
        assert st["fault"]["code"] == "internal" and "loop process" in st["fault"]["message"]
        assert st["loop_process"]["alive"] is False and not st["amp_enabled"]
        st = client.wait_status(lambda s: not s["run_busy"], 20.0)
        entry = _runs(client)[mv["run_id"]]
        # closed as not complete: the file is whole, the recording marked truncated
        assert entry["truncated"] and "internal" in entry["reason"], entry
        assert entry["complete"] and entry["sha256"] and entry["samples"] > 100
        with pytest.raises(Exception, match="refused: loop process"):
            client.call("reset")
        assert client.status()["state"] == "FAULT"  # status still answers
        tp.kill(signal.SIGTERM)
        assert tp.proc.returncode == 0, tp.log()
    finally:
        client.close()
        session.close()
        tp.kill(signal.SIGKILL)
        _kill_pid(loop_pid)


def test_a_clean_stop_of_the_service_ends_the_loop_process(tmp_path):
    tp = start_target_process(tmp_path / "t1", virtual=True, stage_id="t1", extra=SPLIT,
                              timeout_s=60)  # fmt: skip
    try:
        client, session = _client(tp)
        st = client.status()
        assert st["loop_process"]["alive"] and st["state"] == "ACTIVE"
        client.close()
        session.close()
        tp.kill(signal.SIGTERM)
        assert tp.proc.returncode == 0, tp.log()
        wait_for(lambda: not _alive(st["loop_process"]["pid"]), 10.0, 0.05)
    finally:
        tp.kill(signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    return True
