"""Start a target process on a free loopback port and talk to it (bench helper).

The benchmarks measure the real thing: ``python -m target`` as its own process,
a Zenoh peer session here, multicast scouting off.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from common.wire import (
    SAMPLE_DTYPE,
    alive_key,
    cmd_key,
    decode_batch,
    decode_reply,
    decode_status,
    encode_json,
    status_key,
)

__all__ = ["Collector", "TargetSession", "target_session"]

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Collector:
    """Telemetry subscriber: samples and their arrival time (``time.monotonic``)."""

    def __init__(self) -> None:
        self.batches: list[np.ndarray] = []
        self.arrivals: list[float] = []
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        now = time.monotonic()
        arr = decode_batch(sample.payload.to_bytes()).copy()
        with self._lock:
            self.batches.append(arr)
            self.arrivals.append(now)

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """All samples so far and each sample's arrival time [s]; clears the buffer."""
        with self._lock:
            batches, arrivals = self.batches, self.arrivals
            self.batches, self.arrivals = [], []
        if not batches:
            return np.zeros(0, SAMPLE_DTYPE), np.zeros(0)
        at = np.concatenate([np.full(len(b), t) for b, t in zip(batches, arrivals, strict=True)])
        return np.concatenate(batches), at


class TargetSession:
    """A running target and a client session."""

    def __init__(self, proc: subprocess.Popen, session, stage_id: str) -> None:
        self.proc = proc
        self.session = session
        self.stage_id = stage_id

    def call(self, verb: str, payload: dict | None = None, timeout_s: float = 30.0) -> dict:
        replies = self.session.get(
            cmd_key(self.stage_id, verb), payload=encode_json(payload or {}), timeout=timeout_s
        )
        for reply in replies:
            return decode_reply(reply.ok.payload.to_bytes())
        raise TimeoutError(f"no reply to {verb}")

    def wait_move(self, move_id: str, timeout_s: float = 3600.0, poll_s: float = 0.1) -> dict:
        """Wait until ``move_id`` ended and its run file is closed.

        On the status the target publishes (at once when a run is closed, else
        every ``status_period_s``), as a host does; and asking every ``poll_s`` [s]
        in case a publication is missed.
        """

        def ended(st: dict) -> bool:
            last = st.get("last_move") or {}
            return last.get("move_id") == move_id and st["move"] is None and not st["run_busy"]

        published: queue.SimpleQueue = queue.SimpleQueue()
        sub = self.session.declare_subscriber(
            status_key(self.stage_id), lambda sample: published.put(sample.payload.to_bytes())
        )
        try:
            deadline = time.monotonic() + timeout_s
            next_ask = time.monotonic()
            while (now := time.monotonic()) < deadline:
                if now >= next_ask:
                    st = self.call("status")
                    if ended(st):
                        return st
                    next_ask = now + poll_s
                try:
                    st = decode_status(published.get(timeout=max(0.0, next_ask - now)))
                except queue.Empty:
                    continue
                if ended(st):
                    return st
        finally:
            sub.undeclare()
        raise TimeoutError(f"move {move_id} did not end")

    def subscribe(self, key: str, handler) -> object:
        return self.session.declare_subscriber(key, handler)


@contextlib.contextmanager
def target_session(
    *, virtual: bool, stage_id: str = "bench", extra: list[str] | None = None
) -> Iterator[TargetSession]:
    """A target process (sim stage) and a connected session; both closed after."""
    import zenoh

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="lsctl-bench-") as tmp:
        args = [sys.executable, "-m", "target", "--stage-id", stage_id, "--zenoh", endpoint,
                "--data-dir", tmp, *(["--virtual-clock"] if virtual else [])]  # fmt: skip
        args += extra or []
        log = open(Path(tmp) / "target.log", "w")  # noqa: SIM115 - closed below
        proc = subprocess.Popen(
            args, cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )  # fmt: skip
        try:
            while not proc.stdout.readline().startswith("lsctl-target ready"):
                if proc.poll() is not None:
                    raise RuntimeError((Path(tmp) / "target.log").read_text())
            conf = zenoh.Config()
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
            session = zenoh.open(conf)
            try:
                for _ in range(200):
                    if any(r.ok is not None for r in session.liveliness().get(alive_key(stage_id))):
                        break
                    time.sleep(0.05)
                yield TargetSession(proc, session, stage_id)
            finally:
                session.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()
