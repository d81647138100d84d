"""``host.stack.spawn_module``: how the local stack and fleet start their processes."""

from __future__ import annotations

import sys

from host.stack import spawn_module

CHILD = """
import os, sys
print(os.environ["LSCTL_TOKEN"], sys.argv[1:], repr(sys.stdin.read()), os.getsid(0) == os.getpid())
"""


def test_spawn_module_logs_output_passes_token_and_detaches(tmp_path, monkeypatch):
    (tmp_path / "child_mod.py").write_text(CHILD)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    log_path = tmp_path / "logs" / "child.log"  # the folder does not exist yet
    proc, log = spawn_module("child_mod", ["--a", "1"], log_path, "tok-123")
    try:
        assert proc.wait(timeout=30) == 0
    finally:
        log.close()
    assert proc.args[:3] == [sys.executable, "-m", "child_mod"]
    # token in the environment, arguments passed, stdin at EOF, a session of its own
    assert log_path.read_text().split("\n")[0] == "tok-123 ['--a', '1'] '' True"


def test_spawn_module_appends_to_the_log(tmp_path, monkeypatch):
    (tmp_path / "child_mod.py").write_text(CHILD)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    log_path = tmp_path / "child.log"
    for _ in range(2):
        proc, log = spawn_module("child_mod", [], log_path, "t")
        proc.wait(timeout=30)
        log.close()
    assert log_path.read_text().count("t [] '' True") == 2
