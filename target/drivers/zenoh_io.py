"""``zenoh-io``: the stage's sensors and amplifier live in a remote I/O node on Zenoh.

The node may be an EtherCAT-style I/O slave, a microcontroller running
zenoh-pico, or ``python -m target.io_node`` (the simulated stage behind Zenoh).
The target clocks it, as an EtherCAT master clocks its slaves: ``write(u)`` at
tick k publishes command k on ``lsctl-io/<node>/cmd``; the node applies it for
one period and publishes the sensors of tick k + 1 on ``lsctl-io/<node>/sensors``;
``read()`` at tick k + 1 takes them, waiting at most ``deadline_s`` if they have
not arrived. A missing sample leaves the last values with ``ok = False`` and
reason ``"io timeout"``. Wire layouts: :mod:`common.wire` (``encode_io_*``).
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Sequence
from pathlib import Path

from common.errors import LsctlTimeoutError, ValidationError
from common.wire import (
    IO_ENABLE,
    IO_STEP,
    IO_SYNC,
    decode_io_sensors,
    encode_io_command,
    io_command_key,
    io_sensors_key,
    validate_stage_id,
)
from common.zenoh_config import zenoh_config
from target.drivers.base import Driver, Sensors

__all__ = ["ZenohIODriver", "zenoh_peer_config"]


def zenoh_peer_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    base_file: str | Path | None = None,
):
    """The I/O link's Zenoh config: multicast scouting and gossip off, explicit endpoints.

    Parameters
    ----------
    listen, connect : sequence of str
        Endpoints such as ``tcp/127.0.0.1:7460`` (``tls/...`` with a file that
        has the certificates).
    base_file : path, optional
        Zenoh JSON5 config file to start from (TLS certificates,
        ``access_control``, as the target's and the host's links); its mode is
        kept, else peer.
    """
    return zenoh_config(listen=listen, connect=connect, base_file=base_file, gossip=False)


class ZenohIODriver(Driver):
    """A remote I/O node reached over Zenoh, clocked by the target's loop.

    Parameters
    ----------
    node_id : str
        The node's id (one key chunk), as given to ``python -m target.io_node``.
    connect : sequence of str
        Endpoints to connect to (the node's ``listen`` endpoint).
    listen : sequence of str
        Endpoints to listen on (when the node connects to the target instead).
    deadline_s : float
        How long :meth:`read` waits for a sample that has not arrived [s].
    connect_timeout_s : float
        How long :meth:`open` waits for the node's first answer [s].
    max_missed : int
        Consecutive late samples tolerated (the last values are repeated with
        ``ok`` True, as an EtherCAT master tolerates lost frames up to its
        watchdog); one more gives ``ok = False``, ``"io timeout"``. Default 0.
    zenoh_config : path, optional
        Zenoh JSON5 file the link's session starts from (TLS certificates,
        ``access_control``); ``driver_options: {zenoh_config: ...}``.
    """

    name = "zenoh-io"

    def __init__(
        self,
        node_id: str = "io1",
        *,
        connect: Sequence[str] = ("tcp/127.0.0.1:7460",),
        listen: Sequence[str] = (),
        deadline_s: float = 0.0005,
        connect_timeout_s: float = 5.0,
        max_missed: int = 0,
        zenoh_config: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.node_id = validate_stage_id(node_id)
        if isinstance(connect, str) or isinstance(listen, str):
            raise ValidationError("connect and listen are lists of endpoints", field="connect")
        self.connect = list(connect)
        self.listen = list(listen)
        for field, value in (("deadline_s", deadline_s), ("connect_timeout_s", connect_timeout_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValidationError(f"{field} = {value} must be > 0", field=field)
        self.deadline_s = float(deadline_s)
        self.connect_timeout_s = float(connect_timeout_s)
        if int(max_missed) != max_missed or max_missed < 0:
            raise ValidationError(
                f"max_missed = {max_missed} must be an integer >= 0", field="max_missed"
            )
        self.max_missed = int(max_missed)
        self.zenoh_config = None if zenoh_config is None else Path(zenoh_config)
        self.timeouts = 0  # samples that missed their deadline
        self._missed = 0  # consecutive ones
        self._session = None
        self._pub = None
        self._sub = None
        self._seq = 0  # sequence number of the next command
        self._expect = 0  # sequence number of the sensors read() wants
        self._latest: tuple | None = None
        self._cond = threading.Condition()

    # ------------------------------------------------------------------ Driver hooks

    def _on_sample(self, sample) -> None:
        try:
            msg = decode_io_sensors(sample.payload.to_bytes())
        except ValidationError:
            return  # a malformed sample is a missing one
        with self._cond:
            self._latest = msg
            self._cond.notify()

    def _send(self, u_v: float, flags: int) -> None:
        if self._enabled:
            flags |= IO_ENABLE
        self._pub.put(encode_io_command(self._seq, u_v, flags, self.sample_rate_hz))

    def _open(self, sample_rate_hz: float) -> None:
        import zenoh

        self._session = zenoh.open(zenoh_peer_config(self.listen, self.connect, self.zenoh_config))
        try:
            self._pub = self._session.declare_publisher(
                io_command_key(self.node_id),
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._sub = self._session.declare_subscriber(
                io_sensors_key(self.node_id), self._on_sample
            )
            self._sync()
        except BaseException:
            self._close()
            raise

    def _sync(self) -> None:
        """Ask for the current sensors until the node answers (connection set-up)."""
        import time

        give_up = time.monotonic() + self.connect_timeout_s
        while True:
            self._seq += 1
            self._expect = self._seq
            self._send(0.0, IO_SYNC)
            if self._wait(0.1):
                self._seq += 1
                return
            if time.monotonic() > give_up:
                raise LsctlTimeoutError(
                    f"io node {self.node_id!r} did not answer within {self.connect_timeout_s} s "
                    f"(connect {self.connect}, listen {self.listen})",
                    field="node_id",
                )

    def _wait(self, timeout_s: float) -> bool:
        """Wait for the sample numbered ``_expect``; copy it into :attr:`sensors`."""
        want = self._expect
        with self._cond:
            msg = self._latest
            if msg is None or msg[0] != want:
                self._cond.wait_for(
                    lambda: self._latest is not None and self._latest[0] >= want, timeout_s
                )
                msg = self._latest
        if msg is None or msg[0] != want:
            return False
        s = self.sensors
        _, s.base_m, s.accel_v, s.tip_m, s.base_true_m, s.ok, s.reason = msg
        return True

    def _read(self, sensors: Sensors) -> None:
        if self._wait(self.deadline_s):
            self._missed = 0
            return
        self.timeouts += 1
        self._missed += 1
        if self._missed > self.max_missed:
            sensors.ok = False
            sensors.reason = "io timeout"

    def _write(self, u_v: float) -> None:
        self._send(u_v, IO_STEP)
        self._seq += 1
        self._expect = self._seq

    def _set_enabled(self, enabled: bool) -> None:
        if self._pub is None:
            return
        # applied by the node at once, without stepping or answering
        flags = IO_ENABLE if enabled else 0
        self._pub.put(encode_io_command(self._seq, 0.0, flags, self.sample_rate_hz))

    def _close(self) -> None:
        for entity in (self._sub, self._pub):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self._sub = self._pub = None
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None
