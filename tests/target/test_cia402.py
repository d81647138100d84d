"""The cia402 driver against the CiA 402 drive emulator (two processes, socketcand on loopback).

The drive is ``python -m target.cia402_sim`` (a canopen LocalNode, the simulated
stage behind it); the driver reaches it through python-can's socketcand client,
so every SDO, PDO, SYNC, EMCY and heartbeat crosses a real TCP connection. Only
the drive hardware is emulated.

References: the Driver contract (tests/target/test_drivers.py); the simulated
stage (the emulator runs :class:`target.sim_plant.SimPlant`, so the positions that
cross the wire must equal a local SimPlant fed the same torques, one period
later: the synchronous TPDO is sampled at the SYNC that applies the RPDO).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time

import pytest

from common.errors import LsctlTimeoutError, StateError, ValidationError
from common.lab_defaults import OUTPUT_LIMIT_V, SEED_PD_NUM
from target.cia402_sim import RATED_V
from target.drivers import get_driver
from target.sim_plant import SimPlant, default_plant
from tests._modules import run_module
from tests.target._cia402_emulator import Emulator
from tests.target.test_drivers import DriverContract

#: A wall-clock wait for each TPDO generous enough for a loaded 2-core machine
#: (the round trip is ~0.1 ms median, tens of ms at worst at a load of 30 on 2 cores);
#: lockstep, so it costs nothing when met.
_WAIT_S = 0.3


@pytest.fixture(scope="module")
def emulator():
    emu = Emulator()
    yield emu
    emu.stop()


@pytest.fixture
def fresh_emulator():
    emu = Emulator()
    yield emu
    emu.stop()


class TestCia402Driver(DriverContract):
    simulated = False  # a drive on a bus: no per-run knobs of a simulator

    @pytest.fixture(autouse=True)
    def _emulator(self, emulator):
        self.emu = emulator

    def make(self):
        return get_driver("cia402", **self.emu.options(tpdo_wait_s=_WAIT_S))


def _open(emu: Emulator, **extra):
    drv = get_driver("cia402", **emu.options(**{"tpdo_wait_s": _WAIT_S, **extra}))
    drv.open(1000.0)
    return drv


# --------------------------------------------------------------------------- lifecycle


def test_open_configures_and_enable_walks_the_state_machine(emulator):
    with _open(emulator) as drv:
        st = emulator.status()
        assert st["nmt"] == "OPERATIONAL" and st["mode"] == 10  # CST
        assert st["state"] == "SWITCH ON DISABLED"
        drv.enable()
        st = emulator.status()
        assert st["state"] == "OPERATION ENABLED" and st["power_enabled"]
        assert st["transitions"][-3:] == [2, 3, 4]  # shutdown, switch on, enable operation
        drv.disable()
        st = emulator.status()
        # at rest the quick stop (11) ends at once in switch on disabled (12, option code 2)
        assert st["state"] == "SWITCH ON DISABLED"
        assert st["transitions"][-2:] == [11, 12]
    assert emulator.status()["nmt"] == "STOPPED"  # close = NMT stop


def test_lockstep_samples_equal_the_simulated_stage_one_period_later(fresh_emulator):
    drv = _open(fresh_emulator, tpdo_wait_s=1.0)  # exact comparison: never a missed TPDO
    drv.enable()
    local = SimPlant(default_plant(), 1000.0)
    per_v = drv.options.target_per_v
    expect = (local.base_m, local.accel_v)
    e_prev = 0.0
    for k in range(1500):
        s = drv.read()
        assert s.ok, f"tick {k}: {s.reason}"
        # encoder: counts of 1 µm exactly; accelerometer: analog input in mV (±0.5 mV)
        assert s.base_m == pytest.approx(expect[0], abs=1e-12), k
        assert s.accel_v == pytest.approx(expect[1], abs=0.5e-3 + 1e-12), k
        e = min(k * 1e-3, 0.1) - s.base_m  # the seed's PD on a 0.1 m ramp
        u = max(-OUTPUT_LIMIT_V, min(OUTPUT_LIMIT_V, SEED_PD_NUM[0] * e + SEED_PD_NUM[1] * e_prev))
        e_prev = e
        drv.write(u)
        # the drive applies the target torque in per mille of the rated torque
        expect = (local.base_m, local.accel_v)
        local.step(round(u * per_v) / 1000.0 * RATED_V)
    assert drv.read().base_m > 0.09
    assert drv.stats()["missed_tpdos"] == 0
    drv.close()
    st = fresh_emulator.status()
    assert st["syncs"] == st["tpdos"] == 1500
    assert st["syncs_without_rpdo"] == 0


# --------------------------------------------------------------------------- faults


def _run_until_fault(drv, ticks: int = 2000, u_v: float = 3.0) -> str:
    for _ in range(ticks):
        s = drv.read()
        if not s.ok:
            return s.reason
        drv.write(u_v)
    raise AssertionError("no fault")


def test_emcy_is_a_fault_with_its_code_and_enable_resets_it(emulator):
    with _open(emulator) as drv:
        drv.enable()
        for _ in range(10):
            drv.read()
            drv.write(1.0)
        emulator.command(cmd="emcy", code=0x2310)
        reason = _run_until_fault(drv)
        assert "EMCY 0x2310" in reason and "error register 0x03" in reason
        drv.disable()
        st = emulator.status()
        assert st["state"] == "FAULT" and not st["power_enabled"]
        assert not drv.read().ok  # latched until enable succeeds
        drv.enable()  # fault reset (15), then 2, 3, 4
        assert emulator.status()["transitions"][-4:] == [15, 2, 3, 4]
        drv.write(0.0)
        assert drv.read().ok, drv.sensors.reason


def test_statusword_fault_reads_the_error_code(emulator):
    with _open(emulator) as drv:
        drv.enable()
        drv.read()
        drv.write(0.0)
        emulator.command(cmd="fault", code=0x7305)  # no EMCY: the statusword tells
        reason = _run_until_fault(drv)
        assert reason.startswith("drive fault: statusword 0x")
        assert "error code 0x7305 (0x603F)" in reason
        drv.disable()
        assert emulator.status()["state"] == "FAULT"
        drv.enable()


def test_tpdos_stopped_is_an_io_timeout_and_the_drive_ends_disabled(emulator):
    with _open(emulator, io_timeout_ticks=3, tpdo_wait_s=0.1) as drv:
        drv.enable()
        for _ in range(5):
            assert drv.read().ok
            drv.write(2.0)
        emulator.command(cmd="stop_tpdo")
        try:
            reason = _run_until_fault(drv, u_v=2.0)
            assert reason.startswith("io timeout: no TPDO from node 1") and "3 ticks" in reason
            assert drv.stats()["missed_tpdos"] >= 3  # (one more if one was late before)
            drv.disable()
            # moving: quick stop brakes over the next periods, then switches on disabled
            for _ in range(600):
                drv.read()
                drv.write(0.0)
                if emulator.status()["state"] == "SWITCH ON DISABLED":
                    break
            st = emulator.status()
            assert st["state"] == "SWITCH ON DISABLED" and not st["power_enabled"]
            assert 11 in st["transitions"][-3:]
        finally:
            emulator.command(cmd="resume")


def test_heartbeat_stopped_is_a_dead_drive(emulator):
    with _open(emulator, heartbeat_ms=20, heartbeat_timeout_ms=60) as drv:
        drv.enable()
        emulator.command(cmd="stop_heartbeat")
        try:
            t0 = time.monotonic()
            reason = _run_until_fault(drv, ticks=100_000, u_v=0.0)
            assert reason.startswith("drive heartbeat lost: none from node 1")
            assert time.monotonic() - t0 < 1.0
            with pytest.raises(StateError, match="heartbeat lost"):
                drv.enable()
        finally:
            emulator.command(cmd="resume")


def test_emulator_killed_is_heartbeat_loss(fresh_emulator):
    drv = _open(fresh_emulator, heartbeat_ms=20, heartbeat_timeout_ms=60, io_timeout_ticks=1000)
    drv.enable()
    for _ in range(50):
        drv.read()
        drv.write(3.0)
    fresh_emulator.kill()
    t0 = time.monotonic()
    reason = _run_until_fault(drv, ticks=100_000)
    assert reason.startswith("drive heartbeat lost")
    assert "socketcand server closed the connection" in reason
    assert time.monotonic() - t0 < 2.0
    t0 = time.monotonic()
    drv.close()  # no SDO to a dead drive: closing does not wait for timeouts
    assert time.monotonic() - t0 < 1.0


# --------------------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"node_id": 0}, "driver_options.node_id"),
        ({"node_id": 128}, "driver_options.node_id"),
        ({"mode": "csp"}, "driver_options.mode"),
        ({"bitrate": 2_000_000}, "driver_options.bitrate"),
        ({"m_per_count": 0}, "driver_options.m_per_count"),
        ({"target_per_v": 0}, "driver_options.target_per_v"),
        ({"accel_index": 0x2999}, "driver_options.accel_index"),
        ({"accel_subindex": 7}, "driver_options.accel_subindex"),
        ({"accel_index": 0x6064, "accel_subindex": 0}, "driver_options.accel_index"),
        ({"rpdo": 5}, "driver_options.rpdo"),
        ({"io_timeout_ticks": 0}, "driver_options.io_timeout_ticks"),
        ({"heartbeat_ms": 100, "heartbeat_timeout_ms": 100}, "driver_options.heartbeat_timeout_ms"),
        ({"interface": "socketcand", "bus_options": {}}, "driver_options.bus_options"),
        ({"eds": "/nonexistent.eds"}, "driver_options.eds"),
        ({"nodeid": 1}, "driver_options.nodeid"),
    ],
)
def test_bad_options_name_the_field(options, field):
    with pytest.raises(ValidationError) as info:
        get_driver("cia402", **options)
    assert info.value.field == field
    assert field in str(info.value)


def test_no_drive_at_the_node_id_times_out_naming_it(emulator):
    drv = get_driver("cia402", **emulator.options(node_id=9, sdo_timeout_s=0.05))
    with pytest.raises(LsctlTimeoutError, match=r"driver_options\.node_id = 9"):
        drv.open(1000.0)
    drv.close()
    assert not drv.is_open


def test_csv_mode_follows_a_velocity_target(emulator):
    # 0.1 m/s per volt: 1e5 counts/s per V of 1 µm counts
    with _open(emulator, mode="csv", target_per_v=1e5, target_limit=10**6) as drv:
        assert emulator.status()["mode"] == 9
        drv.enable()
        x0 = drv.read().base_m
        for _ in range(1000):
            assert drv.read().ok, drv.sensors.reason
            drv.write(2.0)  # 0.2 m/s
        x1 = drv.read().base_m
        for _ in range(500):
            drv.read()
            drv.write(2.0)
        # after the velocity loop's transient (a few 10 ms) the stage runs at 0.2 m/s:
        # 0.5 s more is 0.1 m (± the friction's steady-state velocity error)
        assert drv.read().base_m - x1 == pytest.approx(0.1, rel=0.1)
        assert x1 > x0


def test_unsupported_mode_is_refused_by_the_drive():
    emu = Emulator(modes="cst")  # a drive whose 0x6502 lists CST only
    try:
        drv = get_driver("cia402", **emu.options(mode="csv"))
        with pytest.raises(ValidationError, match=r"driver_options\.mode = csv") as info:
            drv.open(1000.0)
        assert info.value.field == "driver_options.mode"
        assert "0x6502 = 0x00000200" in str(info.value)
        drv.close()
    finally:
        emu.stop()


def test_bad_target_config_fails_before_any_bus_traffic(fresh_emulator, tmp_path):
    cfg = tmp_path / "target.yaml"
    opts = fresh_emulator.options(accel_index=0x2999)
    cfg.write_text(
        f"kind: target\ndriver: cia402\ndriver_options: {opts!r}\n".replace("'", '"')
        + f"data_dir: {tmp_path / 'data'}\nlisten: tcp/127.0.0.1:0\n"
    )
    out = run_module("target", "--config", str(cfg))
    assert out.returncode == 2, out.stderr
    assert "driver_options.accel_index" in out.stderr and "0x2999" in out.stderr
    cfg.write_text(cfg.read_text().replace('"accel_index": 10649', '"node_id": 0'))
    out = run_module("target", "--config", str(cfg))
    assert out.returncode == 2 and "driver_options.node_id" in out.stderr, out.stderr
    st = fresh_emulator.status()
    assert st["frames_in"] == 0 and st["clients"] == 0  # nobody touched the bus


def test_registered_and_lazy():
    code = (
        "import sys, target.drivers as d; "
        "print(d.DRIVERS['cia402'], int('canopen' in sys.modules), int('can' in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["('target.drivers.cia402',", "'Cia402Driver')", "0", "0"]
    assert math.isclose(RATED_V, 10.0 / 3.0)
