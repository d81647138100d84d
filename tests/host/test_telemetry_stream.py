"""The SSE telemetry stream end to end: a real target, the host under uvicorn, real sockets.

What a client of ``GET /telemetry/stream`` is promised (``host.telemetry``): nothing
lost while it is slow, a reconnect with ``Last-Event-ID`` resumes with no gap and no
duplicate, and what is lost all the same is reported as ``event: gap`` with counts.

The seq of consecutive points of one stage is 20 samples apart (one point per 20 ms of
target time at 1 kHz); a tick the real-time loop skipped (an overrun) makes one
spacing shorter, never longer, so a spacing over 30 is a lost point.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import socket
import threading
import time

import pytest

from host.http_client import HostClient
from tests._relay import Relay
from tests.host.conftest import TOKEN, kill_stack, start_stack

STEP = 20  # samples per point: 1 kHz target, 50 Hz stream
LOST = 1.5 * STEP  # a spacing above this is a lost point


def _seqs(events: list[dict]) -> list[int]:
    return [p["seq"] for e in events for p in e["points"]]


def _assert_contiguous(seqs: list[int]) -> None:
    spacing = [b - a for a, b in itertools.pairwise(seqs)]
    assert min(spacing) > 0, "a point came twice or out of order"
    assert max(spacing) <= LOST, f"points lost: a spacing of {max(spacing)} samples"


def _sse_blocks(raw: bytes) -> list[tuple[str, str | None, dict]]:
    """``(event, id, data)`` of the events in a raw HTTP/1.1 SSE response (chunked)."""
    body = raw.split(b"\r\n\r\n", 1)[1].decode()
    out = []
    for block in body.split("\n\n"):
        fields = {}
        for line in block.split("\n"):
            if line.startswith(("event: ", "id: ", "data: ")):
                key, value = line.split(": ", 1)
                fields[key] = value
        if "data" in fields:
            out.append(
                (fields.get("event", "message"), fields.get("id"), json.loads(fields["data"]))
            )
    return out


@pytest.mark.slow
def test_a_client_that_stops_reading_loses_nothing(stack):
    # A socket with a 4 KiB receive buffer that stops reading for 4 s: twice the old
    # queue's 2 s window. The stream resumes where it stopped: every point, in order.
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", stack.http_port))
    sock.sendall(b"GET /telemetry/stream?target=sim1 HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    sock.settimeout(0.1)
    raw = bytearray()

    def read_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                raw.extend(sock.recv(65536))

    try:
        read_for(1.0)
        time.sleep(4.0)
        read_for(2.0)
    finally:
        sock.close()
    events = _sse_blocks(bytes(raw))
    assert not [e for e in events if e[0] == "gap"]
    tele = [(i, d) for e, i, d in events if e == "telemetry"]
    seqs = [p["seq"] for _, d in tele for p in d["points"]]
    _assert_contiguous(seqs)
    # 7 s of reading and stalling: at least the 5 s after the history's 2 s.
    assert seqs[-1] - seqs[0] >= 5000
    # Each event's id is the stage's last seq in it.
    for event_id, data in tele:
        assert event_id == f"sim1:{data['points'][-1]['seq']}"


@pytest.mark.slow
def test_reconnect_with_last_event_id_resumes_with_no_gap_and_no_duplicate(client):
    first = [e for e in client.telemetry("sim1", timeout_s=1.0) if e["points"]]
    last_id = first[-1]["id"]
    last_seq = first[-1]["points"][-1]["seq"]
    assert last_id == f"sim1:{last_seq}"
    time.sleep(3.0)  # away for longer than a new client's 2 s of history
    resumed = list(client.telemetry("sim1", timeout_s=1.0, last_event_id=last_id))
    assert not [e for e in resumed if "gap" in e]
    seqs = _seqs(resumed)
    _assert_contiguous([last_seq, *seqs])
    # The first event replays the 3 s away: more than the 100 points a new client gets.
    assert len(resumed[0]["points"]) > 100
    assert seqs[-1] - last_seq >= 3500


@pytest.mark.slow
def test_host_client_reconnects_through_a_cut_connection_without_loss(stack):
    relay = Relay(stack.http_port)
    cut = threading.Timer(1.5, relay.cut_for, (2.0,))
    try:
        with HostClient(f"http://127.0.0.1:{relay.port}", TOKEN) as c:
            cut.start()
            events = list(c.telemetry("sim1", timeout_s=6.0, reconnect=True))
    finally:
        cut.cancel()
        relay.close()
    assert relay.accepted >= 2 and relay.refused >= 1  # it was cut, and reconnected
    assert not [e for e in events if "gap" in e]
    seqs = _seqs(events)
    _assert_contiguous(seqs)
    assert seqs[-1] - seqs[0] >= 6000  # the 2 s of history, then 6 s incl. the 2 s cut


@pytest.mark.slow
def test_a_tiny_buffer_reports_what_it_lost_as_a_gap_event(tmp_path, monkeypatch):
    # 0.1 s of points per client (5): a reconnect's replay of 2 s overflows it.
    monkeypatch.setenv("LSCTL_TELEMETRY_BUFFER_S", "0.1")
    stack = start_stack(tmp_path / "stack")
    try:
        with HostClient(stack.base_url, TOKEN) as c:
            seen: list[dict] = []  # an observer reading all along: every point the host has
            observer = threading.Thread(
                target=lambda: seen.extend(c.telemetry("sim1", timeout_s=5.0)), daemon=True
            )
            observer.start()
            time.sleep(0.5)
            with HostClient(stack.base_url, TOKEN) as c2:
                first = [e for e in c2.telemetry("sim1", timeout_s=0.5) if e["points"]]
                last_id = first[-1]["id"]
                time.sleep(2.0)
                resumed = list(c2.telemetry("sim1", timeout_s=1.0, last_event_id=last_id))
            observer.join(10.0)
    finally:
        kill_stack(stack)
    last_seq = int(last_id.split(":")[1])
    all_seqs = _seqs(seen)
    _assert_contiguous(all_seqs)
    gap_event = resumed[0]
    gap = gap_event["gap"]
    assert gap_event["points"] == [] and gap["target"] == "sim1"
    after = [s for s in all_seqs if s > last_seq]
    # The gap starts at the first point after the id, and counts exactly the points the
    # observer has from there to its to_seq; the id moves past them.
    assert gap["from_seq"] == after[0]
    lost = [s for s in all_seqs if gap["from_seq"] <= s <= gap["to_seq"]]
    assert gap["lost_points"] == len(lost) > 50  # ~2 s of points less the 5 kept
    assert gap_event["id"] == f"sim1:{gap['to_seq']}"
    # The points delivered after it are the 5 that followed, then the live ones.
    delivered = _seqs(resumed[1:])
    assert delivered[:5] == after[len(lost) : len(lost) + 5]
    _assert_contiguous(delivered)
