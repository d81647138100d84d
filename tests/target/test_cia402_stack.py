"""The seed's moves and the drive faults through ``lsctl up``-style processes on cia402.

Four real processes on loopback: the host (uvicorn), the target (``python -m
target`` with ``driver: cia402``, its loop on the virtual clock), the CiA 402 drive
emulator (``python -m target.cia402_sim``: the simulated stage behind a canopen
LocalNode) and the target's recorder; the target reaches the drive through
python-can's socketcand client. The same moves then run on a ``sim`` target.

References:
- the seed's scenario (docs/simulated-stage.md): a 1 m ramp at 1 m/s, unshaped,
  and back with its ZV x ZVD shaper (``examples/pickplace.yaml``), the seed's PD;
- residual vibration within 10 % of the same moves on ``sim`` (the issue's bound).
  Both are measured from the accelerometer (``residual_vibration_accel_m``), the
  only tip measurement a real drive has; the CAN path differs from ``sim`` by one
  period of measurement delay (the synchronous TPDO), 1 ‰ torque steps (3.3 mV)
  and the analog input's 1 mV, so the two are close but not equal;
- lockstep: on the virtual clock every SYNC waits for its TPDO, so a 60 s run
  must have 0 missed TPDOs (the driver's count, printed when it closes) and as
  many TPDOs as SYNCs (the emulator's count).
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from common import sample_pb
from common.wire import FLAG_BITS
from host.http_client import HostClient
from host.stack import LocalStack, StackConfig
from tests._loop_procs import kill_loop_processes
from tests.target._cia402_emulator import Emulator

pytestmark = pytest.mark.slow

TOKEN = "test-token-cia402-0123456789"
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
SEED_MOVE = {"velocity_m_s": 1.0, "dwell_s": 3.0}
FAULT = FLAG_BITS["fault"]


def _stack(
    tmp: Path, emulator: Emulator | None, *, virtual_clock: bool = True, **driver_options
) -> LocalStack:
    args: list[str] = []
    if emulator is not None:
        tmp.mkdir(parents=True, exist_ok=True)
        cfg = tmp / "target-cia402.yaml"
        opts = emulator.options(
            # lockstep on the virtual clock: a generous wall-clock wait per TPDO and
            # heartbeat timeout, as the machine is shared (the round trip is ~0.2 ms)
            tpdo_wait_s=0.5,
            heartbeat_ms=100,
            heartbeat_timeout_ms=1000,
            **driver_options,
        )
        cfg.write_text(yaml.safe_dump({"kind": "target", "driver_options": opts}))
        args = ["--driver", "cia402", "--config", str(cfg)]
    stack = LocalStack(
        StackConfig(data_dir=tmp, token=TOKEN, virtual_clock=virtual_clock, target_args=args)
    )
    stack.start(timeout_s=90.0)
    return stack


def _deploy_seed(c: HostClient) -> None:
    for kind, name in (("controller", "seed-pd"), ("shaper", "pickplace"), ("plant", "table2")):
        c.upload(kind, (EXAMPLES / f"{name}.yaml").read_text())
    c.deploy(controller="seed-pd", plant="table2")


def _samples(c: HostClient, run_id: str, out: Path) -> list[dict]:
    path = c.runs_pull(run_id, out)
    with open(path, "rb") as f:
        payloads = [m.data for _s, _c, m in make_reader(f).iter_messages(topics=["/samples"])]
    return sample_pb.decode_payloads(payloads)


def _seed_moves(stack: LocalStack, out: Path) -> dict:
    with HostClient(stack.base_url, TOKEN, timeout_s=60.0) as c:
        _deploy_seed(c)
        start = c.status()["position_m"]
        result = {}
        for name, to, shaper in (("unshaped", start + 1.0, None), ("shaped", start, "pickplace")):
            rec = c.move(to, shaper=shaper, tag=name, **SEED_MOVE)
            assert rec["state"] == "done", rec
            assert rec["run_stored"], rec.get("run_error")
            samples = _samples(c, rec["run_id"], out)
            assert len(samples) >= 4000  # ramp 1 s (+ 0.75 s shaper) + 3 s dwell at 1 kHz
            result[name] = rec["metrics"]
        return result


def test_seed_moves_on_cia402_match_sim_and_a_60_s_run_misses_no_tpdo(tmp_path):
    emulator = Emulator()
    try:
        stack = _stack(tmp_path / "cia402", emulator)
        try:
            on_can = _seed_moves(stack, tmp_path / "runs-cia402")
            with HostClient(stack.base_url, TOKEN, timeout_s=60.0) as c:
                start = c.status()["position_m"]
                t0 = time.monotonic()
                rec = c.move(start + 0.5, velocity_m_s=0.5, dwell_s=59.0, tag="60s")
                wall_60_s = time.monotonic() - t0
                assert rec["state"] == "done" and rec["run_stored"], rec
                samples = _samples(c, rec["run_id"], tmp_path / "runs-cia402")
                assert samples[-1]["t_s"] - samples[0]["t_s"] >= 60.0
        finally:
            stack.stop()
        log = (tmp_path / "cia402" / "logs" / "target.log").read_text()
        # With the loop in a process of its own the driver (and its closing line) is there
        loop_log = tmp_path / "cia402" / "target" / "loop-process.log"
        if loop_log.exists():
            log += loop_log.read_text()
        line = [x for x in log.splitlines() if x.startswith("cia402 driver stats ")][-1]
        driver_stats = json.loads(line.removeprefix("cia402 driver stats "))
        drive = emulator.status()
    finally:
        emulator.stop()
    assert driver_stats["missed_tpdos"] == 0, driver_stats
    assert driver_stats["syncs"] == driver_stats["tpdos"] == drive["syncs"] == drive["tpdos"]
    assert driver_stats["syncs"] >= 60_000 + 2 * 4_000
    assert drive["syncs_without_rpdo"] == 0

    stack = _stack(tmp_path / "sim", None)
    try:
        on_sim = _seed_moves(stack, tmp_path / "runs-sim")
    finally:
        stack.stop()

    report = {
        name: {
            "cia402_residual_accel_mm": 1e3 * on_can[name]["residual_vibration_accel_m"],
            "sim_residual_accel_mm": 1e3 * on_sim[name]["residual_vibration_accel_m"],
            "sim_residual_truth_mm": 1e3 * on_sim[name]["residual_vibration_m"],
            "ratio": on_can[name]["residual_vibration_accel_m"]
            / on_sim[name]["residual_vibration_accel_m"],
        }
        for name in ("unshaped", "shaped")
    }
    report["run_60_s"] = {**driver_stats, "wall_s": wall_60_s}
    print("cia402 vs sim " + json.dumps(report))
    for name in ("unshaped", "shaped"):
        assert on_can[name]["residual_vibration_m"] is None  # no ground truth on a drive
        assert report[name]["ratio"] == pytest.approx(1.0, abs=0.10), report


def _move_and_inject(c: HostClient, emulator: Emulator, inject) -> tuple[dict, dict]:
    start = c.status()["position_m"]
    to = start + 0.6 if start < 0.5 else start - 0.6
    started = c.start_move(to, velocity_m_s=1.0, dwell_s=0.5, tag="fault")
    deadline = time.monotonic() + 60.0
    while abs(c.status()["position_m"] - start) < 0.05:  # mid-move
        assert time.monotonic() < deadline
        time.sleep(0.01)
    inject()
    rec = c.wait_move(started["id"], timeout_s=60.0)
    return rec, c.status()


def test_each_drive_fault_leaves_the_drive_disabled_and_the_run_readable(tmp_path):
    emulator = Emulator()
    try:
        # the real-time clock: the move runs at 1 kHz while the fault is injected
        stack = _stack(tmp_path / "stack", emulator, virtual_clock=False, io_timeout_ticks=5)
        try:
            with HostClient(stack.base_url, TOKEN, timeout_s=60.0) as c:
                cases = [
                    ("emcy", lambda: emulator.command(cmd="emcy", code=0x2310), "0x2310"),
                    ("statusword", lambda: emulator.command(cmd="fault", code=0x7305), "0x7305"),
                    ("tpdo", lambda: emulator.command(cmd="stop_tpdo"), "io timeout: no TPDO"),
                    ("killed", emulator.kill, "drive heartbeat lost"),
                ]
                for name, inject, needle in cases:
                    rec, st = _move_and_inject(c, emulator, inject)
                    assert rec["state"] == "failed", (name, rec)
                    assert st["state"] == "FAULT", (name, st)
                    assert st["fault"]["code"] == "sensor_fault", (name, st["fault"])
                    assert needle in st["fault"]["message"], (name, st["fault"])
                    assert rec["run_stored"], (name, rec.get("run_error"))
                    samples = _samples(c, rec["run_id"], tmp_path / "runs")  # readable
                    assert any(x["flags"] & FAULT for x in samples), name
                    if name == "killed":
                        break
                    time.sleep(0.3)  # the post-fault record and the quick stop end
                    drive = emulator.status()
                    assert not drive["power_enabled"], (name, drive)
                    assert drive["state"] in ("FAULT", "SWITCH ON DISABLED"), (name, drive)
                    if name == "tpdo":
                        assert drive["state"] == "SWITCH ON DISABLED"  # quick stop, then 12
                        emulator.command(cmd="resume")
                    c.reset()  # the loop enables the driver: fault reset (15), 2, 3, 4
                    st = c.status()
                    assert st["state"] == "ACTIVE", (name, st.get("fault"))
                    assert emulator.status()["state"] == "OPERATION ENABLED"
        finally:
            stack.kill("target", signal.SIGKILL)
            stack.stop()
            # the killed target's loop process would hold the stage for 30 s (by design)
            kill_loop_processes(tmp_path / "stack")
    finally:
        emulator.stop()
