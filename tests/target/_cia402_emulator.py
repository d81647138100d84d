"""The CiA 402 drive emulator as a subprocess for tests (python -m target.cia402_sim).

A real second process on loopback: the tests' target talks to it over python-can's
socketcand interface; faults are injected on its control port.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).parents[2]


class Emulator:
    """A running emulator: its ports, fault injection and status, stop/kill."""

    def __init__(self, node_id: int = 1, modes: str = "cst,csv") -> None:
        args = ["--port", "0", "--node-id", str(node_id), "--modes", modes]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "target.cia402_sim", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        line = self.proc.stdout.readline()
        if "ready" not in line:
            self.proc.kill()
            raise RuntimeError(f"emulator did not start: {line!r} {self.proc.stderr.read()}")
        info = json.loads(line.split(" ", 2)[2])
        self.port = info["port"]
        self.control_port = info["control_port"]
        self.node_id = node_id

    def options(self, **extra: Any) -> dict:
        """cia402 driver_options reaching this emulator."""
        return {
            "node_id": self.node_id,
            "interface": "socketcand",
            "channel": "can0",
            "bus_options": {"host": "127.0.0.1", "port": self.port},
            **extra,
        }

    def command(self, **cmd: Any) -> dict:
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=5) as c:
            f = c.makefile("rw")
            f.write(json.dumps(cmd) + "\n")
            f.flush()
            return json.loads(f.readline())

    def status(self) -> dict:
        return self.command(cmd="status")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(5)

    def stop(self) -> str:
        """SIGTERM and wait; returns its stdout (the stats line)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                out, _ = self.proc.communicate(timeout=10)
                return out
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return ""
