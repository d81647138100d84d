"""A CiA 402 servo drive on a CAN bus served over socketcand (``python -m target.cia402_sim``).

The drive on the wire for the ``cia402`` driver's tests: a ``canopen.LocalNode``
with the object dictionary the project ships (``target/eds/lsctl-drive.eds``),
the CiA 402 state machine (:class:`target.cia402_state.Drive402`), PDOs mapped
by the master over SDO, SYNC handling, EMCY, the NMT slave with its heartbeat, and
the simulated stage (:class:`target.sim_plant.SimPlant`, the physics of ``sim``)
as the motor and the stage. The bus is a socketcand server on loopback
(:class:`target.socketcand_server.SocketcandServer`): the target connects to it
with python-can's ``socketcand`` interface, so the two are separate processes
joined by a real CAN-over-TCP protocol.

Each SYNC (COB-ID 0x80) is one period of the stage, in lockstep with the master
(the emulated time advances only on SYNC, so a virtual-clock target and the
drive stay in step): the RPDO received since the previous SYNC is applied
(synchronous RPDO, transmission type 0-240), the synchronous TPDO is sampled and
sent, then the stage advances one period with the applied torque. In CST (mode 10)
the target torque 0x6071 [‰ of the rated torque 0x6076] drives the stage's
amplifier: 1000 ‰ is 10/3 V, the maximum torque 0x6072 (3000 ‰) is the stage's
10 V; in CSV (mode 9) the target velocity 0x60FF [counts/s] feeds the drive's own
proportional velocity loop (200 V per m/s, within the 10 V). The tip accelerometer
is analog input 1, 0x2205:01 [mV]; the encoder is the position actual value 0x6064
[counts of 1 µm]. Quick stop (0x605A = 2) brakes the
stage with the current limit until it is at rest, then switches on disabled.

Faults for tests come in on a control port, one JSON object a line:
``{"cmd": "emcy", "code": 8976}`` (EMCY and FAULT), ``{"cmd": "fault", "code": N}``
(FAULT, statusword and 0x603F only, no EMCY), ``{"cmd": "stop_tpdo"}``,
``{"cmd": "stop_heartbeat"}``, ``{"cmd": "resume"}``, ``{"cmd": "status"}``; each
is answered with one JSON line (the status).

Usage::

    python -m target.cia402_sim [--node-id 1] [--port 29536] [--control-port 0] [--plant F]
                                [--modes cst,csv]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import socket
import struct
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from common.errors import LsctlError, ValidationError
from common.schemas import PlantFile, load_document
from target import cia402_state as st
from target.eds import DRIVE_EDS
from target.sim_plant import SimPlant, default_plant
from target.socketcand_server import SocketcandServer

__all__ = ["DriveEmulator", "main"]

#: Motor rated torque 0x6076 as the stage's amplifier voltage [V] (1000 ‰).
RATED_V = 10.0 / 3.0
#: Position actual value resolution [m per count] (the simulated encoder's 1 µm).
M_PER_COUNT = 1e-6
#: Analog input 1 resolution [V per count] (mV).
V_PER_AI_COUNT = 1e-3
#: Quick stop: the stage is at rest below this speed [m/s].
_STOP_SPEED_M_S = 0.002
#: Quick stop braking gain [V per m/s] (saturates at the 10 V current limit).
_BRAKE_V_PER_M_S = 200.0
#: Mode name -> (0x6060 code, 0x6502 bit).
MODES = {"csv": (9, 0x0100), "cst": (10, 0x0200)}
#: CSV: the drive's velocity loop gain [V per m/s] (saturates at the 10 V current limit).
_VELOCITY_V_PER_M_S = 200.0
_SYNC = 0x080
#: The PDO communication and mapping objects (RPDO 1-4, TPDO 1-4).
_PDO_CONFIG = frozenset(
    i for base in (0x1400, 0x1600, 0x1800, 0x1A00) for i in range(base, base + 4)
)
_NMT_OPERATIONAL = 5


class _Mapped:
    """One PDO's mapping decoded from the dictionary: COB-ID, type, struct, objects."""

    def __init__(self, cob_id: int, trans_type: int, fmt: str, objects: list[tuple[int, int]]):
        self.cob_id = cob_id
        self.trans_type = trans_type
        self.struct = struct.Struct("<" + fmt)
        self.objects = objects


def _bridge_bus(emulator: DriveEmulator):
    """The LocalNode's side of the bus: what it sends goes to the socketcand clients.

    A :class:`can.BusABC`, so that canopen's heartbeat producer (``send_periodic``)
    runs on it.
    """
    import can

    class BridgeBus(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="lsctl-drive")
            self.channel_info = "lsctl drive emulator bus"

        def send(self, msg, timeout=None) -> None:
            emulator._transmit(msg.arbitration_id, bytes(msg.data))

        def _recv_internal(self, timeout):
            time.sleep(timeout or 0.0)
            return None, False

    return BridgeBus()


class DriveEmulator:
    """The drive: LocalNode, CiA 402 state, PDOs, SYNC, the stage, and its socketcand bus.

    Parameters
    ----------
    node_id : int
        CANopen node id (1-127).
    plant : PlantFile, optional
        The simulated stage (default: :func:`target.sim_plant.default_plant`).
    host, port, channel : str, int, str
        Where the socketcand server listens and the bus name clients open.
    """

    def __init__(
        self,
        node_id: int = 1,
        plant: PlantFile | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        channel: str = "can0",
        modes: Sequence[str] = ("cst", "csv"),
    ) -> None:
        import canopen

        if not (isinstance(node_id, int) and 1 <= node_id <= 127):
            raise ValidationError(f"node_id = {node_id!r} must be 1-127", field="node_id")
        self.node_id = node_id
        unknown = [m for m in modes if m not in MODES]
        if unknown or not modes:
            raise ValidationError(
                f"modes {list(modes)}: each one of {', '.join(MODES)}", field="modes"
            )
        self.modes = {MODES[m][0] for m in modes}
        self._mode_bits = sum(MODES[m][1] for m in set(modes))
        self.plant_file = plant or default_plant()
        self.sim = SimPlant(self.plant_file, 1000.0)
        self.drive = st.Drive402()
        self.mode = 0
        self.lock = threading.RLock()
        self.node = canopen.LocalNode(node_id, str(DRIVE_EDS))
        self.od = self.node.object_dictionary
        self.network = canopen.Network(_bridge_bus(self))
        self.network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(_SYNC, self._on_sync)
        self.network.subscribe(0, self._on_nmt)  # after the NMT slave's own handler
        self.server = SocketcandServer(self._on_frame, host=host, port=port, channel=channel)
        self._rpdo: _Mapped | None = None
        self._tpdo: _Mapped | None = None
        self._maps_dirty = True
        self._rpdo_data: bytes | None = None
        self._sync_count = 0
        self._tpdo_stopped = False
        self._target = 0  # target torque [‰] applied
        self._target_velocity = 0  # target velocity [counts/s] applied (CSV)
        self.stats = {"syncs": 0, "tpdos": 0, "rpdos": 0, "syncs_without_rpdo": 0, "emcy": 0}
        self.drive.power_up()

    # ------------------------------------------------------------------ the bus

    def start(self) -> None:
        """Listen for socketcand clients; boot to NMT PRE-OPERATIONAL."""
        self.server.start()
        with self.lock:
            self.node.nmt.state = "PRE-OPERATIONAL"
            self._transmit(0x700 + self.node_id, b"\x00")  # boot-up

    def _transmit(self, can_id: int, data: bytes) -> None:
        self.server.send_frame(can_id, data)

    def _on_frame(self, can_id: int, data: bytes) -> None:
        with self.lock:
            try:
                self.network.notify(can_id, bytearray(data), time.time())
            except Exception as err:  # a bad frame must not end the client's connection
                print(f"cia402_sim: frame 0x{can_id:03X}: {err!r}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Stop the heartbeat and the server."""
        with contextlib.suppress(Exception):
            self.node.nmt.stop_heartbeat()
        self.server.close()

    # ------------------------------------------------------------------ dictionary

    def _counts(self) -> int:
        b = self.sim.base_m
        return round(b / M_PER_COUNT) if math.isfinite(b) else 0

    def _ai_counts(self) -> int:
        return max(-32768, min(32767, round(self.sim.accel_v / V_PER_AI_COUNT)))

    def _value(self, index: int, subindex: int) -> int | None:
        if index == 0x6041:
            return self.drive.statusword
        if index == 0x6064:
            return self._counts()
        if index == 0x2205 and subindex == 1:
            return self._ai_counts()
        if index == 0x6061:
            return self.mode
        if index == 0x603F:
            return self.drive.error_code
        if index == 0x1001:
            return 0x01 if self.drive.state in (st.FAULT, st.FAULT_REACTION_ACTIVE) else 0
        if index == 0x6502:
            return self._mode_bits
        if index == 0x606C:
            return round(self.sim.base_velocity_m_s / M_PER_COUNT)
        if index == 0x6077:
            return round(self.sim.u_applied_v / RATED_V * 1000.0)
        return None

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        return self._value(index, subindex)

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        from canopen.sdo import SdoAbortedError

        if index == 0x6040:
            (cw,) = struct.unpack("<H", data)
            self._command(cw)
        elif index == 0x6060:
            (mode,) = struct.unpack("<b", data)
            if mode not in self.modes:
                raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
            self.mode = mode
        elif index == 0x605A:
            (self.drive.quick_stop_option,) = struct.unpack("<h", data)
        elif index in _PDO_CONFIG or index == 0x60C2:
            self._maps_dirty = True  # re-read when NMT next starts the node

    def _stored(self, index: int, subindex: int) -> int:
        obj = self.od[index]
        var = obj if subindex is None else obj[subindex]
        return var.decode_raw(self.node.get_data(index, subindex or 0))

    def _decode_map(self, com: int, mapping: int) -> _Mapped | None:
        cob = self._stored(com, 1)
        if cob & 0x80000000:
            return None
        fmt = ""
        objects = []
        for sub in range(1, self._stored(mapping, 0) + 1):
            entry = self._stored(mapping, sub)
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            obj = self.od[index]
            var = obj if not hasattr(obj, "subindices") else obj[subindex]
            code = var.STRUCT_TYPES[var.data_type].format.lstrip("<")
            if struct.calcsize("<" + code) * 8 != bits:
                raise ValueError(f"0x{index:04X}:{subindex:02X} mapped with {bits} bits")
            fmt += code
            objects.append((index, subindex))
        return _Mapped(cob & 0x7FF, self._stored(com, 2), fmt, objects)

    def _rebuild(self) -> None:
        """Read the PDO mappings and the cycle time the master wrote (at the first SYNC)."""
        old = self._rpdo
        if old is not None:
            self.network.unsubscribe(old.cob_id, self._on_rpdo)
        self._rpdo = self._decode_map(0x1400, 0x1600)
        self._tpdo = self._decode_map(0x1800, 0x1A00)
        if self._rpdo is not None:
            self.network.subscribe(self._rpdo.cob_id, self._on_rpdo)
        period_s = self._stored(0x60C2, 1) * 10.0 ** self._stored(0x60C2, 2)
        if period_s > 0 and abs(1.0 / period_s - self.sim.sample_rate_hz) > 1e-9:
            old_sim = self.sim
            self.sim = SimPlant(self.plant_file, 1.0 / period_s)
            self.sim.reset(base_m=old_sim.base_true_m)
        self._maps_dirty = False

    # ------------------------------------------------------------------ cyclic

    def _command(self, cw: int) -> None:
        was = self.drive.state
        self.drive.command(cw)
        quick_stop = self.drive.state == st.QUICK_STOP_ACTIVE and was != st.QUICK_STOP_ACTIVE
        if quick_stop and abs(self.sim.base_velocity_m_s) < _STOP_SPEED_M_S:
            self.drive.stopped()

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.stats["rpdos"] += 1
        m = self._rpdo
        if m is None or len(data) != m.struct.size:
            return
        if m.trans_type <= 240:
            self._rpdo_data = bytes(data)  # applied at the next SYNC
        else:
            self._apply_rpdo(bytes(data))

    def _apply_rpdo(self, data: bytes) -> None:
        m = self._rpdo
        for (index, _sub), value in zip(m.objects, m.struct.unpack(data), strict=True):
            if index == 0x6040:
                self._command(value)
            elif index == 0x6071:
                self._target = value
            elif index == 0x60FF:
                self._target_velocity = value

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state == "OPERATIONAL" and self._maps_dirty:
            self._rebuild()  # the PDOs as the master mapped them, before its first RPDO
        if self.node.nmt.state == "STOPPED" and self.drive.power_enabled:
            self._command(0x0000)  # NMT stopped: no bus control, disable voltage

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        if self._maps_dirty:
            self._rebuild()
        self.stats["syncs"] += 1
        self._sync_count += 1
        if self._rpdo_data is not None:
            self._apply_rpdo(self._rpdo_data)
            self._rpdo_data = None
        elif self.drive.follows_target:
            self.stats["syncs_without_rpdo"] += 1
        m = self._tpdo
        if (
            m is not None
            and not self._tpdo_stopped
            and 1 <= m.trans_type <= 240
            and self._sync_count % m.trans_type == 0
        ):
            values = [self._value(i, s) for i, s in m.objects]
            self._transmit(m.cob_id, m.struct.pack(*values))
            self.stats["tpdos"] += 1
        self.sim.step(self._voltage())
        if self.drive.state == st.QUICK_STOP_ACTIVE and (
            abs(self.sim.base_velocity_m_s) < _STOP_SPEED_M_S
        ):
            self.drive.stopped()

    def _voltage(self) -> float:
        """The amplifier voltage for the coming period [V]."""
        d = self.drive
        if d.follows_target and self.mode == 10:
            max_pm = self._stored(0x6072, None)
            t = max(-max_pm, min(max_pm, self._target))
            return t / 1000.0 * RATED_V
        if d.follows_target and self.mode == 9:  # the drive's own velocity loop
            v_err = self._target_velocity * M_PER_COUNT - self.sim.base_velocity_m_s
            return max(-10.0, min(10.0, _VELOCITY_V_PER_M_S * v_err))
        if d.state == st.QUICK_STOP_ACTIVE:
            u = -_BRAKE_V_PER_M_S * self.sim.base_velocity_m_s
            return max(-10.0, min(10.0, u))
        return 0.0

    # ------------------------------------------------------------------ faults

    def inject(self, cmd: dict) -> dict:
        """Apply one control-port command; returns the status.

        Raises
        ------
        ValidationError
            Unknown command.
        """
        kind = cmd.get("cmd")
        with self.lock:
            if kind == "emcy":
                code = int(cmd.get("code", 0x2310))
                self.drive.fault(code)
                self.node.emcy.send(code, 0x03)  # error register: generic + current
                self.stats["emcy"] += 1
            elif kind == "fault":
                self.drive.fault(int(cmd.get("code", 0x7305)))
            elif kind == "stop_tpdo":
                self._tpdo_stopped = True
            elif kind == "stop_heartbeat":
                self.node.nmt.stop_heartbeat()
            elif kind == "resume":
                self._tpdo_stopped = False
                ms = self._stored(0x1017, None)
                self.node.nmt.start_heartbeat(ms)
            elif kind != "status":
                raise ValidationError(f"unknown command {kind!r}", field="cmd")
            return self.status()

    def status(self) -> dict:
        """The drive's state for tests (JSON-ready)."""
        d = self.drive
        return {
            "state": d.state,
            "statusword": d.statusword,
            "power_enabled": d.power_enabled,
            "error_code": d.error_code,
            "nmt": self.node.nmt.state,
            "mode": self.mode,
            "transitions": [t[0] for t in d.transitions],
            "base_m": self.sim.base_true_m,
            "clients": self.server.clients,
            "frames_in": self.server.frames_in,
            **self.stats,
        }


def _serve_control(emulator: DriveEmulator, sock: socket.socket) -> None:
    def one(conn: socket.socket) -> None:
        with conn, conn.makefile("rwb") as f:
            for line in f:
                try:
                    reply = emulator.inject(json.loads(line))
                except (ValueError, LsctlError) as err:
                    reply = {"error": str(err)}
                f.write((json.dumps(reply) + "\n").encode())
                f.flush()

    while True:
        try:
            conn, _ = sock.accept()
        except OSError:
            return
        threading.Thread(target=one, args=(conn,), daemon=True).start()


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m target.cia402_sim",
        description="A CiA 402 drive (the simulated stage) on a socketcand server.",
    )
    p.add_argument("--node-id", type=int, default=1, help="CANopen node id, default 1")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=29536, help="socketcand port (0: a free one)")
    p.add_argument("--channel", default="can0", help="bus name clients open, default can0")
    p.add_argument("--control-port", type=int, default=0, help="fault-injection port (0: free)")
    p.add_argument("--plant", type=Path, help="plant YAML (default: the embedded sim stage)")
    p.add_argument("--modes", default="cst,csv", help="supported modes (0x6502), default cst,csv")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the process exit code."""
    args = _parse(argv)
    try:
        plant = None
        if args.plant is not None:
            plant = load_document(args.plant.read_text(), expected_kind="plant")
        emulator = DriveEmulator(
            args.node_id,
            plant,
            host=args.host,
            port=args.port,
            channel=args.channel,
            modes=[m.strip() for m in args.modes.split(",") if m.strip()],
        )
    except (OSError, LsctlError) as err:
        print(f"cia402_sim: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ctl = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    ctl.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    ctl.bind((args.host, args.control_port))
    ctl.listen(4)
    threading.Thread(target=_serve_control, args=(emulator, ctl), daemon=True).start()
    emulator.start()
    ready = {"port": emulator.server.port, "control_port": ctl.getsockname()[1]}
    print("cia402_sim ready " + json.dumps(ready), flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        ctl.close()
        emulator.close()
        print("cia402_sim stats " + json.dumps(emulator.status()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
