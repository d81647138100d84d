"""Fault matrix, storage: the target's run directory fills up during a move.

The target's data directory is a 128 KiB tmpfs (``mount -t tmpfs -o size=128k``, this
test needs root; skipped otherwise), so the recording of a 5 s move at 1 kHz runs
out of space part-way. Asserted: the move goes on and ends where commanded (the
loop never waits for the recorder), the condition is in the status (recorder
``ok`` false, the error named), the partial run is never offered as complete (no
SHA-256, not served, not pulled by the host), and the host reports the move's run
as not stored instead of hanging.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from common.wire import encode_json, run_key
from host.http_client import HostClient
from tests.host.conftest import TOKEN, kill_stack, start_stack
from tests.reliability.conftest import SLOW_MOVE, close_observer, move_ended, observe

pytestmark = pytest.mark.slow

#: "Arrived" [m]: the seed's PD holds a few mm off the goal against Coulomb friction.
ARRIVED_M = 5e-3


@pytest.fixture
def tiny_fs(tmp_path: Path):
    """A 128 KiB tmpfs at ``tmp_path / "tiny"``; unmounted after the test."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a tmpfs")
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    with contextlib.suppress(Exception):
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_run_directory_full_during_a_move(tmp_path, tiny_fs):
    stack = start_stack(tmp_path / "stack", target_args=["--data-dir", str(tiny_fs)])
    obs = observe(stack)
    try:
        with HostClient(stack.base_url, TOKEN) as c:
            st0 = c.status()
            assert st0["recorder"]["ok"], st0["recorder"]
            start = st0["position_m"]
            goal = start + 0.5
            mv = c.start_move(goal, **SLOW_MOVE)
            # The condition shows in the status (through the host) while the move goes on.
            st = obs.wait_status(lambda s: not s["recorder"]["ok"], 20.0, 0.05)
            assert st["state"] == "ACTIVE" and st["amp_enabled"], st
            err = st["recorder"]["error"]
            assert "space" in err.lower() or "errno 28" in err.lower(), err
            via_host = c.status()
            assert via_host["recorder"]["ok"] is False and via_host["recorder"]["error"], via_host
            # Control goes on: the move ends where it was sent, the stage is ACTIVE.
            st = obs.wait_status(lambda s: move_ended(s, mv["run_id"]), 20.0)
            assert st["last_move"]["state"] == "done", st["last_move"]
            assert abs(st["position_m"] - goal) < ARRIVED_M, (st["position_m"], goal)
            assert st["state"] == "ACTIVE" and st["fault"] in (None, {}), st
            # No partial run is offered as complete, nor served.
            listing = {r["run_id"]: r for r in obs.call("runs")["runs"]}
            entry = listing.get(mv["run_id"])
            assert entry is None or (not entry["complete"] and entry["sha256"] is None), entry
            body = encode_json({"offset": 0, "length": 64})
            got = list(obs.session.get(run_key(stack.config.stage_id, mv["run_id"]), payload=body))
            assert all(r.ok is None or r.ok.payload.to_bytes().startswith(b"{") for r in got), got
            # The host: the move is over, its run not stored, and nothing pulled.
            t_w = time.monotonic()
            rec = c.wait_move(mv["id"], timeout_s=30.0)
            # ... at once: the target says why the run is incomplete, nobody waits run_wait_s.
            assert time.monotonic() - t_w < 10.0, rec
            assert rec["state"] in ("done", "failed"), rec
            assert not rec.get("run_stored"), rec
            why = rec["run_error"].lower()
            assert "errno 28" in why or "space" in why, rec
            assert mv["run_id"] not in [r["run_id"] for r in c.runs_list()], c.runs_list()
            # Still commandable: a short move (its recording fails too) completes.
            again = c.move(goal - 0.05, velocity_m_s=1.0, dwell_s=0.6)
            assert again["state"] in ("done", "failed") and not again.get("run_stored"), again
            st = c.status()
            assert abs(st["position_m"] - (goal - 0.05)) < ARRIVED_M, (st, goal - 0.05)
    finally:
        close_observer(obs)
        kill_stack(stack)
