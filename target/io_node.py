"""A remote I/O node that runs the simulated stage behind Zenoh (``python -m target.io_node``).

It stands in for an EtherCAT-style I/O slave or a microcontroller running
zenoh-pico: it owns the encoder, the accelerometer and the amplifier, and it
is clocked by the target. Each command on ``lsctl-io/<node>/cmd``
(:func:`common.wire.decode_io_command`) with the STEP flag applies its voltage
for one period of the simulated stage and is answered with the sensors of the
next tick (seq + 1) on ``lsctl-io/<node>/sensors``; SYNC answers the current
sensors without stepping; a command with neither only sets the amplifier's
enable. The simulated time advances only when the target steps it.

Usage::

    python -m target.io_node --node-id io1 --listen tcp/127.0.0.1:7460 [--plant F.yaml]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from common.errors import LsctlError
from common.schemas import PlantFile, load_document
from common.wire import (
    IO_ENABLE,
    IO_STEP,
    IO_SYNC,
    decode_io_command,
    encode_io_sensors,
    io_command_key,
    io_sensors_key,
    validate_stage_id,
)
from target.sim_plant import SimPlant, default_plant

__all__ = ["IONode", "main", "serve"]


class IONode:
    """The node's state machine, without any transport (so it is testable alone).

    Parameters
    ----------
    plant : PlantFile
        The simulated stage it runs.
    """

    def __init__(self, plant: PlantFile) -> None:
        self.plant_file = plant
        self.sim: SimPlant | None = None
        self.enabled = False
        self.steps = 0
        self._last_step_seq = -1
        self._lock = threading.Lock()

    def handle(self, payload: bytes) -> bytes | None:
        """Apply one command; the sensors reply to publish, or None.

        Raises
        ------
        ValidationError
            Malformed command.
        """
        seq, u_v, flags, rate_hz = decode_io_command(payload)
        with self._lock:
            if self.sim is None or rate_hz != self.sim.sample_rate_hz:
                old = self.sim
                self.sim = SimPlant(self.plant_file, rate_hz)
                if old is not None:  # a new rate: keep the stage where it is
                    self.sim.reset(base_m=old.base_true_m)
            self.enabled = bool(flags & IO_ENABLE)
            sim = self.sim
            if flags & IO_STEP:
                if seq <= self._last_step_seq:
                    return None  # a duplicate: never step twice for one command
                self._last_step_seq = seq
                sim.step(u_v if self.enabled else 0.0)
                self.steps += 1
                seq += 1
            elif flags & IO_SYNC:
                self._last_step_seq = seq  # a (new) master starts its count here
            else:
                return None
            return encode_io_sensors(
                seq, sim.base_m, sim.accel_v, sim.tip_m, sim.base_true_m, sim.ok, sim.reason
            )


def serve(
    node_id: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    plant: PlantFile | None = None,
    stop: threading.Event | None = None,
    on_ready: Callable[[], None] | None = None,
    zenoh_config: Path | None = None,
) -> int:
    """Run the node until ``stop`` is set; returns the number of periods stepped.

    Parameters
    ----------
    node_id : str
        The node's id (one key chunk).
    listen, connect : sequence of str
        Zenoh endpoints (``tcp/127.0.0.1:7460``); multicast scouting is off.
    plant : PlantFile, optional
        The simulated stage (default: :func:`target.sim_plant.default_plant`).
    stop : threading.Event, optional
        Set it to end the node.
    on_ready : callable, optional
        Called once the subscriber is declared.
    zenoh_config : Path, optional
        Zenoh JSON5 file the node's session starts from (TLS certificates,
        ``access_control``).
    """
    import zenoh

    from target.drivers.zenoh_io import zenoh_peer_config

    validate_stage_id(node_id)
    node = IONode(plant or default_plant())
    stop = stop or threading.Event()
    with zenoh.open(zenoh_peer_config(listen, connect, zenoh_config)) as session:
        pub = session.declare_publisher(
            io_sensors_key(node_id), express=True, congestion_control=zenoh.CongestionControl.DROP
        )

        def on_command(sample) -> None:
            try:
                reply = node.handle(sample.payload.to_bytes())
            except LsctlError:
                return  # malformed: the target sees a missing sample
            if reply is not None:
                pub.put(reply)

        sub = session.declare_subscriber(io_command_key(node_id), on_command)
        if on_ready is not None:
            on_ready()
        try:
            while not stop.wait(0.2):
                pass
        finally:
            sub.undeclare()
            pub.undeclare()
    return node.steps


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m target.io_node",
        description="Run the simulated stage as a remote I/O node on Zenoh.",
    )
    p.add_argument("--node-id", default="io1", help="node id (key chunk), default io1")
    p.add_argument("--listen", action="append", default=[], help="endpoint to listen on")
    p.add_argument("--connect", action="append", default=[], help="endpoint to connect to")
    p.add_argument("--plant", type=Path, help="plant YAML (default: the embedded sim stage)")
    p.add_argument(
        "--zenoh-config", type=Path, help="Zenoh JSON5 file to start from (TLS, access control)"
    )
    args = p.parse_args(argv)
    if not args.listen and not args.connect:
        args.listen = ["tcp/127.0.0.1:7460"]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the process exit code."""
    args = _parse(argv)
    try:
        plant = None
        if args.plant is not None:
            plant = load_document(args.plant.read_text(), expected_kind="plant")
        SimPlant(plant)  # refuse a plant the simulator cannot run before going online
        if args.zenoh_config is not None and not args.zenoh_config.is_file():
            raise OSError(f"--zenoh-config {str(args.zenoh_config)!r} does not exist")
    except (OSError, LsctlError) as err:
        print(f"io_node: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def ready() -> None:
        print(f"io_node {args.node_id} ready", flush=True)

    serve(
        args.node_id,
        listen=args.listen,
        connect=args.connect,
        plant=plant,  # type: ignore[arg-type]
        stop=stop,
        on_ready=ready,
        zenoh_config=args.zenoh_config,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
