"""The server side of socketcand's TCP protocol (rawmode), bridging clients to one CAN bus.

socketcand (github.com/linux-can/socketcand) serves a SocketCAN bus over TCP with an
ASCII protocol; python-can's ``socketcand`` interface is its client. This module is
the server, so that a drive emulator and a target can be separate processes joined
by a real CAN-over-TCP link on loopback. What a client sees, in order::

    server: < hi >
    client: < open can0 >        server: < ok >   (another channel: < error ... >)
    client: < rawmode >          server: < ok >
    client: < send 181 8 1 2 3 4 5 6 7 8 >        (id in hex, length, data bytes in hex)
    server: < frame 181 1734512345.000123 0102030405060708 >

A frame a client sends goes to the local bus (:attr:`on_frame`, the emulator's CAN
node) and to every other client in rawmode, as on a wire (the sender does not get
its own frame back, as a SocketCAN raw socket by default). Frames the local node
sends (:meth:`send_frame`) go to every client. ``< echo >`` is answered with
``< echo >``. Standard identifiers are written with 3 hex digits, extended ones with
8 (python-can tells them apart by that length).
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable

__all__ = ["SocketcandServer", "format_frame", "parse_send"]

#: Longest command a client may send without a closing ``>`` (socketcand's own is 200+).
_MAX_PENDING = 4096
#: A new client gets frames from this long after its ``rawmode`` was acknowledged [s].
_JOIN_S = 0.05


def format_frame(can_id: int, data: bytes, timestamp_s: float) -> bytes:
    """The ``< frame ... >`` line for one CAN frame (socketcand's rawmode output)."""
    ident = f"{can_id:08X}" if can_id > 0x7FF else f"{can_id:03X}"
    return f"< frame {ident} {timestamp_s:.6f} {bytes(data).hex().upper()} >".encode("ascii")


def parse_send(text: str) -> tuple[int, bytes]:
    """``(can_id, data)`` of a ``< send ID LEN B0 B1 ... >`` command.

    Raises
    ------
    ValueError
        Not a well-formed send command (wrong length, bad hex, more than 8 bytes).
    """
    parts = text.strip("<> ").split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send command: {text!r}")
    can_id = int(parts[1], 16)
    length = int(parts[2], 16)
    data = bytes(int(b, 16) for b in parts[3:])
    if length != len(data) or length > 8 or not 0 <= can_id <= 0x1FFFFFFF:
        raise ValueError(f"malformed send command: {text!r}")
    return can_id, data


class _Client:
    __slots__ = ("lock", "raw", "ready_s", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.lock = threading.Lock()
        self.raw = False
        self.ready_s = 0.0

    def send(self, payload: bytes) -> bool:
        try:
            with self.lock:
                self.sock.sendall(payload)
            return True
        except OSError:
            return False


class SocketcandServer:
    """A socketcand server on ``host:port`` for one channel.

    Parameters
    ----------
    on_frame : callable
        ``on_frame(can_id, data)`` for every frame a client sends (on that client's
        thread; the callee serialises as it needs).
    host : str
        Address to listen on (tests: 127.0.0.1).
    port : int
        TCP port; 0 picks a free one (see :attr:`port` after :meth:`start`).
    channel : str
        The bus name clients must ``open`` (socketcand's interface name).
    """

    def __init__(
        self,
        on_frame: Callable[[int, bytes], None],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        channel: str = "can0",
    ) -> None:
        self.on_frame = on_frame
        self.host = host
        self.port = int(port)
        self.channel = channel
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self._stopped = threading.Event()
        self.frames_in = 0

    # ------------------------------------------------------------------ serving

    def start(self) -> None:
        """Bind, listen and accept clients on a daemon thread."""
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(8)
        self.port = s.getsockname()[1]
        self._listener = s
        threading.Thread(target=self._accept, name="socketcand-accept", daemon=True).start()

    def _accept(self) -> None:
        while not self._stopped.is_set():
            try:
                sock, _ = self._listener.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client = _Client(sock)
            threading.Thread(
                target=self._serve, args=(client,), name="socketcand-client", daemon=True
            ).start()

    def _serve(self, client: _Client) -> None:
        client.send(b"< hi >")
        buf = ""
        try:
            while True:
                try:
                    chunk = client.sock.recv(4096)
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk.decode("ascii", errors="replace")
                while True:
                    start = buf.find("<")
                    end = buf.find(">", start + 1) if start >= 0 else -1
                    if start < 0:
                        buf = ""
                        break
                    if end < 0:
                        buf = buf[start:] if len(buf) - start < _MAX_PENDING else ""
                        break
                    self._command(client, buf[start : end + 1])
                    buf = buf[end + 1 :]
        finally:
            with self._lock:
                if client in self._clients:
                    self._clients.remove(client)
            with contextlib.suppress(OSError):
                client.sock.close()

    def _command(self, client: _Client, text: str) -> None:
        words = text.strip("<> ").split()
        if not words:
            return
        cmd = words[0]
        if client.raw and cmd == "send":
            try:
                can_id, data = parse_send(text)
            except ValueError:
                client.send(b"< error malformed send >")
                return
            self.frames_in += 1
            client.ready_s = 0.0  # it sends: its handshake is over
            self._forward(can_id, data, exclude=client)
            self.on_frame(can_id, data)
        elif cmd == "open":
            if len(words) == 2 and words[1] == self.channel:
                client.send(b"< ok >")
            else:
                client.send(b"< error could not open bus >")
        elif cmd == "rawmode":
            client.raw = True
            # python-can reads "< ok >" with one recv() and compares it whole: frames
            # start _JOIN_S later (or at its first frame), so none shares that read.
            client.ready_s = time.monotonic() + _JOIN_S
            client.send(b"< ok >")
            with self._lock:
                self._clients.append(client)
        elif cmd == "echo":
            client.send(b"< echo >")
        else:
            client.send(b"< error unknown command >")

    def _forward(self, can_id: int, data: bytes, exclude: _Client | None) -> None:
        line = format_frame(can_id, data, time.time())
        now = time.monotonic()
        with self._lock:
            clients = [c for c in self._clients if c is not exclude and c.ready_s <= now]
        for c in clients:
            c.send(line)

    def send_frame(self, can_id: int, data: bytes) -> None:
        """Put a frame of the local node on the bus: every client in rawmode gets it."""
        self._forward(can_id, data, exclude=None)

    @property
    def clients(self) -> int:
        """Clients in rawmode now."""
        with self._lock:
            return len(self._clients)

    def close(self) -> None:
        """Stop accepting and drop every client."""
        self._stopped.set()
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.sock.close()
