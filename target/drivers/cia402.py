"""``cia402``: a servo drive with the CiA 402 profile on CANopen (python-canopen, python-can).

The target is the bus master and the SYNC producer; the SYNC period is the loop
period. Per tick (:mod:`target.loop` calls ``read`` then ``write``)::

    read()   the TPDO the drive sent on the previous SYNC: statusword, position
             actual value (0x6064) and the tip accelerometer (an analog input object)
    write(u) the RPDO (controlword, target torque 0x6071 or velocity 0x60FF), then SYNC

A synchronous drive applies the RPDO at the SYNC and samples the TPDO there, so the
loop sees the stage one period later than on ``sim``: a CAN drive's measurement is
one period old when the controller uses it.

Lifecycle onto the :class:`~target.drivers.base.Driver` contract: ``open`` = NMT
pre-operational, SDO configuration of the PDOs, the mode and the cycle time,
producer heartbeat, NMT operational, the position read by SDO; ``enable`` = the CiA
402 state machine to OPERATION ENABLED (by SDO, using canopen's ``State402``
tables); ``disable`` = quick stop, then SWITCH ON DISABLED (the drive's own, or
disable voltage after ``quick_stop_timeout_s``); ``close`` = disable voltage and
NMT stop. An EMCY, the statusword fault bit, ``io_timeout_ticks`` periods without a
TPDO, or the drive's heartbeat missing for ``heartbeat_timeout_ms`` make ``read``
report ``ok = False`` with the reason (the drive's error code for the first two),
which the loop turns into FAULT ``sensor_fault``; the reason stays until
``enable`` succeeds. Options: :class:`target.config.Cia402Options`, docs/hardware.md.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

from common.errors import LsctlTimeoutError, StateError, ValidationError
from target.config import Cia402Options, validate_cia402_options
from target.drivers.base import Driver, Sensors

__all__ = ["Cia402Driver", "check_options"]

_MODE_CODE = {"cst": 10, "csv": 9}
_MODE_TARGET = {"cst": 0x6071, "csv": 0x60FF}
_MODE_SUPPORT_BIT = {"cst": 0x0200, "csv": 0x0100}  # 0x6502 supported drive modes
_CW_QUICK_STOP = 0x0002
_CW_DISABLE_VOLTAGE = 0x0000
_CW_ENABLE_OPERATION = 0x000F
_SW_FAULT = 0x0008
_NMT_OPERATIONAL = 5
_ENABLE_STEP_TIMEOUT_S = 0.5
_DISABLE_SDO_TIMEOUT_S = 0.02


def _state_of(statusword: int) -> str:
    from canopen.profiles.p402 import State402

    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return "UNKNOWN"


def _struct_code(var: Any) -> str:
    return var.STRUCT_TYPES[var.data_type].format.lstrip("<")


def _socketcand_bus(**kwargs: Any):
    """python-can's socketcand client that idles, not spins, once the server has gone.

    python-can 4.6's ``SocketCanDaemonBus`` returns from ``recv`` at once when the
    server closed the connection (``select`` says readable, ``recv`` gives b""), so
    its notifier thread would spin at 100 % CPU; this subclass notices the end of
    the stream, waits out the timeout instead and sets :attr:`closed_by_server`.
    """
    import select
    import socket

    import can
    from can.interfaces.socketcand.socketcand import SocketCanDaemonBus

    class Bus(SocketCanDaemonBus):
        closed_by_server = False

        def _recv_internal(self, timeout):
            if self.closed_by_server:
                time.sleep(timeout or 0.0)
                return None, False
            try:
                msg, filtered = super()._recv_internal(timeout)
            except can.CanError as err:  # a reset connection, raised on every call
                if not isinstance(err.__cause__, OSError):
                    raise
                self.closed_by_server = True
                return None, False
            if msg is None:
                sock = getattr(self, "_SocketCanDaemonBus__socket", None)  # python-can 4.6
                if sock is None:
                    return msg, filtered
                try:
                    readable, _, _ = select.select([sock], [], [], 0)
                    eof = bool(readable) and sock.recv(1, socket.MSG_PEEK) == b""
                except OSError:
                    eof = True
                if eof:
                    self.closed_by_server = True
            return msg, filtered

    return Bus(**kwargs)


def check_options(options: dict[str, Any]) -> None:
    """Check ``driver_options`` and the EDS as the driver's constructor does (no bus I/O).

    Raises
    ------
    ValidationError
        As :class:`Cia402Driver`.
    """
    drv = Cia402Driver(**options)
    drv.close()


class Cia402Driver(Driver):
    """A CiA 402 drive on CANopen in cyclic synchronous torque (or velocity) mode.

    Parameters
    ----------
    **options
        :class:`target.config.Cia402Options` (``node_id``, ``mode``, ``interface``,
        ``channel``, ``bitrate``, ``bus_options``, scaling, PDO mapping, timeouts).
        Checked here, with the EDS, before any bus traffic.

    Raises
    ------
    ValidationError
        A bad option, an EDS that cannot be read or lacks a mapped object; the
        message names ``driver_options.<key>``.
    """

    name = "cia402"

    def __init__(self, **options: Any) -> None:
        super().__init__()
        self.options: Cia402Options = validate_cia402_options(options)
        o = self.options
        self._od = self._load_od(o)
        self._target_index = _MODE_TARGET[o.mode]
        target_var = self._od[self._target_index]
        tcode = _struct_code(target_var)
        self._target_max = min(o.target_limit, 2 ** (struct.calcsize("<" + tcode) * 8 - 1) - 1)
        self._rpdo_struct = struct.Struct("<H" + tcode)
        accel = self._accel_var(o)
        self._tpdo_struct = struct.Struct("<Hi" + _struct_code(accel))
        self._k_target = float(o.target_per_v)
        self._m_per_count = float(o.m_per_count)
        self._v_per_unit = float(o.accel_v_per_unit)
        self._hb_timeout_s = o.heartbeat_timeout_ms / 1000.0 if o.heartbeat_ms else 0.0
        self._network = None
        self._node = None
        self._bus = None
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._rpdo_msg = None
        self._sync_msg = None
        self._rpdo_buf = bytearray(self._rpdo_struct.size)
        self._cw = _CW_DISABLE_VOLTAGE
        self._tpdo_vals: tuple = (0, 0, 0)
        self._syncs = 0  # SYNCs sent
        # TPDOs received, counted from the last resync: the n-th answers the n-th SYNC (one
        # synchronous TPDO per SYNC), so a late one is never taken for the next SYNC's
        self._rx_sync = 0
        self._missed = 0  # consecutive ticks without a fresh TPDO
        self._fault = ""  # latched fault reason, cleared by a successful enable
        self._hb_last = 0.0
        self._hb_state = _NMT_OPERATIONAL
        self._hb_event = threading.Event()
        self._stopping = 0  # SYNCs left until disable voltage after a quick stop; 0: none
        #: Counters: TPDOs received, ticks without a fresh one, EMCYs, failed sends.
        self.tpdos = 0
        self.missed_tpdos = 0
        self.emcys = 0
        self.send_errors = 0

    # ------------------------------------------------------------------ configuration

    @staticmethod
    def _load_od(o: Cia402Options):
        import canopen

        from target.eds import DRIVE_EDS

        path = Path(o.eds) if o.eds is not None else DRIVE_EDS
        try:
            od = canopen.import_od(str(path), o.node_id)
        except Exception as err:  # canopen raises what its parsers raise
            raise ValidationError(
                f"cia402 driver: driver_options.eds = {str(path)!r}: {err}",
                field="driver_options.eds",
            ) from err
        for index in (0x6040, 0x6041, 0x6060, 0x6064, _MODE_TARGET[o.mode]):
            if index not in od:
                raise ValidationError(
                    f"cia402 driver: driver_options.eds {path.name} has no object 0x{index:04X}"
                    f" (mode {o.mode} needs it)",
                    field="driver_options.eds",
                )
        return od

    def _accel_var(self, o: Cia402Options):
        od = self._od
        where = f"0x{o.accel_index:04X}:{o.accel_subindex:02X}"
        if o.accel_index not in od:
            raise ValidationError(
                f"cia402 driver: driver_options.accel_index: the EDS has no object {where}",
                field="driver_options.accel_index",
            )
        obj = od[o.accel_index]
        if hasattr(obj, "subindices"):
            if o.accel_subindex not in obj.subindices:
                raise ValidationError(
                    f"cia402 driver: driver_options.accel_subindex: the EDS has no {where}",
                    field="driver_options.accel_subindex",
                )
            obj = obj[o.accel_subindex]
        if struct.calcsize("<" + _struct_code(obj)) > 2:
            raise ValidationError(
                f"cia402 driver: driver_options.accel_index: {where} is wider than 16 bits; "
                "the TPDO holds statusword (16) + position (32) + accelerometer (16)",
                field="driver_options.accel_index",
            )
        return obj

    # ------------------------------------------------------------------ bus callbacks

    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        try:
            vals = self._tpdo_struct.unpack(data)
        except struct.error:
            return  # a malformed TPDO is a missing one
        with self._cond:
            self._tpdo_vals = vals
            self._rx_sync += 1
            self.tpdos += 1
            self._cond.notify()

    def _on_emcy(self, entry: Any) -> None:
        if entry.code & 0xFF00 == 0:
            return  # error reset / no error: a latched fault stays until enable
        self.emcys += 1
        if not self._fault:
            desc = entry.get_desc()
            self._fault = (
                f"drive EMCY 0x{entry.code:04X}{' (' + desc + ')' if desc else ''}, "
                f"error register 0x{entry.register:02X}"
            )

    def _on_heartbeat(self, state: int) -> None:
        self._hb_last = time.monotonic()
        self._hb_state = state
        self._hb_event.set()

    # ------------------------------------------------------------------ SDO helpers

    def _sdo_read(self, index: int, subindex: int | None = None) -> int:
        sdo = self._node.sdo[index]
        return (sdo if subindex is None else sdo[subindex]).raw

    def _sdo_write(self, index: int, value: int, subindex: int | None = None) -> None:
        sdo = self._node.sdo[index]
        (sdo if subindex is None else sdo[subindex]).raw = value

    def _where(self) -> str:
        o = self.options
        return f"node {o.node_id} on {o.interface} {o.channel}"

    # ------------------------------------------------------------------ Driver hooks

    def _open(self, sample_rate_hz: float) -> None:
        import can
        import canopen
        from canopen.profiles.p402 import BaseNode402

        o = self.options
        period_s = 1.0 / sample_rate_hz
        cycle = self._cycle_code(period_s)
        kwargs = dict(o.bus_options)
        try:
            if o.interface == "socketcand":
                kwargs.setdefault("tcp_tune", True)  # Nagle would hold the SYNC behind the RPDO
                self._bus = _socketcand_bus(channel=o.channel, bitrate=o.bitrate, **kwargs)
            else:
                self._bus = can.Bus(
                    interface=o.interface, channel=o.channel, bitrate=o.bitrate, **kwargs
                )
        except Exception as err:
            raise StateError(
                f"cia402 driver: cannot open the CAN bus ({o.interface} {o.channel}): {err}",
                field="driver_options.interface",
            ) from err
        self._network = canopen.Network(self._bus)
        try:
            self._network.connect()
            node = BaseNode402(o.node_id, self._od)
            self._network.add_node(node)
            self._node = node
            node.sdo.RESPONSE_TIMEOUT = o.sdo_timeout_s
            node.emcy.add_callback(self._on_emcy)
            node.nmt.add_heartbeat_callback(self._on_heartbeat)
            node.nmt.state = "PRE-OPERATIONAL"
            self._check_device()
            self._configure_pdos(node)
            self._set_mode()
            if 0x60C2 in self._od:
                self._sdo_write(0x60C2, cycle[0], 1)
                self._sdo_write(0x60C2, cycle[1], 2)
            if 0x1006 in self._od:
                self._sdo_write(0x1006, round(period_s * 1e6))
            self._start_heartbeat()
            node.nmt.state = "OPERATIONAL"
            self._wait_operational()
            tpdo_cob = node.tpdo[o.tpdo].cob_id
            with contextlib.suppress(KeyError, ValueError):
                self._network.unsubscribe(tpdo_cob, node.tpdo[o.tpdo].on_message)
            self._network.subscribe(tpdo_cob, self._on_tpdo)
            sw = self._sdo_read(0x6041)
            pos = self._sdo_read(0x6064)
            acc = self._sdo_read(o.accel_index, o.accel_subindex if self._accel_sub() else None)
            with self._cond:
                self._tpdo_vals = (sw, pos, acc)
            self._rpdo_msg = can.Message(
                arbitration_id=node.rpdo[o.rpdo].cob_id,
                data=self._rpdo_buf,
                is_extended_id=False,
            )
            self._sync_msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
            self._copy_out(self.sensors, fresh=True)
        except BaseException:
            self._shutdown_network()
            raise

    def _accel_sub(self) -> bool:
        return hasattr(self._od[self.options.accel_index], "subindices")

    def _cycle_code(self, period_s: float) -> tuple[int, int]:
        """0x60C2 (value, index) with value·10^index = ``period_s``."""
        for exp in range(-3, -7, -1):
            value = period_s / 10.0**exp
            if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
                return round(value), exp
        raise ValidationError(
            f"sample_rate_hz = {1.0 / period_s}: a period of {period_s * 1e6:g} µs is not "
            "n x 10^e s with n <= 255 (object 0x60C2)",
            field="sample_rate_hz",
        )

    def _check_device(self) -> None:
        o = self.options
        try:
            device_type = self._sdo_read(0x1000)
        except Exception as err:
            raise LsctlTimeoutError(
                f"cia402 driver: no SDO answer from {self._where()} "
                f"(driver_options.node_id = {o.node_id}): {err}",
                field="driver_options.node_id",
            ) from err
        if device_type & 0xFFFF != 402:
            raise ValidationError(
                f"cia402 driver: {self._where()} has device type 0x{device_type:08X}, "
                "not a CiA 402 drive",
                field="driver_options.node_id",
            )
        if 0x6502 in self._od:
            modes = self._sdo_read(0x6502)
            if not modes & _MODE_SUPPORT_BIT[o.mode]:
                raise ValidationError(
                    f"cia402 driver: driver_options.mode = {o.mode}: {self._where()} does "
                    f"not support it (0x6502 = 0x{modes:08X})",
                    field="driver_options.mode",
                )

    def _configure_pdos(self, node: Any) -> None:
        """Map our RPDO and TPDO (synchronous, every SYNC); disable the other PDOs."""
        o = self.options
        for n in range(1, 5):
            for com, used, cob_base in ((0x1400, o.rpdo, 0x100), (0x1800, o.tpdo, 0x80)):
                if n != used and com + n - 1 in self._od:  # bit 31: PDO not valid
                    self._sdo_write(com + n - 1, (cob_base + 0x100 * n + o.node_id) | 1 << 31, 1)
        rp = node.rpdo[o.rpdo]
        rp.clear()
        rp.add_variable(0x6040)
        rp.add_variable(self._target_index)
        rp.cob_id = 0x100 + 0x100 * o.rpdo + o.node_id
        rp.trans_type = 1  # synchronous: applied at the next SYNC
        rp.enabled = True
        rp.save()
        tp = node.tpdo[o.tpdo]
        tp.clear()
        tp.add_variable(0x6041)
        tp.add_variable(0x6064)
        if self._accel_sub():
            tp.add_variable(o.accel_index, o.accel_subindex)
        else:
            tp.add_variable(o.accel_index)
        tp.cob_id = 0x80 + 0x100 * o.tpdo + o.node_id
        tp.trans_type = 1  # synchronous: sampled and sent at every SYNC
        tp.enabled = True
        tp.save()

    def _set_mode(self) -> None:
        o = self.options
        code = _MODE_CODE[o.mode]
        self._sdo_write(0x6060, code)
        give_up = time.monotonic() + _ENABLE_STEP_TIMEOUT_S
        while (shown := self._sdo_read(0x6061)) != code:
            if time.monotonic() > give_up:
                raise StateError(
                    f"cia402 driver: driver_options.mode = {o.mode}: {self._where()} shows "
                    f"mode {shown} (0x6061), not {code}",
                    field="driver_options.mode",
                )

    def _start_heartbeat(self) -> None:
        o = self.options
        if 0x1017 not in self._od:
            self._hb_timeout_s = 0.0  # no producer heartbeat object: no consumer either
            return
        self._hb_event.clear()
        self._sdo_write(0x1017, o.heartbeat_ms)
        if not o.heartbeat_ms:
            return
        if not self._hb_event.wait(o.heartbeat_timeout_ms / 1000.0):
            raise LsctlTimeoutError(
                f"cia402 driver: {self._where()} sent no heartbeat within "
                f"driver_options.heartbeat_timeout_ms = {o.heartbeat_timeout_ms}",
                field="driver_options.heartbeat_timeout_ms",
            )

    def _wait_operational(self) -> None:
        """Until the drive's heartbeat says OPERATIONAL (a heartbeat sent before the NMT
        start still says PRE-OPERATIONAL)."""
        if not self._hb_timeout_s:
            return
        give_up = time.monotonic() + self._hb_timeout_s
        while self._hb_state != _NMT_OPERATIONAL:
            self._hb_event.clear()
            if not self._hb_event.wait(max(0.0, give_up - time.monotonic())):
                raise LsctlTimeoutError(
                    f"cia402 driver: {self._where()} did not report NMT OPERATIONAL "
                    f"(heartbeat state {self._hb_state})",
                    field="driver_options.node_id",
                )

    # ------------------------------------------------------------------ per tick

    def _copy_out(self, s: Sensors, fresh: bool) -> None:
        sw, pos, acc = self._tpdo_vals
        s.base_m = pos * self._m_per_count
        s.accel_v = acc * self._v_per_unit
        if fresh and sw & _SW_FAULT and not self._fault:
            self._fault = self._statusword_fault(sw)

    def _statusword_fault(self, sw: int) -> str:
        try:
            code = f"error code 0x{self._sdo_read(0x603F):04X} (0x603F)"
        except Exception as err:
            code = f"error code unread: {err}"
        return f"drive fault: statusword 0x{sw:04X}, {code}"

    def _dead(self) -> str:
        """Why the drive is unreachable (empty when it is not known to be)."""
        link = ""
        if self._bus is not None and getattr(self._bus, "closed_by_server", False):
            link = "; the socketcand server closed the connection"
        if self._hb_timeout_s:
            age = time.monotonic() - self._hb_last
            if age > self._hb_timeout_s:
                return (
                    f"drive heartbeat lost: none from {self._where()} for {age * 1e3:.0f} ms "
                    f"(heartbeat_timeout_ms {self.options.heartbeat_timeout_ms}){link}"
                )
        if self._hb_state != _NMT_OPERATIONAL:
            return f"drive left NMT OPERATIONAL (heartbeat state {self._hb_state})"
        return ""

    def _read(self, s: Sensors) -> None:
        fresh = self._rx_sync >= self._syncs
        if not fresh and not self._fault:  # once faulted, the loop is not held up
            with self._cond:
                fresh = self._cond.wait_for(
                    lambda: self._rx_sync >= self._syncs, self.options.tpdo_wait_s
                )
        if fresh:
            self._missed = 0
        else:
            self._missed += 1
            self.missed_tpdos += 1
        self._copy_out(s, fresh)
        if not self._fault:
            dead = self._dead()
            if dead:
                self._fault = dead
            elif self._missed >= self.options.io_timeout_ticks:
                self._fault = (
                    f"io timeout: no TPDO from {self._where()} for {self._missed} ticks "
                    f"(io_timeout_ticks {self.options.io_timeout_ticks})"
                )
        if self._fault:
            s.ok = False
            s.reason = self._fault
        else:
            s.ok = True
            s.reason = ""

    def _write(self, u_v: float) -> None:
        t = round(u_v * self._k_target)
        lim = self._target_max
        t = lim if t > lim else -lim if t < -lim else t
        if self._stopping:
            self._stopping -= 1
            state = _state_of(self._tpdo_vals[0])
            if state in ("SWITCH ON DISABLED", "FAULT") or not self._stopping:
                self._cw = _CW_DISABLE_VOLTAGE  # transition 12 when the drive has not
                self._stopping = 0
        self._rpdo_struct.pack_into(self._rpdo_buf, 0, self._cw, t)
        bus = self._bus
        self._syncs += 1  # before the SYNC goes out: its TPDO may come back at once
        try:
            with self._send_lock:
                bus.send(self._rpdo_msg)
                bus.send(self._sync_msg)
        except Exception:
            self.send_errors += 1  # the TPDO watchdog and the heartbeat report a dead link

    def _set_enabled(self, enabled: bool) -> None:
        if self._node is None:
            return
        if enabled:
            self._enable()
        else:
            self._disable()

    def _walk_to_operation_enabled(self) -> None:
        from canopen.profiles.p402 import State402

        target = "OPERATION ENABLED"
        for _ in range(8):
            state = _state_of(self._sdo_read(0x6041))
            if state == target:
                return
            nxt = State402.next_state_indirect(state)
            if state == "FAULT":
                self._sdo_write(0x6040, _CW_DISABLE_VOLTAGE)  # bit 7 low: the reset is an edge
            if nxt is None or (state, nxt) not in State402.TRANSITIONTABLE:
                raise StateError(
                    f"cia402 driver: {self._where()} is in {state}; no way to {target}",
                    field="driver_options.node_id",
                )
            self._sdo_write(0x6040, State402.TRANSITIONTABLE[(state, nxt)])
            give_up = time.monotonic() + _ENABLE_STEP_TIMEOUT_S
            while (now := _state_of(self._sdo_read(0x6041))) != nxt:
                if now == "FAULT" and state != "FAULT":
                    break  # a fault during enabling: the next pass resets it once
                if time.monotonic() > give_up:
                    raise StateError(
                        f"cia402 driver: {self._where()} stayed in {now} after controlword "
                        f"0x{State402.TRANSITIONTABLE[(state, nxt)]:04X} (wanted {nxt})",
                        field="driver_options.node_id",
                    )
        raise StateError(f"cia402 driver: {self._where()} did not reach {target}")

    def _enable(self) -> None:
        dead = self._dead()
        if dead:
            raise StateError(f"cia402 driver: cannot enable: {dead}", field="driver_options")
        # TPDOs still on their way (sampled before now, maybe with the fault bit) must
        # not be taken for answers to the SYNCs after the resync below
        self.wait_tpdo(self.options.tpdo_wait_s)
        self._walk_to_operation_enabled()
        self._cw = _CW_ENABLE_OPERATION
        self._stopping = 0
        sw = self._sdo_read(0x6041)  # not under the lock: the notifier thread needs it
        with self._cond:
            self._tpdo_vals = (sw, *self._tpdo_vals[1:])
            self._rx_sync = self._syncs  # resync: a TPDO lost earlier no longer lags
        self._fault = ""
        self._missed = 0

    def _disable(self) -> None:
        """Quick stop now (by SDO, so not a period later), then SWITCH ON DISABLED."""
        self._cw = _CW_QUICK_STOP
        rate = self.sample_rate_hz or 1000.0
        self._stopping = max(1, math.ceil(self.options.quick_stop_timeout_s * rate))
        if self._dead():
            return  # nothing to talk to; the drive's own watchdogs stop it
        sdo = self._node.sdo
        timeout, retries = sdo.RESPONSE_TIMEOUT, sdo.MAX_RETRIES
        sdo.RESPONSE_TIMEOUT, sdo.MAX_RETRIES = _DISABLE_SDO_TIMEOUT_S, 1  # 1: no retry
        try:
            self._sdo_write(0x6040, _CW_QUICK_STOP)
            if _state_of(self._sdo_read(0x6041)) in ("SWITCH ON DISABLED", "FAULT"):
                self._cw = _CW_DISABLE_VOLTAGE  # at rest: the drive switched on disabled
                self._stopping = 0
        except Exception:
            pass  # the RPDO carries the quick stop at the next tick
        finally:
            sdo.RESPONSE_TIMEOUT, sdo.MAX_RETRIES = timeout, retries

    def wait_tpdo(self, timeout_s: float) -> bool:
        """Wait until the TPDO answering the last SYNC is in (benchmarks, tests).

        Returns
        -------
        bool
            True when it arrived within ``timeout_s`` [s].
        """
        with self._cond:
            return self._cond.wait_for(lambda: self._rx_sync >= self._syncs, timeout_s)

    def stats(self) -> dict:
        """Counters of the CAN path (SYNCs sent, TPDOs, missed, EMCYs, send errors)."""
        return {
            "syncs": self._syncs,
            "tpdos": self.tpdos,
            "missed_tpdos": self.missed_tpdos,
            "emcys": self.emcys,
            "send_errors": self.send_errors,
        }

    def _shutdown_network(self) -> None:
        net, self._network, self._node = self._network, None, None
        if net is not None:
            with contextlib.suppress(Exception):
                net.disconnect()
        elif self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
        self._bus = None

    def _close(self) -> None:
        node = self._node
        if node is not None and not self._dead():
            node.sdo.RESPONSE_TIMEOUT, node.sdo.MAX_RETRIES = _DISABLE_SDO_TIMEOUT_S * 5, 1
            with contextlib.suppress(Exception):
                self._sdo_write(0x6040, _CW_DISABLE_VOLTAGE)
            with contextlib.suppress(Exception):
                node.nmt.state = "STOPPED"
        print("cia402 driver stats " + json.dumps(self.stats()), file=sys.stderr, flush=True)
        self._shutdown_network()
