"""The zenoh-io driver against a real I/O-node process on loopback (two processes, real Zenoh).

References: the Driver contract (tests/target/test_drivers.py), and the
simulated stage itself: the node runs :class:`target.sim_plant.SimPlant`, so
the samples that cross the wire must equal a local SimPlant fed the same
commands, bit for bit.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from common.errors import LsctlTimeoutError, ValidationError
from common.lab_defaults import OUTPUT_LIMIT_V, SEED_PD_NUM
from common.wire import (
    IO_ENABLE,
    IO_STEP,
    IO_SYNC,
    decode_io_command,
    decode_io_sensors,
    encode_io_command,
    encode_io_sensors,
    io_command_key,
    io_sensors_key,
)
from target.drivers import get_driver
from target.drivers.zenoh_io import ZenohIODriver
from target.io_node import IONode
from target.sim_plant import SimPlant, default_plant
from tests._modules import run_module
from tests.target.test_drivers import DriverContract

ROOT = Path(__file__).parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_io_node(
    node_id: str, scheme: str = "tcp", extra: Sequence[str] = ()
) -> tuple[subprocess.Popen, str]:
    """A ``python -m target.io_node`` process listening on ``<scheme>/127.0.0.1:<port>``."""
    port = _free_port()
    endpoint = f"{scheme}/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "target.io_node",
            "--node-id",
            node_id,
            "--listen",
            endpoint,
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    line = proc.stdout.readline()  # blocks until "ready" (or the process dies)
    if "ready" not in line:
        proc.kill()
        raise RuntimeError(f"io node did not start: {line!r} {proc.stderr.read()}")
    return proc, endpoint


def stop_io_node(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def node():
    proc, endpoint = start_io_node("io-contract")
    yield endpoint
    stop_io_node(proc)


class TestZenohIODriver(DriverContract):
    simulated = False  # configure_run is for the in-process simulator only

    @pytest.fixture(autouse=True)
    def _endpoint(self, node):
        self.endpoint = node

    def make(self):
        return get_driver(
            "zenoh-io", node_id="io-contract", connect=[self.endpoint], deadline_s=0.05
        )


# --------------------------------------------------------------------------- codec


def test_io_codec_round_trip_and_keys():
    assert decode_io_command(encode_io_command(7, -2.5, IO_STEP | IO_ENABLE, 1000.0)) == (
        7,
        -2.5,
        IO_STEP | IO_ENABLE,
        1000.0,
    )
    msg = (9, 0.1, 0.2, 0.3, 0.4, False, "encoder over-speed")
    assert decode_io_sensors(encode_io_sensors(*msg)) == msg
    assert io_command_key("n1") == "lsctl-io/n1/cmd"
    assert io_sensors_key("n1") == "lsctl-io/n1/sensors"
    with pytest.raises(ValidationError):
        decode_io_sensors(b"LSIS" + bytes(10))
    with pytest.raises(ValidationError):
        decode_io_command(encode_io_command(1, 0.0, 0, 1.0)[:-1])
    with pytest.raises(ValidationError):
        io_command_key("a/b")


def test_node_state_machine_without_transport():
    node = IONode(default_plant())
    assert decode_io_sensors(node.handle(encode_io_command(1, 0.0, IO_SYNC, 1000.0)))[0] == 1
    assert node.steps == 0
    reply = node.handle(encode_io_command(2, 10.0, IO_STEP, 1000.0))  # disabled: 0 V
    assert decode_io_sensors(reply)[0] == 3 and node.sim.u_applied_v == 0.0
    node.handle(encode_io_command(3, 10.0, IO_STEP | IO_ENABLE, 1000.0))
    assert node.sim.u_applied_v == 10.0 and node.steps == 2
    assert node.handle(encode_io_command(3, 10.0, IO_STEP | IO_ENABLE, 1000.0)) is None  # dup
    assert node.handle(encode_io_command(4, 0.0, 0, 1000.0)) is None and not node.enabled


# --------------------------------------------------------------------------- two processes


def test_closed_loop_at_1_khz_matches_local_sim_and_kill_times_out():
    proc, endpoint = start_io_node("io-loop")
    try:
        drv = ZenohIODriver("io-loop", connect=[endpoint], deadline_s=0.05)
        drv.open(1000.0)
        drv.enable()
        local = SimPlant(default_plant(), 1000.0)
        period = 1e-3
        n = 400
        e_prev = 0.0
        late = 0
        t_next = time.monotonic()
        for k in range(n):
            s = drv.read()
            assert s.ok, f"tick {k}: {s.reason}"
            # the node runs the same stage: bit-identical to a local one fed the same u
            assert (s.base_m, s.accel_v, s.tip_m) == (local.base_m, local.accel_v, local.tip_m)
            e = min(k * period, 0.1) - s.base_m  # PD of the seed on a 0.1 m ramp
            u_pd = SEED_PD_NUM[0] * e + SEED_PD_NUM[1] * e_prev
            u = max(-OUTPUT_LIMIT_V, min(OUTPUT_LIMIT_V, u_pd))
            e_prev = e
            drv.write(u)
            local.step(u)
            t_next += period
            dt = t_next - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            else:
                late += 1
        assert drv.timeouts == 0
        assert drv.read().base_m > 0.05  # the remote stage really moved
        # kill the node: the very next read reports "io timeout" within the deadline
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        drv.write(0.0)
        t0 = time.monotonic()
        s = drv.read()
        elapsed = time.monotonic() - t0
        assert not s.ok and s.reason == "io timeout"
        assert elapsed < period + drv.deadline_s + 0.005  # + scheduler slack on a shared VM
        assert drv.timeouts == 1
        drv.close()
        drv.close()
    finally:
        stop_io_node(proc)


def test_max_missed_tolerates_late_samples():
    proc, endpoint = start_io_node("io-miss")
    try:
        with ZenohIODriver("io-miss", connect=[endpoint], deadline_s=0.02, max_missed=1) as drv:
            drv.open(1000.0)
            for _ in range(5):
                assert drv.read().ok
                drv.write(0.0)
            assert drv.read().ok  # the answer to the last command is in
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
            drv.write(0.0)
            before = drv.read().base_m  # no sample: the last one is repeated, ok
            assert drv.sensors.ok and drv.timeouts == 1
            drv.write(0.0)
            assert drv.read().reason == "io timeout" and drv.sensors.base_m == before
            assert drv.timeouts == 2
    finally:
        stop_io_node(proc)


def test_open_without_node_times_out():
    drv = ZenohIODriver("nobody", connect=[f"tcp/127.0.0.1:{_free_port()}"], connect_timeout_s=0.5)
    with pytest.raises(LsctlTimeoutError, match="nobody"):
        drv.open(1000.0)
    drv.close()
    assert not drv.is_open


def test_bad_options_are_refused():
    with pytest.raises(ValidationError, match="deadline_s"):
        ZenohIODriver("io1", deadline_s=0.0)
    with pytest.raises(ValidationError, match="max_missed"):
        ZenohIODriver("io1", max_missed=-1)
    with pytest.raises(ValidationError, match="lists of endpoints"):
        ZenohIODriver("io1", connect="tcp/127.0.0.1:1")


def test_io_node_refuses_a_bad_plant_file(tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("kind: plant\nname: p\nparams: {m: 1, b: 1, k_m: 1}\nbogus: 1\n")
    out = run_module("target.io_node", "--plant", str(bad), timeout_s=30)
    assert out.returncode == 2
    assert "bogus" in out.stderr
    bad.write_text("kind: plant\nname: p\nmodel: mass-damper\nparams: {m: 1, b: 1, k_m: 1}\n")
    out = run_module("target.io_node", "--plant", str(bad), timeout_s=30)
    assert out.returncode == 2
    assert "flexible-two-mass" in out.stderr
