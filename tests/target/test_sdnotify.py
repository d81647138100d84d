"""systemd notify protocol of the target (target.sdnotify): READY=1, watchdog pings.

A Unix datagram socket in the test stands in for systemd's NOTIFY_SOCKET (what
``sd_notify(3)`` sends to: one datagram of ``KEY=value`` lines). A real target
process started with ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` must say READY=1
once serving, then WATCHDOG=1 about every half interval; SIGSTOPped (a hung
loop) it must fall silent, which is what makes systemd restart it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from host.stack import free_port
from target.sdnotify import Watchdog, notify, watchdog_interval_s


@pytest.fixture
def notify_socket(tmp_path: Path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.1)
    yield sock, str(path)
    sock.close()


def _read(sock: socket.socket, duration_s: float) -> list[tuple[float, str]]:
    out, end = [], time.monotonic() + duration_s
    while time.monotonic() < end:
        try:
            out.append((time.monotonic(), sock.recv(4096).decode()))
        except TimeoutError:
            continue
    return out


def test_notify_and_interval_from_environment(notify_socket):
    sock, path = notify_socket
    assert notify("READY=1", {"NOTIFY_SOCKET": path})
    assert sock.recv(100) == b"READY=1"
    assert not notify("READY=1", {})  # outside systemd: nothing sent, no error
    assert not notify("READY=1", {"NOTIFY_SOCKET": "/nonexistent/sock"})
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000"}) == pytest.approx(5.0)
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({}) is None


def test_watchdog_pings_only_while_progress_changes(notify_socket):
    sock, path = notify_socket
    counter = [0]

    def progress() -> int:
        return counter[0]

    wd = Watchdog(progress, interval_s=0.1, env={"NOTIFY_SOCKET": path}).start()
    try:
        for _ in range(6):  # advancing: a ping every 50 ms
            counter[0] += 1
            time.sleep(0.05)
        advancing = wd.pings
        time.sleep(0.3)  # stuck: no more pings (at most the one already due)
        stuck = wd.pings - advancing
    finally:
        wd.stop()
    assert advancing >= 3
    assert stuck <= 1
    assert {m for _, m in _read(sock, 0.1)} == {"WATCHDOG=1"}


@pytest.mark.slow
def test_target_process_ready_then_pings_then_silent_when_hung(notify_socket, tmp_path: Path):
    sock, path = notify_socket
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}
    env.pop("WATCHDOG_PID", None)
    args = [sys.executable, "-m", "target", "--stage-id", "wd1", "--data-dir", str(tmp_path)]
    args += ["--zenoh", f"tcp/127.0.0.1:{free_port()}"]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        msgs = _read(sock, 8.0)
        assert msgs, "no notification within 8 s"
        texts = [m for _, m in msgs]
        ready = next(i for i, m in enumerate(texts) if m.startswith("READY=1"))
        pings = [t for t, m in msgs[ready:] if m == "WATCHDOG=1"]
        assert len(pings) >= 3, texts
        proc.send_signal(signal.SIGSTOP)  # a hung loop
        _read(sock, 0.3)  # a ping already on its way
        assert _read(sock, 1.0) == []
        proc.send_signal(signal.SIGCONT)
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.send_signal(signal.SIGINT)
        try:
            stopping = [m for _, m in _read(sock, 3.0)]
            proc.wait(timeout=10)
        finally:
            proc.kill()
    assert "STOPPING=1" in stopping
