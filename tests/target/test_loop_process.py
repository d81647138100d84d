"""The loop in a process of its own (target.loop_proc) seen through target.shm_client.

Real processes and real shared memory: the loop process is started by
``LoopClient.start`` as the service starts it; the "service" is this test process
or, where it must die, a child Python process killed with SIGKILL. The simulated
stage is the only mock (of the hardware).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from common.errors import StateError
from common.profiles import make_profile
from common.schemas import DeployCommand, MoveCommand, load_document
from common.wire import FLAG_BITS
from target.config import TargetConfig
from target.deployment import build_active
from target.loop import MoveStart
from target.shm import H_LOOP_PID, segment_name
from target.shm_client import BEAT_S, LoopClient

REPO = Path(__file__).resolve().parents[2]
_REC = FLAG_BITS["recording"]
_SHAPED = FLAG_BITS["shaped"]


def _cfg(tmp_path: Path, **kw) -> TargetConfig:
    # a loaded machine can starve this process's heartbeat for a second: only the
    # host_lost test asks for a short host_lost_s
    kw.setdefault("host_lost_s", 10.0)
    return TargetConfig(
        stage_id="lp" + secrets.token_hex(3), data_dir=tmp_path, loop_process=True, **kw
    )


def _kill(pid: int) -> None:
    with contextlib.suppress(OSError):
        os.kill(pid, signal.SIGKILL)


@pytest.fixture
def start(tmp_path):
    clients: list[LoopClient] = []

    def _start(**kw) -> LoopClient:
        c = LoopClient.start(_cfg(tmp_path, **kw) if kw.get("cfg") is None else kw["cfg"])
        clients.append(c)
        return c

    yield _start
    for c in clients:
        with contextlib.suppress(Exception):
            c.shutdown(timeout_s=5.0)
        c.close()
        _kill(c.pid)


def _move(c: LoopClient, move_id: str, position_m: float, velocity_m_s: float, **kw):
    cmd = MoveCommand(move_id=move_id, position_m=position_m, velocity_m_s=velocity_m_s, **kw)
    profile = make_profile(cmd, c.hold_m, c.active.limits_file)
    ms = MoveStart(cmd, f"run-{move_id}", profile, c.hold_m, {"tag": move_id}, c.hold_generation)
    return c.start_move(ms)


def _run_ended(events: list) -> bool:
    """A run started among ``events`` has ended (a run_end of an earlier run, e.g. the
    one a killed service left open, that comes first does not count)."""
    kinds = [e[1] for e in events]
    if "run_start" not in kinds:
        return "run_end" in kinds
    last_start = len(kinds) - 1 - kinds[::-1].index("run_start")
    return "run_end" in kinds[last_start:]


def _collect(c: LoopClient, until_run_end: bool = True, timeout_s: float = 60.0):
    """Read samples and events as the service does until the run's end."""
    r = c.consumed
    chunks, events = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        w = c.written
        if w > r:
            chunks.append(c.read_samples(r, w))
            r = w
            c.consumed = r
        while not c.events.empty():
            events.append(c.events.get())
        if until_run_end and _run_ended(events) and c.written == r:
            break
        time.sleep(0.001)
    return (np.concatenate(chunks) if chunks else np.zeros(0)), events


def _round_trips_s(c: LoopClient, n: int = 30) -> list[float]:
    """``n`` commands answered by the loop process, one after the other [s each]."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        c.invoke("hello", os.getpid())
        out.append(time.perf_counter() - t0)
    return out


def _wakeups(pid: int) -> int:
    """Context switches of every thread of ``pid`` so far (each sleep and wake-up is one)."""
    n = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            for line in (task / "status").read_text().splitlines():
                if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                    n += int(line.split()[1])
    return n


@pytest.mark.parametrize("virtual", [True, False], ids=["virtual", "real-time"])
def test_an_idle_link_waits_on_its_doorbell_and_commands_ring_through(start, virtual):
    """Nothing polls while idle: the service's link thread wakes about once a beat
    (BEAT_S, 20 ms), not every 0.5 ms, and on the virtual clock the idle loop process
    sleeps on its doorbell as long. Structural counts, not timings: over 2 s a beat
    gives ~100 wake-ups; the bound is 3x that plus 100 (a loaded machine splits waits),
    against ~4000 of a 0.5 ms poll (and ~10 000 of the virtual loop's 0.2 ms). Commands
    still come through at once: each rings the loop, and its reply rings back."""
    c = start(virtual_clock=virtual, spin_us=0)
    assert c.segment.to_loop.active and c.segment.to_service.active
    assert c.beat_s == BEAT_S
    time.sleep(0.3)
    window_s = 2.0
    bound = int(3 * window_s / BEAT_S) + 100
    link0, loop0 = c.link_wakeups, _wakeups(c.pid)
    time.sleep(window_s)
    link, loop = c.link_wakeups - link0, _wakeups(c.pid) - loop0
    assert link <= bound, f"link thread woke {link} times in {window_s} s"
    assert link >= window_s / BEAT_S / 4  # it still beats (the loop's host_lost_s watch)
    if virtual:
        assert loop <= bound, f"idle virtual loop process woke {loop} times in {window_s} s"
    rt = sorted(_round_trips_s(c))
    # a command waits for no beat: the median well under one (the old poll gave ~1 ms)
    assert rt[len(rt) // 2] < BEAT_S / 2, rt
    assert rt[-1] < 1.0, rt


def test_a_move_in_the_loop_process_streams_every_sample_and_event(start):
    c = start(virtual_clock=True)
    assert c.status()["state"] == "ACTIVE"
    reply = _move(c, "m1", 0.1, 0.5)
    samples, events = _collect(c)
    seq = samples["seq"].astype(np.int64)
    assert np.all(np.diff(seq) == 1) and c.lost == 0
    kinds = [(e[1], e[2].get("type") if isinstance(e[2], dict) else None) for e in events]
    assert kinds == [("run_start", None), ("event", "move_start"), ("event", "move_end"),
                     ("run_end", None)]  # fmt: skip
    assert events[0][2] == (reply["run_id"], {"tag": "m1"})  # the metadata stayed here
    assert events[0][0] == reply["start_tick"]
    rec = samples[(samples["flags"] & _REC) != 0]
    # 0.1 m at 0.5 m/s: 0.2 s of ramp plus the default dwell; every tick recorded
    assert len(rec) == events[-1][0] - reply["start_tick"]
    st = c.status()
    assert st["last_move"]["state"] == "done" and st["move"] is None
    assert st["timing"]["ticks"] == c.written
    assert abs(st["position_m"] - 0.1) < 1e-3


def test_the_loop_process_gives_the_in_process_loops_samples_bit_for_bit(start):
    """The same command on the virtual clock: the same samples in both set-ups."""
    from target.clock import VirtualClock
    from target.deployment import default_active
    from target.drivers import get_driver
    from target.loop import Loop

    c = start(virtual_clock=True)
    _move(c, "m1", 0.2, 0.4)
    remote, _ = _collect(c)

    driver = get_driver("sim")
    driver.open(1000.0)
    loop = Loop(driver, VirtualClock(1e-3), default_active(1000.0), stage_id="x", rate_hz=1000.0)
    loop.configure()
    loop.activate()
    cmd = MoveCommand(move_id="m1", position_m=0.2, velocity_m_s=0.4)
    loop.start_move(MoveStart(cmd, "r", make_profile(cmd, loop.hold_m, loop.active.limits_file),
                              loop.hold_m, {}, loop.hold_generation))  # fmt: skip
    loop.clock.start()
    while loop.busy():
        loop.clock.wait_next()
        loop.tick(0.0)
    local = loop.read_samples(0, loop.written)
    driver.close()
    assert len(remote) == len(local)
    assert remote.tobytes() == local.tobytes()


def test_deploys_are_swapped_between_ticks_all_or_nothing(start):
    c = start(virtual_clock=True)
    shaper = load_document((REPO / "examples" / "pickplace.yaml").read_text())
    active = build_active(c.active, DeployCommand(shaper=shaper), c.rate_hz)
    out = c.apply_active(active)
    assert out["active"]["shaper"] == "pickplace"
    assert c.status()["active"]["shaper"] == "pickplace"
    # refused during a move: nothing changes
    _move(c, "m1", 0.3, 0.05, shaper="pickplace")
    cleared = build_active(c.active, DeployCommand(clear_shaper=True), c.rate_hz)
    with pytest.raises(StateError, match="a move is in progress"):
        c.apply_active(cleared)
    samples, _ = _collect(c)
    rec = samples[(samples["flags"] & _REC) != 0]
    assert np.all(rec["flags"] & _SHAPED)
    assert c.status()["active"]["shaper"] == "pickplace"
    assert c.active is active


def test_commands_refused_by_the_loop_come_back_as_the_same_error(start):
    c = start(virtual_clock=True)
    with pytest.raises(StateError, match="reset is only allowed in state FAULT"):
        c.reset()
    c.estop()
    st = c.status()
    assert st["state"] == "FAULT" and st["fault"]["code"] == "estop"
    assert not st["amp_enabled"]
    assert c.reset()["state"] == "ACTIVE"


_SERVICE = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from target.config import TargetConfig
    from target.shm_client import LoopClient
    from target.loop import MoveStart
    from common.schemas import MoveCommand
    from common.profiles import make_profile
    cfg = TargetConfig.model_validate_json(sys.argv[1])
    c = LoopClient.start(cfg)
    cmd = MoveCommand(move_id="slow", position_m=0.3, velocity_m_s=0.01)
    ms = MoveStart(cmd, "run-slow", make_profile(cmd, c.hold_m, c.active.limits_file),
                   c.hold_m, {}, c.hold_generation)
    c.start_move(ms)
    print("moving", c.pid, flush=True)
    time.sleep(600)
    """
)


def test_service_killed_the_loop_faults_host_lost_and_a_new_service_reattaches(start, tmp_path):
    cfg = _cfg(tmp_path, host_lost_s=1.0)
    svc = subprocess.Popen(
        [sys.executable, "-c", _SERVICE, cfg.model_dump_json()], cwd=REPO,
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    loop_pid = None
    try:
        line = svc.stdout.readline()
        assert line.startswith("moving"), line
        loop_pid = int(line.split()[1])
        time.sleep(0.2)
        svc.kill()  # the service dies mid-move
        svc.wait()
        time.sleep(cfg.host_lost_s + 0.5)  # no service for longer than host_lost_s
        t_killed = time.monotonic()
        c = None
        while time.monotonic() - t_killed < 10:
            with contextlib.suppress(StateError):
                c = start(cfg=cfg)  # a new service: attaches to the running loop
                if c.status()["state"] == "FAULT":
                    break
            time.sleep(0.1)
        assert c is not None and c.pid == loop_pid and c.proc is None
        # the reattached service rings and is rung: the loop's doorbells, opened by name
        assert c.segment.to_loop.active and c.segment.to_service.active
        rt = sorted(_round_trips_s(c, 20))
        assert rt[len(rt) // 2] < BEAT_S / 2, rt
        st = c.status()
        assert st["state"] == "FAULT" and st["fault"]["code"] == "host_lost"
        assert st["last_move"]["move_id"] == "slow"
        assert st["last_move"]["state"] == "aborted"
        assert "service process lost" in st["last_move"]["reason"]
        assert not st["amp_enabled"]
        # carries on: reset holds where it stands, and a move runs
        assert c.reset()["state"] == "ACTIVE"
        _move(c, "again", c.hold_m + 0.01, 0.1)
        _, events = _collect(c)
        assert [e[2]["state"] for e in events if e[1] == "event" and e[2]["type"] == "move_end"]
        assert c.status()["last_move"]["state"] == "done"
    finally:
        svc.kill()
        if loop_pid is not None and c is None:
            _kill(loop_pid)


def test_loop_killed_the_service_reports_fault_internal_and_ends_the_run(start):
    c = start(virtual_clock=False)
    _move(c, "slow", 0.3, 0.01)
    time.sleep(0.2)
    assert c.status()["move"] is not None
    os.kill(c.pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while not c.dead and time.monotonic() < deadline:
        time.sleep(0.01)
    assert c.dead
    st = c.status()
    assert st["state"] == "FAULT" and st["fault"]["code"] == "internal"
    assert "loop process" in st["fault"]["message"]
    assert st["loop_process"]["alive"] is False and not st["amp_enabled"]
    _, events = _collect(c, until_run_end=True, timeout_s=2.0)
    ends = [e[2] for e in events if e[1] == "run_end"]
    assert ends == [{"complete": False, "reason": f"internal: {c.dead}"}]
    with pytest.raises(StateError, match="refused: loop process"):
        c.reset()
    # the killed loop's name is taken over by the next loop process
    name = segment_name(c.cfg.stage_id, Path(c.cfg.data_dir))
    c2 = start(cfg=c.cfg)
    assert c2.pid != c.pid and c2.segment.header[H_LOOP_PID] == c2.pid
    assert c2.segment.name == name
