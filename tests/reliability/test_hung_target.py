"""Fault matrix, a hung target (SIGSTOP) — extends tests/host/test_faults.py::
test_hung_target_goes_offline_within_two_seconds (idle target: offline ≤ 2 s, back
after SIGCONT) with what the issue also asks: moves to the hung target are refused,
calls to it do not hang the host, and a target hung *during* a move (the process,
loop and simulated stage all frozen) comes back and finishes or holds the move. Both
tests run on one real-time target + host of the module, online, idle and ACTIVE before
each (a SIGSTOP ends with a SIGCONT; no process is killed), once per target layout:
with ``--loop-process`` the hung target is both of its processes, the service and the
loop process, frozen and resumed together.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator

import httpx
import pytest

from host.http_client import HostClient
from host.stack import LocalStack
from tests._loop_procs import LAYOUT_ARGS
from tests.host.conftest import TOKEN, kill_stack, start_stack
from tests.reliability.conftest import SLOW_MOVE, move_ended, run_entry, wait_for

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _online(c: HostClient) -> bool:
    return c.targets()[0]["online"]


@pytest.fixture(scope="module", params=["single", "split"])
def module_stack(request, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    """One real-time target + host per layout (neither test kills a process)."""
    s = start_stack(tmp_path_factory.mktemp("hung"), target_args=LAYOUT_ARGS[request.param])
    yield s
    kill_stack(s)


def _target_pids(stack: LocalStack, status: dict) -> list[int]:
    """The target's processes: the service, and its loop process if it has one."""
    loop = status.get("loop_process") or {}
    return [stack._procs["target"].pid] + ([loop["pid"]] if loop.get("pid") else [])


def _signal_all(pids: list[int], sig: int) -> None:
    for pid in pids:
        os.kill(pid, sig)


@pytest.fixture
def rstack(module_stack: LocalStack) -> LocalStack:
    """The module's stack as a new one: online, no move, ACTIVE (a move the test
    before failed may have left the host watchdog's fault)."""
    with HostClient(module_stack.base_url, TOKEN) as c:
        wait_for(lambda: _online(c), 30.0, 0.1)
        wait_for(lambda: c.status().get("move") is None, 30.0, 0.1)
        if c.status()["state"] == "FAULT":
            c.reset()
        assert c.status()["state"] == "ACTIVE"
    return module_stack


def test_hung_target_is_refused_moves_and_does_not_hang_the_host(rstack):
    proc = rstack._procs["target"]
    with HostClient(rstack.base_url, TOKEN) as c:
        pos = c.status()["position_m"]
        proc.send_signal(signal.SIGSTOP)
        try:
            assert wait_for(lambda: not _online(c), 2.0) <= 2.0
            t0 = time.monotonic()
            r = httpx.post(
                f"{rstack.base_url}/moves", json={"position_m": pos + 0.05}, headers=AUTH
            )
            assert r.status_code == 409 and "offline" in r.json()["detail"]["message"], r.text
            # A call that needs the target answers at once (offline) or within the
            # command timeout (5 s), never hangs.
            r = httpx.get(f"{rstack.base_url}/status", timeout=15.0)
            assert r.status_code in (409, 504), r.text
            assert time.monotonic() - t0 < 7.0
            assert httpx.get(f"{rstack.base_url}/health").status_code == 200
        finally:
            proc.send_signal(signal.SIGCONT)
        wait_for(lambda: _online(c), 10.0, 0.05)
        done = c.move(pos + 0.05, velocity_m_s=1.0, dwell_s=0.2)
        assert done["state"] == "done" and done["run_stored"], done


def test_target_hung_during_a_move_resumes_without_a_burst(rstack):
    """Frozen 3 s mid-move: the host fails the move (offline); after SIGCONT the loop
    skips the missed ticks (no catch-up burst), the move runs out, the run is complete
    and the host pulls it when the target is back online."""
    from tests.reliability.conftest import close_observer, observe

    obs = observe(rstack)
    try:
        with HostClient(rstack.base_url, TOKEN) as c:
            start = c.status()["position_m"]
            mv = c.start_move(start + 0.5, **SLOW_MOVE)
            wait_for(lambda: obs.status().get("move") is not None, 5.0)
            time.sleep(0.5)
            st = obs.status()
            before = st["timing"]
            pids = _target_pids(rstack, st)
            try:
                _signal_all(pids, signal.SIGSTOP)
                time.sleep(3.0)
            finally:
                _signal_all(pids, signal.SIGCONT)
            time.sleep(0.3)
            after = obs.status()["timing"]
            # The missed ticks are skipped and counted as overruns, not replayed: a
            # catch-up burst would add ~3000 ticks at once; awake ~0.3 s adds ~300.
            assert after["ticks"] - before["ticks"] < 800, (before, after)
            assert after["overruns"] > before["overruns"]
            rec = c.wait_move(mv["id"], timeout_s=15.0)
            assert rec["state"] in ("failed", "done"), rec
            st = obs.wait_status(lambda s: move_ended(s, mv["run_id"]), 20.0)
            # Host watchdog (stop after 1 s) or the move ran out: either way safe.
            assert st["last_move"]["state"] in ("done", "aborted"), st["last_move"]
            if st["last_move"]["state"] == "aborted":
                assert st["state"] == "FAULT" and not st["amp_enabled"]
            entry = run_entry(obs, mv["run_id"])
            assert entry and entry["complete"] and entry["sha256"], entry
            wait_for(lambda: _online(c), 10.0, 0.1)
            try:
                wait_for(lambda: mv["run_id"] in [r["run_id"] for r in c.runs_list()], 30.0, 0.2)
            except AssertionError as err:
                host_log = (rstack.config.data_dir / "logs" / "host.log").read_text()[-2000:]
                raise AssertionError(
                    f"run not pulled: target lists {run_entry(obs, mv['run_id'])}, host move "
                    f"{c.get_move(mv['id'])}, host log: {host_log}"
                ) from err
    finally:
        close_observer(obs)
