"""The loop/service shared memory (target.shm): ring, channels, status block, segment.

Real shared memory throughout; the stress tests run the writer in a second process
(``multiprocessing`` spawn) while this process reads, as the loop and the service do.
"""

from __future__ import annotations

import multiprocessing
import pickle
import secrets
import struct
import time

import numpy as np
import pytest

from common.errors import NotFoundError, StateError, ValidationError
from common.wire import SAMPLE_DTYPE
from target.shm import (
    H_BELLS,
    H_WRITTEN,
    Channel,
    Doorbell,
    Layout,
    Segment,
    StatusBlock,
    bell_paths,
    segment_name,
)

_SAMPLE = struct.Struct("<QdddddddffIdd")


def _name() -> str:
    return "lsctl-test-" + secrets.token_hex(4)


@pytest.fixture
def seg():
    s = Segment.create(_name(), Layout(ring_slots=64, cmd_slots=16, cmd_slot_bytes=64,
                                       evt_slots=16, evt_slot_bytes=64, hist_bins=8))  # fmt: skip
    yield s
    s.close()
    s.unlink()


def _pack(ring, seq: int) -> None:
    _SAMPLE.pack_into(ring.buf, ring.offset(seq), seq, seq * 1e-3, *([float(seq)] * 6),
                      0.0, 0.0, seq & 0xFF, float(seq), float(-seq))  # fmt: skip


def test_sample_struct_matches_dtype():
    assert _SAMPLE.size == SAMPLE_DTYPE.itemsize


def test_layout_refuses_a_ring_not_a_power_of_two():
    with pytest.raises(ValidationError, match="ring_slots 100 must be a power of two"):
        Layout(ring_slots=100)


def test_ring_reads_back_what_was_written_and_wraps(seg):
    ring = seg.ring
    for seq in range(100):  # 64 slots: wraps once
        _pack(ring, seq)
        ring.publish(seq + 1)
    out, lost = ring.read(40, 100)  # 40..99 is 60 samples, all held (63 at most)
    assert lost == 0
    assert out["seq"].tolist() == list(range(40, 100))
    assert out["t_s"].tolist() == [s * 1e-3 for s in range(40, 100)]
    assert out["base_true_m"].tolist() == [-float(s) for s in range(40, 100)]


def test_ring_reports_overwritten_samples_as_lost(seg):
    ring = seg.ring
    for seq in range(200):
        _pack(ring, seq)
        ring.publish(seq + 1)
    out, lost = ring.read(0, 200)
    # the slot of seq 200 - 64 = 136 is the next to be written: 137..199 are safe
    assert lost == 137
    assert out["seq"][0] == 137 and out["seq"][-1] == 199


def test_ring_read_stops_at_written(seg):
    ring = seg.ring
    for seq in range(10):
        _pack(ring, seq)
    ring.publish(5)
    out, lost = ring.read(0, 10)
    assert lost == 0 and out["seq"].tolist() == [0, 1, 2, 3, 4]


def test_channel_round_trip_all_sizes_and_wrap(seg):
    ch = seg.commands  # 16 slots of 64 bytes
    sent = []
    for k in range(300):
        msg = bytes([k & 0xFF]) * (k % 150)
        assert ch.try_put(msg)
        sent.append(msg)
        got = ch.get()
        assert got == msg
    assert ch.get() is None and ch.empty()


def test_channel_full_returns_false_and_keeps_order(seg):
    ch = seg.events
    msgs = [bytes([i]) * 60 for i in range(16)]  # 64 bytes each with the length: one slot
    assert all(ch.try_put(m) for m in msgs)
    assert not ch.try_put(b"x")  # full: nothing written, nothing lost
    assert [ch.get() for _ in range(16)] == msgs
    assert ch.get() is None


def test_channel_refuses_a_message_larger_than_itself(seg):
    with pytest.raises(ValidationError, match="exceeds the channel's 1020 bytes"):
        seg.commands.try_put(b"x" * 1021)
    assert seg.commands.try_put(b"x" * 1020)  # exactly the whole channel
    assert seg.commands.get() == b"x" * 1020


def test_channel_put_times_out_when_nobody_drains(seg):
    ch = seg.commands
    ch.put(b"x" * 1000, timeout_s=0.1)
    t0 = time.monotonic()
    with pytest.raises(StateError, match="not draining"):
        ch.put(b"y" * 100, timeout_s=0.05)
    assert time.monotonic() - t0 < 1.0


def test_channel_discard_drops_what_waits(seg):
    ch = seg.events
    ch.try_put(b"old")
    ch.try_put(b"older")
    assert ch.discard() == 2
    assert ch.get() is None


def test_status_block_round_trip_and_generation(seg):
    st = seg.status
    assert st.read() is None
    vals = (1, 2, 0.5, 0.25, 0.125, -1.0, 2, 5, 7, 9, 0, 3, 4, 12.5, 0.75, 99)
    st.write(*vals)
    got = st.read()
    assert got["generation"] == 1
    assert tuple(got[n] for n in st.names) == vals
    st.write(*vals)
    assert st.read()["generation"] == 2


def test_status_block_detects_a_write_in_progress(seg):
    st = seg.status
    st.write(*([0] * 16))
    # a writer stopped half-way: begin advanced, end not yet
    struct.pack_into("<Q", st._buf, 0, 2)
    with pytest.raises(StateError, match="raced a write"):
        st.read(retries=3)


def test_attach_sees_the_same_memory_and_layout(seg):
    other = Segment.attach(seg.name)
    try:
        assert other.layout == seg.layout
        seg.ring.publish(7)
        assert other.ring.written == 7
        seg.commands.try_put(b"hello")
        assert other.commands.get() == b"hello"
        seg.tet_bins[3] = 11
        assert other.tet_bins[3] == 11
    finally:
        other.close()


def test_attach_to_nothing_and_create_twice():
    with pytest.raises(NotFoundError, match="no loop process shared memory"):
        Segment.attach(_name())
    s = Segment.create(_name(), Layout(ring_slots=8, hist_bins=0))
    try:
        with pytest.raises(StateError, match="another loop process serves this stage"):
            Segment.create(s.name, Layout(ring_slots=8))
        again = Segment.create(s.name, Layout(ring_slots=16), replace=True)
        assert again.layout.ring_slots == 16
        again.close()
    finally:
        s.close()
        s.unlink()


def test_segment_name_is_stable_and_short(tmp_path):
    a = segment_name("stage1", tmp_path)
    assert a == segment_name("stage1", tmp_path / ".")
    assert a != segment_name("stage1", tmp_path / "x")
    assert len(segment_name("s" * 63, tmp_path)) <= 31


# ---------------------------------------------------------------------------- two processes


def _writer(name: str, n: int, rate_per_ms: int) -> None:
    """Child: write n samples as fast as it can (a burst of rate_per_ms, then yield),
    post every 97th seq as an event, and a status each sample."""
    seg = Segment.attach(name)
    ring, st, ch = seg.ring, seg.status, seg.events
    try:
        for seq in range(n):
            _pack(ring, seq)
            ring.publish(seq + 1)
            if seq % 4 == 0:  # the loop writes one a tick, a few µs of ~1000
                st.write(seq, seq + 1, seq * 1e-3, float(seq), float(seq), -float(seq),
                         2, 1, seq, seq, 0, seq, seq, float(seq), float(seq), seq)  # fmt: skip
            if seq % 97 == 0:
                while not ch.try_put(pickle.dumps(("event", seq, "x" * (seq % 300)))):
                    time.sleep(0)
            if rate_per_ms and seq % rate_per_ms == 0:
                time.sleep(0)
        while not ch.try_put(pickle.dumps(("done", n))):
            time.sleep(0)
    finally:
        seg.close()


@pytest.mark.parametrize("ring_slots", [1 << 16, 256])
def test_two_process_stress_ring_status_events(ring_slots):
    """A writer process against this reader: every sample the reader keeps is the one
    written (its seq and every field), nothing is kept twice, what is missing is
    counted as lost, every status read is one consistent write, every event arrives
    once and in order. A 256-slot ring makes the writer lap the reader often."""
    n = 300_000
    seg = Segment.create(_name(), Layout(ring_slots=ring_slots, evt_slots=64,
                                         evt_slot_bytes=256))  # fmt: skip
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_writer, args=(seg.name, n, 50))
    try:
        proc.start()
        read = lost = kept = 0
        last_seq = -1
        events = []
        statuses = races = 0
        done = False
        deadline = time.monotonic() + 120
        while (not done or read < seg.ring.written) and time.monotonic() < deadline:
            w = seg.ring.written
            if w > read:
                out, lo = seg.ring.read(read, min(w, read + 5000))
                lost += lo
                if len(out):
                    seqs = out["seq"].astype(np.int64)
                    assert seqs[0] > last_seq
                    assert np.all(np.diff(seqs) == 1)
                    f = seqs.astype(float)
                    assert np.array_equal(out["t_s"], f * 1e-3)
                    for name in ("ref_raw_m", "ref_m", "base_m", "accel_v", "u_v", "err_m"):
                        assert np.array_equal(out[name], f)
                    assert np.array_equal(out["flags"], (seqs & 0xFF).astype(np.uint32))
                    assert np.array_equal(out["base_true_m"], -f)
                    last_seq = int(seqs[-1])
                    kept += len(out)
                read = read + lo + len(out)
            try:
                s = seg.status.read()
            except StateError:  # raced a write every time: allowed, never a torn value
                s = None
                races += 1
            if s is not None:
                statuses += 1
                seq = s["tick"]
                assert s["written"] == seq + 1 and s["t_s"] == seq * 1e-3
                assert s["u_v"] == -float(seq) and s["heartbeat_ns"] == seq
            while (raw := seg.events.get()) is not None:
                msg = pickle.loads(raw)
                if msg[0] == "done":
                    done = True
                else:
                    events.append(msg[1])
                    assert msg[2] == "x" * (msg[1] % 300)
        proc.join(30)
        assert proc.exitcode == 0
        assert done
        assert kept + lost == n
        assert events == list(range(0, n, 97))
        assert statuses > 0
        if ring_slots >= n:
            assert lost == 0
    finally:
        if proc.is_alive():
            proc.kill()
        seg.close()
        seg.unlink()


def test_status_block_alone(seg):
    """StatusBlock over a private buffer (no segment): the same protocol."""
    buf = memoryview(bytearray(256))
    st = StatusBlock(buf)
    st.write(*range(16))
    assert st.read()["overruns"] == 10
    assert seg.header[H_WRITTEN] == 0


def test_channel_size_for():
    assert Channel.size_for(16, 64) == 64 + 16 * 64


# ---------------------------------------------------------------------------- doorbells


def test_doorbells_exist_with_the_segment_and_go_with_its_name(seg):
    assert seg.header[H_BELLS] == 1
    assert seg.to_loop.active and seg.to_service.active
    to_loop, to_service = bell_paths(seg.name)
    assert to_loop.exists() and to_service.exists()
    other = Segment.attach(seg.name)  # a (re)attaching service opens the same FIFOs
    try:
        assert other.to_loop.active and other.to_service.active
        other.to_loop.ring()
        assert seg.to_loop.wait(1.0)
        seg.to_service.ring()
        assert other.to_service.wait(1.0)
    finally:
        other.close()
    seg.unlink()
    assert not to_loop.exists() and not to_service.exists()


def test_doorbell_wait_times_out_unrung_and_drains_every_ring(seg):
    bell = seg.to_service
    t0 = time.monotonic()
    assert not bell.wait(0.05)
    waited = time.monotonic() - t0
    assert 0.04 < waited < 1.0  # poll's ms granularity; a loaded machine wakes it late
    for _ in range(10):
        bell.ring()
    assert bell.wait(1.0)
    assert not bell.wait(0.0)  # all ten rings taken by one wait


def test_doorbell_ring_never_blocks_when_nobody_drains(seg):
    """The loop rings without ever waiting: past the FIFO's capacity (64 KiB on
    Linux) a ring is dropped, and the reader still wakes and drains all of it."""
    bell = seg.to_service
    t0 = time.monotonic()
    for _ in range(100_000):
        bell.ring()
    assert time.monotonic() - t0 < 10.0
    assert bell.wait(0.0)
    assert not bell.wait(0.0)


def test_doorbell_without_a_fifo_polls():
    bell = Doorbell(None, poll_s=0.001)
    assert not bell.active
    bell.ring()  # nothing, no error
    t0 = time.monotonic()
    assert bell.wait(10.0)  # "look at the channel": after poll_s, not the timeout
    assert time.monotonic() - t0 < 1.0


def test_attach_without_doorbells_polls(seg):
    """A segment whose loop made no FIFOs (``H_BELLS`` 0): the attacher polls."""
    seg.header[H_BELLS] = 0
    other = Segment.attach(seg.name)
    try:
        assert not other.to_loop.active and not other.to_service.active
        assert other.to_service.poll_s == 0.0005 and other.to_loop.poll_s == 0.0002
    finally:
        other.close()


def _pong(name: str, n: int) -> None:
    """Child: answer each command on the event channel as the loop does: wait on the
    doorbell, drain the channel, post, ring."""
    seg = Segment.attach(name)
    try:
        got = 0
        while got < n:
            seg.to_loop.wait(5.0)
            while (raw := seg.commands.get()) is not None:
                assert seg.events.try_put(raw)
                seg.to_service.ring()
                got += 1
    finally:
        seg.close()


def test_doorbells_between_two_processes_lose_no_wake_up(seg):
    """Ping-pong across processes through both doorbells: every message answered,
    none left waiting for a timeout (each wait here is 5 s; the run takes far less)."""
    n = 300
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_pong, args=(seg.name, n))
    proc.start()
    try:
        t0 = time.monotonic()
        for i in range(n):
            assert seg.commands.try_put(str(i).encode())
            seg.to_loop.ring()
            while (raw := seg.events.get()) is None:
                assert seg.to_service.wait(5.0), f"message {i}: no ring in 5 s"
            assert raw == str(i).encode()
        assert time.monotonic() - t0 < 60.0
        proc.join(10)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
