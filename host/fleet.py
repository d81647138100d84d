"""A routed site on loopback: one Zenoh router, N simulated targets, one host.

Every part is its own process: ``python -m host.router`` (router mode),
``python -m target --connect <router>`` per stage and ``python -m host
--zenoh <router>``, the targets and the host as Zenoh *clients* of the router
(``deploy/zenoh/client.json5``), listening on no endpoint of their own: every
sample and query crosses the router, as on a site where stages sit on other
machines. (Peers without a listen endpoint are not routed between by a router;
peers with one would find each other by gossip and bypass it.) Used by the fleet
tests and ``bench/bench_fleet.py``; :class:`host.stack.LocalStack` is the
one-stage, peer-to-peer counterpart.
"""

from __future__ import annotations

import secrets
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from common.errors import LsctlTimeoutError, StateError
from host.http_client import tls_context
from host.stack import free_port, reap, spawn_module

__all__ = ["CLIENT_CONFIG", "FleetConfig", "LocalFleet"]

#: Zenoh config of the targets and the host (as deploy/zenoh/client.json5).
CLIENT_CONFIG = """{
  mode: "client",
  connect: { timeout_ms: -1, exit_on_failure: false,
             retry: { period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2 } },
}
"""


@dataclass
class FleetConfig:
    """What to start.

    Parameters
    ----------
    data_dir : Path
        Root of ``targets/<id>/``, ``host/`` and ``logs/``.
    stage_ids : list of str
        One simulated target per id.
    virtual_clock : bool
        Targets tick as fast as the CPU allows during moves (tests); False: real
        time at ``rate_hz``.
    token : str or None
        The host's bearer token; a random one when None.
    target_args, host_args : list of str
        Extra flags for every target / the host.
    """

    data_dir: Path
    stage_ids: list[str] = field(default_factory=lambda: ["stage1", "stage2", "stage3"])
    virtual_clock: bool = True
    token: str | None = None
    target_args: list[str] = field(default_factory=list)
    host_args: list[str] = field(default_factory=list)


class LocalFleet:
    """Start router, targets and host; wait until the host lists every target online.

    Use as a context manager. :attr:`base_url`, :attr:`token` reach the host;
    :attr:`router_endpoint` is where everything connects.
    """

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.http_port = free_port()
        self.router_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.token = config.token or secrets.token_urlsafe(24)
        self.base_url = f"http://127.0.0.1:{self.http_port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []
        self._killed: set[str] = set()  # stopped on purpose: not an error

    @property
    def log_dir(self) -> Path:
        """Where each process's output goes (``<name>.log``)."""
        return Path(self.config.data_dir) / "logs"

    def target_dir(self, stage_id: str) -> Path:
        """The data directory of one target (its runs are under ``runs/``)."""
        return Path(self.config.data_dir) / "targets" / stage_id

    @property
    def host_dir(self) -> Path:
        """The host's data directory (registry, run store)."""
        return Path(self.config.data_dir) / "host"

    def _spawn(self, name: str, module: str, args: list[str]) -> subprocess.Popen:
        proc, log = spawn_module(module, args, self.log_dir / f"{name}.log", self.token)
        self._logs.append(log)  # closed in stop()
        self.procs[name] = proc
        return proc

    @property
    def client_config(self) -> Path:
        """The Zenoh client config file the targets and the host start from."""
        path = Path(self.config.data_dir) / "zenoh-client.json5"
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(CLIENT_CONFIG)
        return path

    def start_router(self) -> None:
        """Start the router (``python -m host.router``)."""
        self._spawn("router", "host.router", ["--listen", self.router_endpoint])

    def start_target(self, stage_id: str) -> None:
        """Start (or restart) one simulated target, connected to the router only."""
        args = [
            "--driver", "sim",
            "--stage-id", stage_id,
            "--zenoh", "",  # no listen endpoint: reachable through the router only
            "--connect", self.router_endpoint,
            "--zenoh-config", str(self.client_config),
            "--data-dir", str(self.target_dir(stage_id)),
        ]  # fmt: skip
        if self.config.virtual_clock:
            args.append("--virtual-clock")
        self._spawn(f"target-{stage_id}", "target", args + list(self.config.target_args))

    def start_host(self) -> None:
        """Start the host, connected to the router."""
        args = [
            "--port", str(self.http_port),
            "--zenoh", self.router_endpoint,
            "--zenoh-config", str(self.client_config),
            "--data-dir", str(self.host_dir),
        ]  # fmt: skip
        self._spawn("host", "host", args + list(self.config.host_args))

    def start(self, timeout_s: float = 60.0, stagger_s: float = 0.0) -> LocalFleet:
        """Router, host, then the targets (``stagger_s`` apart); wait for all online.

        Many Python processes importing numpy, scipy and zenoh at once contend for
        the CPU: stagger them on a small machine (the bench starts 32).
        """
        self.start_router()
        self._wait_listening(timeout_s)
        self.start_host()
        for stage_id in self.config.stage_ids:
            self.start_target(stage_id)
            if stagger_s > 0:
                time.sleep(stagger_s)
        self.wait_online(self.config.stage_ids, timeout_s)
        return self

    def _wait_listening(self, timeout_s: float) -> None:
        import socket

        host, port = self.router_endpoint.removeprefix("tcp/").rsplit(":", 1)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._check_alive()
            with socket.socket() as sock:
                if sock.connect_ex((host, int(port))) == 0:
                    return
            time.sleep(0.05)
        raise LsctlTimeoutError(f"router not listening on {self.router_endpoint}")

    def _check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None and name not in self._killed:
                raise StateError(
                    f"{name} exited with {proc.returncode}; see {self.log_dir / (name + '.log')}"
                )

    def targets(self) -> dict[str, dict]:
        """``GET /targets`` by id."""
        reply = httpx.get(f"{self.base_url}/targets", timeout=2.0, verify=tls_context())
        reply.raise_for_status()
        return {t["id"]: t for t in reply.json()["targets"]}

    def wait_online(self, stage_ids: list[str], timeout_s: float = 60.0, online: bool = True):
        """Block until every id in ``stage_ids`` shows ``online`` (or offline) on the host.

        Raises
        ------
        StateError
            A process exited that should not have (its log is named).
        LsctlTimeoutError
            Not so within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        seen: dict[str, dict] = {}
        while time.monotonic() < deadline:
            self._check_alive()
            try:
                seen = self.targets()
                if all(seen.get(s, {}).get("online", False) == online for s in stage_ids):
                    return seen
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise LsctlTimeoutError(
            f"targets {stage_ids} not {'online' if online else 'offline'} within "
            f"{timeout_s} s: {seen}"
        )

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one process (``target-<id>``, ``host``, ``router``) and reap it."""
        proc = self.procs.get(name)
        if proc is not None and proc.poll() is None:
            self._killed.add(name)
            proc.send_signal(sig)
            proc.wait(timeout=10)

    def stop(self) -> None:
        """Host, targets, then router: SIGINT, SIGKILL after 5 s. Idempotent."""
        order = ["host"] + [n for n in self.procs if n.startswith("target-")] + ["router"]
        for name in order:
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for name in order:
            proc = self.procs.get(name)
            if proc is not None:
                reap(proc)
        for log in self._logs:
            log.close()
        self._logs.clear()

    def __enter__(self) -> LocalFleet:
        if self.procs:  # started already (start() with its own timeouts)
            return self
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()
