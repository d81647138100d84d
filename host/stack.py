"""A simulated target and the host on loopback, as separate processes.

Used by ``lsctl up`` (until Ctrl-C), ``lsctl demo`` and the tests. The target is
started as ``python -m target`` and the host as ``python -m host``, so this
module never imports the target package.
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import httpx

from common.errors import LsctlTimeoutError, StateError
from host.http_client import tls_context

__all__ = ["LocalStack", "StackConfig", "free_port", "reap", "spawn_module"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class StackConfig:
    """What to start.

    Parameters
    ----------
    data_dir : Path
        Root of the run directories (``target/``, ``host/``) and logs (``logs/``).
    http_port : int
        Host HTTP port on 127.0.0.1; 0 picks a free one.
    zenoh_port : int
        Port the target listens on (``tcp/127.0.0.1:<port>``); 0 picks a free one.
    stage_id : str
        Id of the simulated stage.
    virtual_clock : bool
        Run the target on its virtual clock (as fast as the CPU allows during moves).
    token : str or None
        Bearer token for mutating calls; a random one when None.
    """

    data_dir: Path
    http_port: int = 0
    zenoh_port: int = 0
    stage_id: str = "sim1"
    virtual_clock: bool = False
    token: str | None = None
    target_args: list[str] = field(default_factory=list)
    host_args: list[str] = field(default_factory=list)


class LocalStack:
    """Start a sim target and the host, wait until the host sees the target, stop both.

    Use as a context manager; :attr:`base_url` and :attr:`token` reach the host.
    """

    def __init__(self, config: StackConfig) -> None:
        self.config = config
        self.http_port = config.http_port or free_port()
        self.zenoh_port = config.zenoh_port or free_port()
        self.token = config.token or os.environ.get("LSCTL_TOKEN") or secrets.token_urlsafe(24)
        self.base_url = f"http://127.0.0.1:{self.http_port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self._procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        log_path = Path(self.config.data_dir) / "logs" / f"{name}.log"
        proc, log = spawn_module(name, args, log_path, self.token)
        self._logs.append(log)  # closed in stop()
        self._procs[name] = proc
        return proc

    def start_target(self) -> None:
        """Start (or restart) the simulated target process."""
        cfg = self.config
        args = [
            "--driver",
            "sim",
            "--stage-id",
            cfg.stage_id,
            "--zenoh",
            self.zenoh_endpoint,
            "--data-dir",
            str(Path(cfg.data_dir) / "target"),
        ]
        if cfg.virtual_clock:
            args.append("--virtual-clock")
        self._spawn("target", args + list(cfg.target_args))

    def start_host(self) -> None:
        """Start (or restart) the host process."""
        cfg = self.config
        args = [
            "--port",
            str(self.http_port),
            "--zenoh",
            self.zenoh_endpoint,
            "--data-dir",
            str(Path(cfg.data_dir) / "host"),
        ]
        self._spawn("host", args + list(cfg.host_args))

    def start(self, timeout_s: float = 30.0, attempts: int = 3) -> LocalStack:
        """Start both processes and wait until the host lists the target online.

        A process that exits during start-up (most often: a port picked free was
        taken by someone else before it was bound) is retried on new free ports,
        ``attempts`` times in all, unless the ports were given explicitly.
        """
        for attempt in range(attempts):
            try:
                self.start_target()
                self.start_host()
                self.wait_ready(timeout_s)
                return self
            except StateError:
                self.stop()
                explicit = self.config.http_port or self.config.zenoh_port
                if explicit or attempt == attempts - 1:
                    raise
                self._repick_ports()
            except BaseException:  # not ready in time, Ctrl-C: leave no process behind
                self.stop()
                raise
        raise AssertionError("unreachable")  # pragma: no cover

    def _repick_ports(self) -> None:
        self.http_port = free_port()
        self.zenoh_port = free_port()
        self.base_url = f"http://127.0.0.1:{self.http_port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Block until ``GET /targets`` shows the stage online.

        Raises
        ------
        StateError
            A process exited (its log file is named).
        LsctlTimeoutError
            Not ready within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for name, proc in self._procs.items():
                if proc.poll() is not None:
                    log = Path(self.config.data_dir) / "logs" / f"{name}.log"
                    raise StateError(f"{name} process exited with {proc.returncode}; see {log}")
            try:
                reply = httpx.get(f"{self.base_url}/targets", timeout=1.0, verify=tls_context())
                if reply.status_code == 200 and _online(reply.json(), self.config.stage_id):
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise LsctlTimeoutError(
            f"target {self.config.stage_id!r} not online at {self.base_url} within {timeout_s} s"
        )

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one process (``"target"`` or ``"host"``) and reap it."""
        proc = self._procs.get(name)
        if proc is not None and proc.poll() is None:
            proc.send_signal(sig)
            if sig in (signal.SIGKILL, signal.SIGTERM, signal.SIGINT):
                proc.wait(timeout=10)

    def stop(self) -> None:
        """Stop the host, then the target (SIGINT, then SIGKILL after 5 s). Idempotent."""
        for name in ("host", "target"):
            proc = self._procs.get(name)
            if proc is None or proc.poll() is not None:
                continue
            proc.send_signal(signal.SIGINT)
            reap(proc)
        for log in self._logs:
            log.close()
        self._logs.clear()

    def __enter__(self) -> LocalStack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def spawn_module(
    module: str, args: list[str], log_path: Path, token: str
) -> tuple[subprocess.Popen, BinaryIO]:
    """Start ``python -m module *args`` for a local stack or fleet.

    The child gets the bearer token in ``LSCTL_TOKEN``, unbuffered output appended to
    ``log_path`` (its folder made if missing), no stdin, and a session of its own, so a
    Ctrl-C in the terminal reaches the caller only, which stops the children in order.

    Parameters
    ----------
    module : str
        Module to run (``target``, ``host``, ``host.router``).
    args : list of str
        Its command-line arguments.
    log_path : Path
        File the child's stdout and stderr are appended to.
    token : str
        The host's bearer token.

    Returns
    -------
    tuple of (subprocess.Popen, file)
        The child and its open log file, which the caller closes once the child ended.
    """
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "ab")  # noqa: SIM115 - returned, the caller closes it
    env = {**os.environ, "LSCTL_TOKEN": token, "PYTHONUNBUFFERED": "1"}
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
    except BaseException:
        log.close()
        raise
    return proc, log


def reap(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Wait for a process asked to stop; SIGKILL it after ``timeout_s`` [s]."""
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)


def _online(targets: object, stage_id: str) -> bool:
    items = targets.get("targets", []) if isinstance(targets, dict) else targets
    if not isinstance(items, list):
        return False
    for item in items:
        if isinstance(item, dict) and item.get("id", item.get("stage_id")) == stage_id:
            return bool(item.get("online", False))
    return False
