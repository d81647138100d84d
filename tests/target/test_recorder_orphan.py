"""The recorder's child process never outlives its parent for long.

A real parent process (``python -c``) starts a :class:`RecorderProcess`, records a
run and stops reading the child's reports, so the report pipe fills up (shrunk to
one page, 4096 B, the least Linux allows, so that it fills within a second at the
child's ~20 reports a second); then the parent is killed with SIGKILL. The child
ignores SIGTERM by design, so nothing but its own watchdog can end it: it must
close the run with what it received and exit. Before the watchdog it blocked
for ever writing reports nobody read, holding the run directory's lock (a
restarted target then timed out waiting for it).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from target.runfiles.recorder_proc import lock_run_dir
from target.runfiles.store import RunIndex

REPO = Path(__file__).resolve().parents[2]

PARENT = r"""
import fcntl, json, os, signal, sys, time
import numpy as np
from pathlib import Path
from common.wire import SAMPLE_DTYPE
from target.runfiles.recorder_proc import RecorderProcess

if __name__ == "__main__":
    rp = RecorderProcess(Path(sys.argv[1]), fsync=False, report_thread=False)
    fcntl.fcntl(rp._status_q._reader.fileno(), fcntl.F_SETPIPE_SZ, 4096)
    rp.start_run("r-orphan", {"stage_id": "s"}, time_origin_ns=1_700_000_000_000_000_000)
    s = np.zeros(1000, SAMPLE_DTYPE)
    s["seq"] = np.arange(1000)
    s["t_s"] = s["seq"] * 1e-3
    rp.write(s)
    print(json.dumps({"child": rp._proc.pid}), flush=True)
    time.sleep(3.0)  # ~60 reports unread: several times the pipe's 4096 B
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")  # exited, not reaped
    except FileNotFoundError:
        return True


def test_a_killed_parents_recorder_child_closes_the_run_and_exits(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    run_dir = tmp_path / "runs"
    out = tmp_path / "parent.out"
    with open(out, "w") as f:  # a file, not a pipe: the child inherits it
        code = subprocess.call(
            [sys.executable, str(script), str(run_dir)], stdout=f, stderr=subprocess.STDOUT,
            timeout=60, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
        )  # fmt: skip
    text = out.read_text()
    assert code == -9, text
    child = json.loads(text.splitlines()[0])["child"]
    deadline = time.monotonic() + 10.0
    while not _gone(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(child), f"recorder child {child} outlived its killed parent"
    lock = lock_run_dir(run_dir, timeout_s=1.0)  # released: a restarted target goes on
    lock.close()
    assert RunIndex(run_dir).recover_incomplete() == []  # the child closed the run itself
    (entry,) = RunIndex(run_dir).list()
    assert entry["run_id"] == "r-orphan"
