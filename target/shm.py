"""Shared memory between the loop process and the service process: one segment, three parts.

The loop process (:mod:`target.loop_proc`) creates one
``multiprocessing.shared_memory`` segment per stage; the service process
attaches to it by name (:func:`segment_name`). Nothing in it takes a lock:
every part has exactly one writer, and a reader that races the writer sees
the race and retries or drops what was overwritten.

Layout (offsets in the header, so a reader needs only the name)::

    header      4096 B  u64 words: magic, version, sizes and offsets, the ring's
                        ``written``, the reader's ``consumed``, pids, heartbeats
    status      256 B   :class:`StatusBlock`, written by the loop after each tick
    histograms  2 x bins x u64: TET and lateness counts (:class:`target.stats.Histogram`)
    commands    :class:`Channel`, service → loop (the mailbox the loop drains
                between ticks)
    events      :class:`Channel`, loop → service (replies, events, snapshots)
    ring        slots x :data:`SAMPLE_DTYPE` records (:class:`SampleRing`)

Two doorbells (:class:`Doorbell`) go with it, one a direction, so neither side polls
the channels: named FIFOs next to the segment (``/dev/shm/<name>.to-loop``,
``.to-service``) that the writer of a channel rings after it posted, and the reader
waits on with ``poll`` when it has nothing else to do. Named, so a restarted service
opens the same ones (:meth:`Segment.attach`); header word ``H_BELLS`` says they exist
(else both sides poll, as on a system without FIFOs).

Memory ordering: the writers store the data, then the counter that publishes
it (an aligned 8-byte store through a ``memoryview`` cast to ``Q``); readers
load the counter, then the data, then the counter again. That is correct on
x86-64, whose stores are seen in program order and whose loads are not
reordered with other loads (TSO). Weaker CPUs (aarch64) would need barriers
that Python cannot emit; the loop process refuses to start there
(:func:`require_tso`).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import select
import struct
import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from common.errors import StateError, ValidationError
from common.wire import SAMPLE_DTYPE

__all__ = [
    "HEADER_BYTES",
    "MAGIC",
    "STATUS_FIELDS",
    "Channel",
    "Doorbell",
    "Layout",
    "SampleRing",
    "Segment",
    "StatusBlock",
    "bell_paths",
    "require_tso",
    "segment_name",
]

MAGIC = int.from_bytes(b"LSCTLSHM", "little")
VERSION = 1
HEADER_BYTES = 4096
_RECORD = SAMPLE_DTYPE.itemsize

# Header words (u64 index into the header).
H_MAGIC = 0
H_VERSION = 1
H_TOTAL = 2  # segment size [bytes]
H_RING_SLOTS = 3
H_CMD_SLOTS = 4
H_CMD_SLOT_BYTES = 5
H_EVT_SLOTS = 6
H_EVT_SLOT_BYTES = 7
H_HIST_BINS = 8
H_WRITTEN = 16  # ring: samples written (the next sample's seq); loop writes
H_CONSUMED = 17  # ring: samples the service has taken (virtual-clock back-pressure)
H_READER_LEAD = 18  # virtual clock: how far the loop may run ahead of consumed [samples]
H_LOOP_PID = 19
H_SERVICE_PID = 20
H_SERVICE_HB_NS = 21  # service: time.monotonic_ns() of its last sign of life
H_LOOP_READY = 22  # 1 once the loop ticks; 2 after it shut down cleanly
H_T0_NS = 23  # the loop clock's deadline 0 on time.monotonic_ns() (0: virtual clock)
H_ATTACH = 24  # incremented by each service that attaches (a new consumer)
H_EVT_DROPPED = 25  # loop: events it could not post (the channel was full)
H_BELLS = 26  # 1: the doorbell FIFOs next to the segment exist (the loop made them)

_STATUS_BYTES = 256
_ALIGN = 64


def _align(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


def require_tso() -> None:
    """Refuse to run the lock-free protocol on a CPU without total store order.

    Raises
    ------
    StateError
        The machine is not x86-64 (its name given).
    """
    machine = platform.machine().lower()
    if machine not in ("x86_64", "amd64"):
        raise StateError(
            f"the loop process needs x86-64 store ordering for its shared memory; "
            f"this machine is {machine!r} (set loop_process: false)",
            field="loop_process",
        )


def segment_name(stage_id: str, data_dir: Path) -> str:
    """The segment's name for ``stage_id`` on ``data_dir``: a restarted service finds it.

    ``lsctl-<stage>-<8 hex digits of the resolved data directory>``, within the
    31 characters macOS allows (Linux allows 255); the stage id is cut to fit.
    """
    digest = hashlib.sha1(str(Path(data_dir).resolve()).encode()).hexdigest()[:8]
    return f"lsctl-{stage_id[:16]}-{digest}"


# ---------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class Layout:
    """Sizes of a segment's parts; offsets follow from them.

    Parameters
    ----------
    ring_slots : int
        Samples the ring holds (a power of two).
    cmd_slots, cmd_slot_bytes : int
        The command channel: slots and bytes per slot (a message takes whole slots).
    evt_slots, evt_slot_bytes : int
        The same for the event channel.
    hist_bins : int
        Bins of each timing histogram.
    """

    ring_slots: int = 1 << 17
    cmd_slots: int = 512
    cmd_slot_bytes: int = 4096
    evt_slots: int = 1024
    evt_slot_bytes: int = 1024
    hist_bins: int = 0

    def __post_init__(self) -> None:
        n = self.ring_slots
        if n <= 0 or n & (n - 1):
            raise ValidationError(f"ring_slots {n} must be a power of two", field="ring_slots")
        for name in ("cmd_slots", "cmd_slot_bytes", "evt_slots", "evt_slot_bytes"):
            if getattr(self, name) < 8:
                raise ValidationError(f"{name} {getattr(self, name)} must be >= 8", field=name)

    @property
    def status_offset(self) -> int:
        return HEADER_BYTES

    @property
    def hist_offset(self) -> int:
        return self.status_offset + _STATUS_BYTES

    @property
    def cmd_offset(self) -> int:
        return _align(self.hist_offset + 2 * 8 * self.hist_bins)

    @property
    def evt_offset(self) -> int:
        return _align(self.cmd_offset + Channel.size_for(self.cmd_slots, self.cmd_slot_bytes))

    @property
    def ring_offset(self) -> int:
        return _align(self.evt_offset + Channel.size_for(self.evt_slots, self.evt_slot_bytes))

    @property
    def total_bytes(self) -> int:
        return self.ring_offset + self.ring_slots * _RECORD


# ---------------------------------------------------------------------------- the ring


class SampleRing:
    """Single-producer/single-consumer ring of :data:`SAMPLE_DTYPE` records.

    The writer (the loop) packs sample ``seq`` into slot ``seq % slots`` (its
    :attr:`buf` takes ``struct.pack_into``), then publishes ``written = seq + 1``.
    It never waits for the reader. The reader copies a range out and checks it
    afterwards: a slot whose sample may have been overwritten while it was
    copied (``seq <= written_after - slots``), or whose ``seq`` field is not the
    one expected, is dropped and counted as lost.

    Parameters
    ----------
    buf : memoryview
        ``slots * itemsize`` bytes.
    header : memoryview
        The segment header as u64 words.
    slots : int
        Records the ring holds (power of two).
    """

    def __init__(self, buf: memoryview, header: memoryview, slots: int) -> None:
        self.buf = buf
        self._hdr = header
        self.slots = slots
        self._mask = slots - 1
        self._records = np.frombuffer(buf, dtype=SAMPLE_DTYPE)

    # writer
    def publish(self, written: int) -> None:
        """Make samples below ``written`` visible to the reader (writer only)."""
        self._hdr[H_WRITTEN] = written

    @property
    def written(self) -> int:
        """Samples published so far: the next sample's ``seq``."""
        return self._hdr[H_WRITTEN]

    def offset(self, seq: int) -> int:
        """Byte offset of sample ``seq``'s slot in :attr:`buf`."""
        return (seq & self._mask) * _RECORD

    # reader
    def read(self, start: int, stop: int) -> tuple[np.ndarray, int]:
        """Copy samples ``start`` ≤ seq < ``stop`` (``stop`` capped at :attr:`written`).

        Returns
        -------
        records : ndarray of SAMPLE_DTYPE
            A copy of the samples that were intact, in ``seq`` order (a suffix of
            the range: the writer overwrites the oldest first).
        lost : int
            Samples of the range that were overwritten before or while they were copied.
        """
        w = self._hdr[H_WRITTEN]
        stop = min(stop, w)
        if stop <= start:
            return np.zeros(0, SAMPLE_DTYPE), 0
        first = max(start, w - self.slots + 1)  # older ones are gone already
        lost = first - start
        i, j = first & self._mask, ((stop - 1) & self._mask) + 1
        if stop - first <= 0:
            return np.zeros(0, SAMPLE_DTYPE), lost
        if i < j:
            out = self._records[i:j].copy()
        else:  # wraps the end of the ring
            out = np.concatenate((self._records[i:], self._records[:j]))
        w2 = self._hdr[H_WRITTEN]
        oldest_ok = max(first, w2 - self.slots + 1)
        if oldest_ok > first:  # the writer lapped the copy's head
            cut = min(oldest_ok - first, len(out))
            out = out[cut:]
            lost += cut
            first += cut
        if len(out):
            expect = np.arange(first, first + len(out), dtype=np.uint64)
            bad = out["seq"] != expect
            if bad.any():  # torn (should not happen once w2 has been checked)
                keep = np.flatnonzero(bad)[-1] + 1
                lost += int(keep)
                out = out[keep:]
        return out, lost


# ---------------------------------------------------------------------------- channels


class Channel:
    """Single-producer/single-consumer message channel in fixed-size slots.

    A message is ``u32 length | bytes``, padded to whole slots and written at
    ``head``; the producer advances ``head`` by its slots only after the whole
    message is written, so the consumer sees a message all or nothing. The
    consumer advances ``tail``. Neither side waits: :meth:`try_put` returns
    False when the channel is full, :meth:`get` None when it is empty.

    Parameters
    ----------
    buf : memoryview
        ``Channel.size_for(slots, slot_bytes)`` bytes.
    slots, slot_bytes : int
        Number of slots and bytes per slot.
    """

    _CTRL = 64  # head and tail, each on its own 32 bytes

    def __init__(self, buf: memoryview, slots: int, slot_bytes: int) -> None:
        self._ctl = buf[: self._CTRL].cast("Q")  # [0] head (producer), [4] tail (consumer)
        self._data = buf[self._CTRL : self._CTRL + slots * slot_bytes]
        self.slots = slots
        self.slot_bytes = slot_bytes
        self._bytes = slots * slot_bytes
        #: Largest message [bytes].
        self.max_message_bytes = self._bytes - 4

    @staticmethod
    def size_for(slots: int, slot_bytes: int) -> int:
        """Bytes a channel of ``slots`` x ``slot_bytes`` takes."""
        return Channel._CTRL + slots * slot_bytes

    @property
    def head(self) -> int:
        return self._ctl[0]

    @property
    def tail(self) -> int:
        return self._ctl[4]

    def empty(self) -> bool:
        """True when no message waits."""
        ctl = self._ctl
        return ctl[0] == ctl[4]

    def try_put(self, data: bytes) -> bool:
        """Post one message (producer only); False if it does not fit now.

        Raises
        ------
        ValidationError
            The message is larger than the whole channel (``max_message_bytes``).
        """
        n = len(data)
        if n > self.max_message_bytes:
            raise ValidationError(
                f"message of {n} bytes exceeds the channel's {self.max_message_bytes} bytes",
                field="payload",
            )
        need = (n + 4 + self.slot_bytes - 1) // self.slot_bytes
        ctl = self._ctl
        head = ctl[0]
        if self.slots - (head - ctl[4]) < need:
            return False
        pos = (head % self.slots) * self.slot_bytes
        self._write(pos, struct.pack("<I", n))
        self._write((pos + 4) % self._bytes, data)
        ctl[0] = head + need  # publish: after the bytes
        return True

    def put(self, data: bytes, timeout_s: float) -> None:
        """Post one message, waiting up to ``timeout_s`` [s] for room (service side only).

        Raises
        ------
        StateError
            Still no room after ``timeout_s`` (the consumer is not draining).
        """
        deadline = time.monotonic() + timeout_s
        while not self.try_put(data):
            if time.monotonic() > deadline:
                raise StateError(
                    f"channel full for {timeout_s} s: the loop process is not draining",
                    field="loop",
                )
            time.sleep(0.0002)

    def get(self) -> bytes | None:
        """Take the next message (consumer only); None if there is none."""
        ctl = self._ctl
        tail = ctl[4]
        if ctl[0] == tail:
            return None
        pos = (tail % self.slots) * self.slot_bytes
        (n,) = struct.unpack("<I", self._read(pos, 4))
        if n > self.max_message_bytes:  # cannot happen with one producer; never read past
            ctl[4] = ctl[0]
            return None
        data = self._read((pos + 4) % self._bytes, n)
        ctl[4] = tail + (n + 4 + self.slot_bytes - 1) // self.slot_bytes
        return data

    def discard(self) -> int:
        """Drop every waiting message (a newly attached consumer); returns how many slots."""
        ctl = self._ctl
        dropped = ctl[0] - ctl[4]
        ctl[4] = ctl[0]
        return dropped

    def _write(self, pos: int, data: bytes) -> None:
        first = min(len(data), self._bytes - pos)
        self._data[pos : pos + first] = data[:first]
        if first < len(data):
            self._data[: len(data) - first] = data[first:]

    def _read(self, pos: int, n: int) -> bytes:
        first = min(n, self._bytes - pos)
        out = bytes(self._data[pos : pos + first])
        if first < n:
            out += bytes(self._data[: n - first])
        return out


# ---------------------------------------------------------------------------- doorbells

_SHM_DIR = Path("/dev/shm")


def bell_paths(name: str) -> tuple[Path, Path] | None:
    """The doorbell FIFOs of segment ``name``: (to the loop, to the service), or None
    where there is no ``/dev/shm`` (the channels are polled there)."""
    if not _SHM_DIR.is_dir() or not hasattr(os, "mkfifo"):
        return None
    return _SHM_DIR / f"{name}.to-loop", _SHM_DIR / f"{name}.to-service"


class Doorbell:
    """A wake-up from one process to another over a named FIFO; ringing never blocks.

    Both ends open the FIFO read-write and non-blocking (Linux allows ``O_RDWR`` on a
    FIFO: the open never waits for the other end, a write never fails with ``EPIPE``,
    a read never sees end-of-file). :meth:`ring` writes one byte; a write that would
    block (64 KiB unread) is dropped: the reader drains everything anyway.
    :meth:`wait` blocks in ``poll`` until a ring or the timeout, then drains the bytes.

    No wake-up is lost: the ringer posts its message, then rings; the waiter drains
    the bell, then the channel. A message posted before the waiter read the channel
    is read there; one posted after rings the bell again, and the next wait returns
    at once (at worst one wake-up too many).

    Without a FIFO (``path`` None, or it cannot be opened) :meth:`ring` does nothing
    and :meth:`wait` sleeps ``poll_s``: the reader polls, as it did before doorbells.

    Parameters
    ----------
    path : Path or None
        The FIFO (made by :meth:`make`).
    poll_s : float
        The polling period without a FIFO [s].
    """

    def __init__(self, path: Path | None, poll_s: float = 0.0005) -> None:
        self.path = path
        self.poll_s = poll_s
        self.fd = -1
        self._poller: select.poll | None = None
        if path is not None:
            with contextlib.suppress(OSError):
                self.fd = os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd >= 0:
            self._poller = select.poll()
            self._poller.register(self.fd, select.POLLIN)

    @property
    def active(self) -> bool:
        """True when this is a FIFO (False: the reader polls)."""
        return self.fd >= 0

    @staticmethod
    def make(path: Path) -> bool:
        """Make the FIFO ``path`` afresh (a stale one removed first); False if impossible."""
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        try:
            os.mkfifo(path, 0o600)
        except OSError:
            return False
        return True

    def ring(self) -> None:
        """Wake the waiter (never blocks; a full or missing FIFO drops the ring)."""
        if self.fd >= 0:
            with contextlib.suppress(OSError):  # BlockingIOError: 64 KiB unread already
                os.write(self.fd, b"\x01")

    def drain(self) -> None:
        """Take every ring so far (never blocks)."""
        if self.fd >= 0:
            with contextlib.suppress(OSError):  # BlockingIOError: empty
                while len(os.read(self.fd, 4096)) == 4096:
                    pass

    def wait(self, timeout_s: float) -> bool:
        """Block until rung or ``timeout_s`` [s] passed, then drain; True if rung.

        Without a FIFO: sleep ``min(timeout_s, poll_s)`` and return True (the caller
        looks at its channel as if rung).
        """
        if self._poller is None:
            if timeout_s > 0:
                time.sleep(min(timeout_s, self.poll_s))
            return True
        ms = max(0, int(timeout_s * 1000.0 + 0.999))  # never a busy spin below 1 ms
        if not self._poller.poll(ms):
            return False
        self.drain()
        return True

    def close(self) -> None:
        """Close this end (idempotent); the FIFO stays for the other side."""
        if self.fd >= 0:
            self._poller = None
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = -1


# ---------------------------------------------------------------------------- status


#: The status block's fields, in order, with their struct codes.
STATUS_FIELDS = (
    ("tick", "Q"),  # the loop clock's tick
    ("written", "Q"),  # samples written
    ("t_s", "d"),  # target time [s]
    ("base_m", "d"),  # encoder reading [m]
    ("hold_m", "d"),  # where the stage holds [m]
    ("u_v", "d"),  # last output [V]
    ("state", "Q"),  # index into target.lifecycle.State
    ("bits", "Q"),  # STATUS_BITS
    ("hold_generation", "Q"),
    ("ticks", "Q"),  # ticks counted by the timing statistics
    ("overruns", "Q"),
    ("tet_count", "Q"),
    ("late_count", "Q"),
    ("tet_max_us", "d"),
    ("late_max_us", "d"),
    ("heartbeat_ns", "Q"),  # time.monotonic_ns() when written
)
#: Bits of the status field ``bits``.
STATUS_BITS = {"amp_enabled": 1, "moving": 2, "recording": 4, "stopping": 8}


class StatusBlock:
    """A seqlock of fixed fields the loop writes after each tick; the service reads.

    Layout: ``begin u64 | fields | end u64``. The writer packs all of it with one
    ``struct.pack_into`` (CPython packs the fields front to back), ``begin`` and
    ``end`` both the new generation: ``begin`` is stored before the fields,
    ``end`` after them. The reader loads ``end``, then the fields, then ``begin``;
    equal, they enclose one write; else it retries.
    """

    def __init__(self, buf: memoryview) -> None:
        self._buf = buf
        codes = "".join(c for _, c in STATUS_FIELDS)
        self._all = struct.Struct("<Q" + codes + "Q")
        self._fields = struct.Struct("<" + codes)
        self._begin = struct.Struct("<Q")
        self._end_at = 8 + self._fields.size
        self.names = tuple(n for n, _ in STATUS_FIELDS)
        if self._all.size > len(buf):
            raise ValidationError("status block too small", field="status")
        self._gen = self._begin.unpack_from(buf, self._end_at)[0]  # carry on after a restart
        self.pack_into = self._all.pack_into

    def write(self, *values: float) -> None:
        """Write one status (the loop only): values in :data:`STATUS_FIELDS` order."""
        g = self._gen + 1
        self._gen = g
        self.pack_into(self._buf, 0, g, *values, g)

    def read(self, retries: int = 1000) -> dict | None:
        """The last complete status as a dict, or None if none was written yet.

        Raises
        ------
        StateError
            Every one of ``retries`` attempts raced a write (the writer is
            writing without pause, which the loop never does).
        """
        buf = self._buf
        for k in range(retries):
            if k and not k % 8:
                time.sleep(0)  # let the writer finish its write
            end = self._begin.unpack_from(buf, self._end_at)[0]
            values = self._fields.unpack_from(buf, 8)
            begin = self._begin.unpack_from(buf, 0)[0]
            if begin == end:
                if begin == 0:
                    return None
                out = dict(zip(self.names, values, strict=True))
                out["generation"] = begin
                return out
        raise StateError("status block: every read raced a write", field="status")


# ---------------------------------------------------------------------------- segment


class Segment:
    """The loop/service segment: create it (the loop) or attach to it (the service).

    Use :meth:`create` or :meth:`attach`; :meth:`close` unmaps it, :meth:`unlink`
    removes the name (the creator, on a clean exit).
    """

    def __init__(self, shm: shared_memory.SharedMemory, layout: Layout, owner: bool) -> None:
        self.shm = shm
        self.name = shm.name
        self.layout = layout
        self.owner = owner
        buf = shm.buf
        self.header = buf[:HEADER_BYTES].cast("Q")
        self.status = StatusBlock(buf[layout.status_offset : layout.status_offset + _STATUS_BYTES])
        nb = layout.hist_bins
        hist = buf[layout.hist_offset : layout.hist_offset + 16 * nb].cast("Q")
        self.tet_bins = hist[:nb]
        self.late_bins = hist[nb:]
        cmd_end = layout.cmd_offset + Channel.size_for(layout.cmd_slots, layout.cmd_slot_bytes)
        self.commands = Channel(
            buf[layout.cmd_offset : cmd_end], layout.cmd_slots, layout.cmd_slot_bytes
        )
        evt_end = layout.evt_offset + Channel.size_for(layout.evt_slots, layout.evt_slot_bytes)
        self.events = Channel(
            buf[layout.evt_offset : evt_end], layout.evt_slots, layout.evt_slot_bytes
        )
        ring_end = layout.ring_offset + layout.ring_slots * _RECORD
        self.ring = SampleRing(buf[layout.ring_offset : ring_end], self.header, layout.ring_slots)
        self._views = [self.header, hist, self.tet_bins, self.late_bins]
        #: Rung by the service after it posts a command; the loop waits on it when idle.
        self.to_loop = Doorbell(None, poll_s=0.0002)
        #: Rung by the loop after it posts on the event channel; the link thread waits on it.
        self.to_service = Doorbell(None, poll_s=0.0005)

    def _open_bells(self) -> None:
        """Open both doorbells if the loop made them (``H_BELLS``), else keep polling."""
        paths = bell_paths(self.name)
        if paths is None or self.header[H_BELLS] != 1:
            return
        to_loop, to_service = Doorbell(paths[0], 0.0002), Doorbell(paths[1], 0.0005)
        if to_loop.active and to_service.active:
            self.to_loop, self.to_service = to_loop, to_service
        else:
            to_loop.close()
            to_service.close()

    @classmethod
    def create(cls, name: str, layout: Layout, *, replace: bool = False) -> Segment:
        """Create the segment ``name`` with ``layout``, every page written once.

        Parameters
        ----------
        replace : bool
            Remove a stale segment of that name first (its loop process is gone).

        Raises
        ------
        StateError
            A segment of that name exists and ``replace`` is False.
        """
        if replace:
            with contextlib.suppress(FileNotFoundError):
                old = shared_memory.SharedMemory(name=name)
                old.close()
                old.unlink()
        try:
            shm = shared_memory.SharedMemory(name=name, create=True, size=layout.total_bytes)
        except FileExistsError as err:
            raise StateError(
                f"shared memory {name!r} exists: another loop process serves this stage",
                field="stage_id",
            ) from err
        # Touch every page now: no tick takes a page fault (or a VM host's fault) later.
        np.frombuffer(shm.buf, dtype=np.uint8).fill(0)
        seg = cls(shm, layout, owner=True)
        h = seg.header
        for i, v in (
            (H_VERSION, VERSION),
            (H_TOTAL, layout.total_bytes),
            (H_RING_SLOTS, layout.ring_slots),
            (H_CMD_SLOTS, layout.cmd_slots),
            (H_CMD_SLOT_BYTES, layout.cmd_slot_bytes),
            (H_EVT_SLOTS, layout.evt_slots),
            (H_EVT_SLOT_BYTES, layout.evt_slot_bytes),
            (H_HIST_BINS, layout.hist_bins),
        ):
            h[i] = v
        paths = bell_paths(name)
        if paths is not None and all(Doorbell.make(p) for p in paths):
            h[H_BELLS] = 1
            seg._open_bells()
        h[H_MAGIC] = MAGIC  # last: an attacher sees a complete header or none
        return seg

    @classmethod
    def attach(cls, name: str) -> Segment:
        """Attach to an existing segment (the service).

        The attaching process does not let Python's resource tracker own the
        name: a service that exits must not remove the loop's segment.

        Raises
        ------
        NotFoundError
            No segment of that name.
        StateError
            It is not a complete lsctl segment of this version.
        """
        from common.errors import NotFoundError

        try:
            shm = shared_memory.SharedMemory(name=name)
        except FileNotFoundError as err:
            raise NotFoundError(f"no loop process shared memory {name!r}", field="loop") from err
        except ValueError as err:  # created, not sized yet ("cannot mmap an empty file")
            raise StateError(f"shared memory {name!r} is being created", field="loop") from err
        _untrack(shm)
        hdr = shm.buf[:HEADER_BYTES].cast("Q")
        try:
            if hdr[H_MAGIC] != MAGIC or hdr[H_VERSION] != VERSION:
                raise StateError(
                    f"shared memory {name!r} is not an lsctl segment of version {VERSION}",
                    field="loop",
                )
            layout = Layout(
                ring_slots=hdr[H_RING_SLOTS],
                cmd_slots=hdr[H_CMD_SLOTS],
                cmd_slot_bytes=hdr[H_CMD_SLOT_BYTES],
                evt_slots=hdr[H_EVT_SLOTS],
                evt_slot_bytes=hdr[H_EVT_SLOT_BYTES],
                hist_bins=hdr[H_HIST_BINS],
            )
        finally:
            hdr.release()
        seg = cls(shm, layout, owner=False)
        seg._open_bells()
        return seg

    def close(self) -> None:
        """Unmap (views released first) and close the doorbells. Idempotent."""
        if self.shm is None:
            return
        self.to_loop.close()
        self.to_service.close()
        for obj in (self.status, self.commands, self.events, self.ring):
            for attr in ("_records", "_buf", "_ctl", "_data", "buf"):
                v = obj.__dict__.pop(attr, None)
                if isinstance(v, memoryview):
                    v.release()
        for v in self._views:
            v.release()
        self._views = []
        with contextlib.suppress(BufferError):  # a numpy view still alive: the OS unmaps at exit
            self.shm.close()
        self.shm = None

    def unlink(self) -> None:
        """Remove the segment's name and its doorbells' (creator only; mappings and open
        doorbells stay valid)."""
        with contextlib.suppress(FileNotFoundError):
            shared_memory.SharedMemory(name=self.name).unlink()
        for p in bell_paths(self.name) or ():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()


def _untrack(shm: shared_memory.SharedMemory) -> None:
    """Python < 3.13 registers attached segments with the resource tracker, which
    unlinks them when the attaching process exits; undo that."""
    with contextlib.suppress(Exception):
        from multiprocessing import resource_tracker

        resource_tracker.unregister(shm._name, "shared_memory")
