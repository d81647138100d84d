"""Fixtures of the target tests: a real target process on a free loopback port and a
Zenoh client session in the pytest process (multicast scouting off)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from common.wire import (
    alive_key,
    cmd_key,
    decode_batch,
    decode_reply,
    decode_status,
    encode_json,
    host_alive_key,
    status_key,
    telemetry_key,
)
from common.zenoh_config import zenoh_config
from tests._loop_procs import kill_loop_processes
from tests._spin import no_spin_args

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_config(connect: str):
    return zenoh_config(listen=[], connect=[connect])


@dataclass
class Telemetry:
    """Every telemetry sample a subscriber received, in arrival order."""

    batches: list[np.ndarray] = field(default_factory=list)
    arrival_s: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample) -> None:
        arr = decode_batch(sample.payload.to_bytes()).copy()
        with self.lock:
            self.batches.append(arr)
            self.arrival_s.append(time.monotonic())

    def samples(self) -> np.ndarray:
        with self.lock:
            if not self.batches:
                from common.wire import SAMPLE_DTYPE

                return np.zeros(0, dtype=SAMPLE_DTYPE)
            return np.concatenate(self.batches)


class TargetClient:
    """Commands, status and telemetry of one target over a Zenoh session."""

    def __init__(self, session, stage_id: str) -> None:
        self.session = session
        self.stage_id = stage_id
        self._decls: list = []

    def call(self, verb: str, payload: dict | bytes | None = None, timeout_s: float = 20.0):
        """Send one command; return its result or raise the lsctl error it answered."""
        body = payload if isinstance(payload, bytes) else encode_json(payload or {})
        replies = self.session.get(cmd_key(self.stage_id, verb), payload=body, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return decode_reply(reply.ok.payload.to_bytes())
            raise AssertionError(f"error reply: {reply.err.payload.to_bytes()!r}")
        raise TimeoutError(f"no reply to {verb} within {timeout_s} s")

    def status(self) -> dict:
        return self.call("status")

    def wait_status(self, predicate, timeout_s: float = 30.0, poll_s: float = 0.05) -> dict:
        """Poll status until ``predicate(status)`` holds; return that status."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if predicate(st):
                return st
            if time.monotonic() > deadline:
                raise TimeoutError(f"status never satisfied the condition; last: {st}")
            time.sleep(poll_s)

    def wait_move(self, move_id: str, timeout_s: float = 60.0) -> dict:
        """Wait until ``move_id`` has ended; return ``last_move``."""
        st = self.wait_status(
            lambda s: (
                (s.get("last_move") or {}).get("move_id") == move_id
                and s.get("move") is None
                and not s["run_busy"]
            ),
            timeout_s,
        )
        return st["last_move"]

    def subscribe_telemetry(self) -> Telemetry:
        tel = Telemetry()
        self._decls.append(
            self.session.declare_subscriber(telemetry_key(self.stage_id), tel.on_sample)
        )
        return tel

    def subscribe_status(self) -> list[dict]:
        got: list[dict] = []
        self._decls.append(
            self.session.declare_subscriber(
                status_key(self.stage_id),
                lambda s: got.append(decode_status(s.payload.to_bytes())),
            )
        )
        return got

    def declare_host(self, host_id: str):
        """A host liveliness token; undeclare it to make the host disappear."""
        return self.session.liveliness().declare_token(host_alive_key(host_id))

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()
        self._decls.clear()


@dataclass
class TargetProcess:
    proc: subprocess.Popen
    endpoint: str
    stage_id: str
    data_dir: Path
    log_path: Path

    @property
    def run_dir(self) -> Path:
        return self.data_dir / "runs"

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""


def start_target_process(
    data_dir: Path,
    *,
    virtual: bool = True,
    stage_id: str = "t1",
    extra: list[str] | None = None,
    timeout_s: float = 30.0,
) -> TargetProcess:
    """Start ``python -m target`` on a free loopback port; wait for its ready line. A
    real-time target of a test that does not time it does not spin (tests/_spin.py)."""
    extra = no_spin_args(data_dir, extra or [], virtual)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    args = [
        sys.executable,
        "-m",
        "target",
        "--stage-id",
        stage_id,
        "--zenoh",
        endpoint,
        "--data-dir",
        str(data_dir),
        *(["--virtual-clock"] if virtual else []),
        *(extra or []),
    ]
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "target.log"
    log = open(log_path, "w")  # noqa: SIM115 - closed by the child's exit
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
    deadline = time.monotonic() + timeout_s
    while True:
        line = proc.stdout.readline()
        if line.startswith("lsctl-target ready"):
            break
        if not line and proc.poll() is not None:
            raise RuntimeError(f"target exited ({proc.returncode}): {log_path.read_text()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"target not ready within {timeout_s} s: {log_path.read_text()}")
    return TargetProcess(proc, endpoint, stage_id, data_dir, log_path)


def wait_alive(session, stage_id: str, timeout_s: float = 10.0) -> None:
    """Block until the target's liveliness token is visible to ``session``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.liveliness().get(alive_key(stage_id), timeout=1.0):
            if reply.ok is not None:
                return
        time.sleep(0.05)
    raise TimeoutError(f"liveliness token of {stage_id!r} not seen within {timeout_s} s")


@contextlib.contextmanager
def target_pool(root: Path) -> Iterator:
    """``factory(virtual=True, extra=[...]) -> (TargetProcess, TargetClient)`` under
    ``root``; every target it started is stopped on exit."""
    import zenoh

    started: list[tuple[TargetProcess, object, TargetClient]] = []

    def factory(virtual: bool = True, extra: list[str] | None = None, name: str = "t1"):
        tp = start_target_process(root / name, virtual=virtual, stage_id=name, extra=extra)
        session = zenoh.open(client_config(tp.endpoint))
        client = TargetClient(session, tp.stage_id)
        started.append((tp, session, client))
        wait_alive(session, tp.stage_id)
        return tp, client

    try:
        yield factory
    finally:
        for tp, session, client in started:
            client.close()
            session.close()
            tp.kill(signal.SIGTERM)
        kill_loop_processes(root)  # those of targets the test killed outright


@pytest.fixture
def target_factory(tmp_path) -> Iterator:
    """``factory(virtual=True, extra=[...]) -> (TargetProcess, TargetClient)``; killed after."""
    with target_pool(tmp_path) as factory:
        yield factory


@pytest.fixture
def target(target_factory):
    """A virtual-clock sim target and a client."""
    return target_factory()


@pytest.fixture(scope="module")
def module_target(tmp_path_factory) -> Iterator:
    """One virtual-clock sim target for the module's tests that need no fresh one (no
    tick count, event list or position read from its start); ``shared_target`` puts it
    back to its start-up deployment, ACTIVE and idle, before each test."""
    with target_pool(tmp_path_factory.mktemp("shared")) as factory:
        tp, client = factory()
        yield tp, client, client.status()["active"]


def reset_target(client: TargetClient, startup_active: dict, home_m: float | None = None) -> None:
    """Stop a move, clear a fault and redeploy the start-up files (seed PD, default
    limits, no shaper); fail unless the target reports that deployment again. With
    ``home_m`` [m], then move the stage there (1 m/s, no dwell), so a test's move starts
    where it would on a new target."""
    from target.deployment import DEFAULT_CONTROLLER, DEFAULT_LIMITS

    st = client.status()
    if st["move"] is not None or st["run_busy"]:
        client.call("stop")
        st = client.wait_status(lambda s: s["move"] is None and not s["run_busy"])
    if st["state"] == "FAULT":
        client.call("reset")
    client.call(
        "deploy",
        {
            "controller": DEFAULT_CONTROLLER.model_dump(mode="json"),
            "limits": DEFAULT_LIMITS.model_dump(mode="json"),
            "clear_shaper": True,
        },
    )
    st = client.status()
    assert st["state"] == "ACTIVE" and st["active"] == startup_active, st
    if home_m is not None and st["hold_m"] != home_m:
        move_id = f"home{time.monotonic_ns()}"
        client.call("move", {"move_id": move_id, "position_m": home_m, "dwell_s": 0.0})
        assert client.wait_move(move_id)["state"] == "done"
        assert client.status()["hold_m"] == home_m


@pytest.fixture
def shared_target(module_target):
    """``(TargetProcess, TargetClient)`` of the module's target, reset for this test."""
    tp, client, startup_active = module_target
    reset_target(client, startup_active)
    yield tp, client
    client.close()  # the test's subscriptions


def example_docs(*names: str) -> dict:
    """The ``DeployCommand`` fields of example files: ``{"controller": {...}, ...}``."""
    import yaml

    out = {}
    for name in names:
        doc = yaml.safe_load((EXAMPLES / name).read_text())
        out[doc["kind"]] = doc
    return out


# --------------------------------------------------------------------------- in-process loop

RATE_HZ = 1000.0


def load_example(name: str):
    from common.schemas import load_document

    return load_document((EXAMPLES / name).read_text())


def plan_move(loop, **fields):
    """A :class:`MoveStart` for ``loop`` (as the service builds one)."""
    from common.profiles import make_profile
    from common.schemas import MoveCommand
    from target.loop import MoveStart

    fields.setdefault("move_id", "m1")
    fields.setdefault("position_m", 1.0)
    cmd = MoveCommand(**fields)
    profile = make_profile(cmd, loop.hold_m, loop.active.limits_file)
    return MoveStart(cmd, f"run-{cmd.move_id}", profile, loop.hold_m, {}, loop.hold_generation)


def run_ticks(loop, n: int | None = None, *, until_idle: bool = True) -> None:
    """Tick ``loop`` ``n`` times, or until it is idle (virtual clock, no threads)."""
    count = 0
    while (n is None or count < n) and (not until_idle or n is not None or loop.busy()):
        loop.clock.wait_next()
        loop.tick(0.0)
        loop.consumed = loop.written
        count += 1


def loop_samples(loop):
    return loop.read_samples(0, loop.written)


def loop_events(loop) -> list:
    out = []
    while not loop.events.empty():
        out.append(loop.events.get_nowait())
    return out


@pytest.fixture
def sim_loop():
    """``factory(shaper=None, limits=None, plant=None) -> Loop`` on the sim stage, ACTIVE."""
    from common.schemas import DeployCommand
    from target.clock import VirtualClock
    from target.deployment import build_active, default_active
    from target.drivers import get_driver
    from target.loop import Loop

    made = []

    def factory(*, shaper=None, limits=None, plant=None):
        driver = get_driver("sim", plant=plant) if plant is not None else get_driver("sim")
        driver.open(RATE_HZ)
        active = default_active(RATE_HZ, plant)
        if shaper is not None or limits is not None:
            active = build_active(active, DeployCommand(shaper=shaper, limits=limits), RATE_HZ)
        loop = Loop(driver, VirtualClock(1.0 / RATE_HZ), active, stage_id="u", rate_hz=RATE_HZ)
        loop.configure()
        loop.activate()
        made.append(loop)
        return loop

    yield factory
    for loop in made:
        loop.driver.close()


# --------------------------------------------------------------------------- run files


def read_run(path: Path) -> tuple[np.ndarray, list[dict], dict[str, str], int]:
    """Samples (``/batch``), events, ``lsctl.run`` metadata and ``/samples`` count of a run."""
    from mcap.reader import make_reader

    from common.wire import SAMPLE_DTYPE

    batches, events, n_json = [], [], 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {}
        for record in reader.iter_metadata():
            if record.name == "lsctl.run":
                meta = dict(record.metadata)
        for _schema, channel, message in reader.iter_messages():
            if channel.topic == "/batch":
                batches.append(decode_batch(message.data))
            elif channel.topic == "/events":
                events.append(json.loads(message.data))
            elif channel.topic == "/samples":
                n_json += 1
    samples = np.concatenate(batches) if batches else np.zeros(0, SAMPLE_DTYPE)
    return samples, events, meta, n_json


def fetch_run(client: TargetClient, run_id: str, out: Path, chunk: int = 256 * 1024) -> Path:
    """Pull a run over ``lsctl/<id>/runs/<run_id>`` in chunks; verify its SHA-256."""
    import hashlib

    from common.wire import run_key

    listing = {r["run_id"]: r for r in client.call("runs")["runs"]}
    entry = listing[run_id]
    data = bytearray()
    while len(data) < entry["size_bytes"]:
        body = encode_json({"offset": len(data), "length": chunk})
        replies = list(client.session.get(run_key(client.stage_id, run_id), payload=body))
        assert replies and replies[0].ok is not None, replies[0].err.payload.to_bytes()
        part = replies[0].ok.payload.to_bytes()
        assert part, "empty chunk before the end"
        data += part
    assert hashlib.sha256(data).hexdigest() == entry["sha256"]
    out.write_bytes(bytes(data))
    return out
