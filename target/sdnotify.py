"""systemd's notify protocol in pure Python: ``READY=1`` and the watchdog ping.

Under ``Type=notify`` systemd passes ``NOTIFY_SOCKET`` (a Unix datagram socket,
``@name`` for the abstract namespace); with ``WatchdogSec=`` it also passes
``WATCHDOG_USEC`` (and ``WATCHDOG_PID``). The target says ``READY=1`` once it
serves and then ``WATCHDOG=1`` at half the watchdog interval, but only while
the loop makes progress: a loop that hangs (a driver call that never returns,
a deadlock) stops the pings and systemd restarts the unit
(``Restart=on-failure``), which the host sees as the target going offline and
coming back under the same id. Outside systemd every call is a no-op. This is
the protocol ``sd_notify(3)`` documents; no dependency is needed for it.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["Watchdog", "notify", "watchdog_interval_s"]


def notify(state: str, env: Mapping[str, str] | None = None) -> bool:
    """Send ``state`` (e.g. ``"READY=1"``) to systemd; False when not under systemd.

    Parameters
    ----------
    state : str
        Newline-separated ``KEY=value`` assignments (``READY=1``, ``STATUS=...``,
        ``WATCHDOG=1``, ``STOPPING=1``).
    env : mapping, optional
        Where ``NOTIFY_SOCKET`` is looked up (default ``os.environ``).
    """
    address = (os.environ if env is None else env).get("NOTIFY_SOCKET", "")
    if not address or address[0] not in "/@":
        return False
    if address[0] == "@":  # abstract namespace
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.sendto(state.encode(), address)
    except OSError:
        return False
    return True


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog interval systemd asks for [s], or None (no watchdog for this process)."""
    env = os.environ if env is None else env
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID")
    if usec <= 0 or (pid and pid.isdigit() and int(pid) != os.getpid()):
        return None
    return usec * 1e-6


class Watchdog:
    """Pings ``WATCHDOG=1`` every ``interval_s / 2`` while ``progress()`` changes.

    Parameters
    ----------
    progress : callable
        Returns a value that changes while the process is healthy (the loop's
        sample counter); ``None`` means "alive, nothing to compare" (a virtual
        clock standing still between moves) and pings.
    interval_s : float, optional
        Watchdog interval [s]; default from the environment. Without one
        :meth:`start` does nothing.
    env : mapping, optional
        Environment with ``NOTIFY_SOCKET`` (default ``os.environ``).
    """

    def __init__(
        self,
        progress: Callable[[], Any],
        interval_s: float | None = None,
        env: Mapping[str, str] | None = None,
    ) -> None:
        self._progress = progress
        self._env = env
        self.interval_s = watchdog_interval_s(env) if interval_s is None else interval_s
        self.pings = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Watchdog:
        """Start the ping thread (create it before raising the loop thread's priority)."""
        if self.interval_s is not None and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="lsctl-watchdog", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        last: Any = object()
        while not self._stop.wait(self.interval_s / 2):
            try:
                now = self._progress()
            except Exception:  # a failing probe is a missed ping, not a dead thread
                continue
            if (now is None or now != last) and notify("WATCHDOG=1", self._env):
                self.pings += 1
            last = now

    def stop(self) -> None:
        """End the ping thread; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
