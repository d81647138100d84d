"""A TCP relay the tests control: put it between a Zenoh peer and the port it dials.

``Relay(upstream_port)`` listens on 127.0.0.1 (a free port, :attr:`port`) and
forwards every accepted connection to ``127.0.0.1:upstream_port``, both ways.
:meth:`cut` closes every relayed connection and refuses new ones (they are
accepted and closed at once) until :meth:`restore`; :meth:`cut_for` does both
around a sleep. The network between two processes is cut without touching them.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time

__all__ = ["Relay"]

_BUF = 65536


class Relay:
    """Forward ``127.0.0.1:port`` → ``127.0.0.1:upstream_port`` until cut or closed.

    Parameters
    ----------
    upstream_port : int
        The port the relay forwards to (a target's ``tcp/127.0.0.1:PORT``).
    """

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = int(upstream_port)
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.setblocking(False)
        self.port = int(self._listener.getsockname()[1])
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._peer: dict[socket.socket, socket.socket] = {}
        self._lock = threading.Lock()
        self._cut = False
        self._dropped: threading.Event | None = None  # set by the thread after a cut
        self._closed = False
        self.accepted = 0
        self.refused = 0
        self.bytes_forwarded = 0
        self._thread = threading.Thread(target=self._run, name="test-relay", daemon=True)
        self._thread.start()

    @property
    def endpoint(self) -> str:
        """``tcp/127.0.0.1:<port>``: what the dialing peer connects to."""
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def connections(self) -> int:
        """Relayed connections open now."""
        with self._lock:
            return len(self._peer) // 2

    def cut(self) -> None:
        """Close every relayed connection; refuse new ones until :meth:`restore`.

        Returns once the relay's thread has closed them.
        """
        done = threading.Event()
        with self._lock:
            self._cut = True
            self._dropped = done
        if not done.wait(5.0) and self._thread.is_alive():
            raise RuntimeError("relay thread did not close its connections")

    def restore(self) -> None:
        """Accept and relay connections again."""
        with self._lock:
            self._cut = False

    def cut_for(self, seconds: float) -> None:
        """:meth:`cut`, sleep ``seconds`` [s], :meth:`restore`."""
        self.cut()
        time.sleep(seconds)
        self.restore()

    def close(self) -> None:
        """Stop relaying; close everything. Idempotent."""
        if self._closed:
            return
        self.cut()
        self._closed = True
        self._thread.join(timeout=5.0)
        with contextlib.suppress(OSError):
            self._listener.close()
        self._sel.close()

    def __enter__(self) -> Relay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _run(self) -> None:
        while True:
            with self._lock:
                dropped, self._dropped = self._dropped, None
                socks = list(self._peer) if dropped is not None else []
            for sock in socks:
                self._drop(sock)
            if dropped is not None:
                dropped.set()
            if self._closed:
                return
            for key, _ in self._sel.select(timeout=0.02):
                sock = key.fileobj
                if sock is self._listener:
                    self._accept()
                else:
                    self._forward(sock)

    def _accept(self) -> None:
        try:
            down, _ = self._listener.accept()
        except BlockingIOError:
            return
        with self._lock:
            cut = self._cut
        if cut:
            self.refused += 1
            down.close()
            return
        try:
            up = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=2.0)
        except OSError:
            self.refused += 1
            down.close()
            return
        for s in (down, up):
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._peer[down] = up
            self._peer[up] = down
        self._sel.register(down, selectors.EVENT_READ, None)
        self._sel.register(up, selectors.EVENT_READ, None)
        self.accepted += 1

    def _forward(self, sock: socket.socket) -> None:
        with self._lock:
            other = self._peer.get(sock)
        if other is None:
            return
        try:
            data = sock.recv(_BUF)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return
        try:
            other.setblocking(True)
            other.sendall(data)
            other.setblocking(False)
            self.bytes_forwarded += len(data)
        except OSError:
            self._drop(sock)

    def _drop(self, sock: socket.socket) -> None:
        with self._lock:
            other = self._peer.pop(sock, None)
            if other is not None:
                self._peer.pop(other, None)
        for s in (sock, other):
            if s is None:
                continue
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._sel.unregister(s)
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()
