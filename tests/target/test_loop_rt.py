"""The real-time clock's compiled tick (target.loop_rt) gives the Python tick's samples.

Two loops on the simulated stage (the only mock: of the hardware) run the same
commands at the same ticks, one with the compiled tick, one without
(``LSCTL_LOOP_FAST=0``): moves, and the stage holding still between them (the
compiled path holds too: ACTIVE, no move, not recording). The clock is of the
real-time kind (``virtual`` False, so the loop takes the real-time path and
records lateness and TET) but never waits, so both see the same ticks. Every
field of every sample but ``tet_us`` (the host computer's time) must be the same
bit for bit: the kernel does the Python tick's arithmetic in the same order
(IEEE, no fastmath).
"""

from __future__ import annotations

import queue
from pathlib import Path

import numpy as np
import pytest

from common.profiles import make_profile
from common.schemas import DeployCommand, MoveCommand, load_document
from common.wire import FLAG_BITS, SAMPLE_FIELDS
from target import sim_kernel
from target.deployment import build_active, default_active
from target.drivers import get_driver
from target.loop import Loop, MoveStart

REPO = Path(__file__).resolve().parents[2]
_OVERRUN = FLAG_BITS["overrun"]


class _StepClock:
    """A clock of the real-time kind that does not wait: every deadline is now. With
    ``primes`` it calls its ``prime`` hook before every deadline, as RealTimeClock does
    when the sleep leaves time for it."""

    virtual = False

    def __init__(self, period_s: float, primes: bool) -> None:
        self.period_s = period_s
        self.tick = 0
        if primes:
            self.prime = None

    def start(self) -> None:
        self.tick = 0

    def wait_next(self) -> tuple[float, int]:
        self.tick += 1
        prime = getattr(self, "prime", None)
        if prime is not None:
            prime()
        return 0.0, 0


def _loop(fast: bool, monkeypatch, shaped: bool, primes: bool = False) -> Loop:
    monkeypatch.setenv("LSCTL_LOOP_FAST", "1" if fast else "0")
    driver = get_driver("sim")
    driver.open(1000.0)
    clock = _StepClock(1e-3, primes)
    loop = Loop(driver, clock, default_active(1000.0), stage_id="x", rate_hz=1000.0)
    loop.configure()
    loop.activate()
    if shaped:
        shaper = load_document((REPO / "examples" / "pickplace.yaml").read_text())
        loop.apply_active(build_active(loop.active, DeployCommand(shaper=shaper), 1000.0))
    assert loop.enable_rt_fast() is fast
    loop.clock.start()
    return loop


def _command(loop: Loop, fn) -> None:
    """A command through the mailbox, as another thread would send it."""
    loop.mailbox.put((fn, queue.SimpleQueue()))


def _move(loop: Loop, position_m: float, velocity_m_s: float, shaped: bool, **kw) -> None:
    cmd = MoveCommand(
        move_id="m", position_m=position_m, velocity_m_s=velocity_m_s,
        shaper="pickplace" if shaped else None, dwell_s=0.2, **kw,
    )  # fmt: skip
    profile = make_profile(cmd, loop.hold_m, loop.active.limits_file)
    loop.start_move(MoveStart(cmd, "r", profile, loop.hold_m, {}, loop.hold_generation))


def _run(loop: Loop, n: int, actions: dict) -> tuple[np.ndarray, int]:
    """``n`` ticks; ``actions[k](loop)`` before tick ``k``; (samples, ticks compiled)."""
    compiled = 0
    for k in range(n):
        if k in actions:
            actions[k](loop)
        late_s, _ = loop.clock.wait_next()
        if k % 97 == 5:  # a late and skipped-over tick now and then, as the clock reports
            late_s = 12.5e-6 * (k % 7)
            loop._overrun_flag = _OVERRUN
        compiled += loop._rt is not None
        loop.tick(late_s)
    return loop.read_samples(0, loop.written), compiled


def _plant(loop: Loop, index: int, value: float) -> None:
    """Set one word of the simulated stage's kernel buffer, between ticks, without a
    command: a sensor fault the compiled tick meets on its own (the hardware's mock)."""
    loop.driver.plant._b[index] = value


def _deploy_shaper(loop: Loop) -> None:
    shaper = load_document((REPO / "examples" / "pickplace.yaml").read_text())
    loop.apply_active(build_active(loop.active, DeployCommand(shaper=shaper), 1000.0))


def _same(a: np.ndarray, b: np.ndarray) -> None:
    assert len(a) == len(b)
    for name in SAMPLE_FIELDS:
        if name != "tet_us":
            assert a[name].tobytes() == b[name].tobytes(), name


SCENARIOS = {
    # (shaped, ticks, the last move's end, the final state, ticks compiled at least, actions)
    # a move to its end and its dwell, then holding
    "move": (False, 1200, "done", "ACTIVE", 900, {10: lambda lp: _move(lp, 0.2, 0.4, False)}),
    "shaped": (True, 2500, "done", "ACTIVE", 2200,
               {10: lambda lp: _move(lp, 0.15, 0.5, True)}),
    # a stop half-way (a command: the compiled state goes back first)
    "stop": (True, 1200, "aborted", "ACTIVE", 400, {10: lambda lp: _move(lp, 0.3, 0.5, True),
                          400: lambda lp: _command(lp, lambda: lp.stop_move("test"))}),
    # an encoder glitch mid-move: the kernel leaves the tick to Python, which trips
    "fault": (False, 900, "failed", "FAULT", 250, {10: lambda lp: _move(lp, 0.3, 0.5, False),
                           300: lambda lp: _command(
                               lp, lambda: lp.driver.inject_fault("encoder-glitch"))}),
    # the host's watchdog: presence gone mid-move, the stop at its deadline
    "host_lost": (False, 2500, "aborted", "FAULT", 150, {
                                10: lambda lp: _move(lp, 0.3, 0.2, False, host_id="h"),
                                200: lambda lp: _command(
                                    lp, lambda: lp.host_presence("h", False))}),
    # holding only, past the end of the plant's noise block (4096 ticks: the sim kernel
    # raises its refill flag, Python refills, the compiled path comes back)
    "hold": (False, 5000, None, "ACTIVE", 4990, {}),
    # hold -> move -> hold -> shaped move -> hold, the deploy a command while holding
    "hold_move_hold": (False, 3600, "done", "ACTIVE", 3500, {
        5: lambda lp: _move(lp, 0.1, 0.4, False),
        900: lambda lp: _command(lp, lambda: _deploy_shaper(lp)),
        1100: lambda lp: _move(lp, -0.05, 0.5, True)}),
    # a trip while holding that no command announces: an encoder glitch the compiled
    # hold meets (over the card's speed), left to the Python tick, which trips
    "hold_trip": (False, 800, None, "FAULT", 290, {
        300: lambda lp: _plant(lp, sim_kernel.GLITCH_COUNTS, 5000.0)}),
    # a stuck accelerometer while holding is no trip (checked during a move only) and
    # holding does not count its repeats; the move after it trips sensor_stuck
    "hold_accel_stuck": (False, 1500, "failed", "FAULT", 850, {
        50: lambda lp: _plant(lp, sim_kernel.ACCEL_STUCK, 1.0),
        700: lambda lp: _move(lp, 0.3, 0.2, False)}),
    # commands while holding: an E-stop, a reset back to holding, a stop with no move,
    # a fault injected and cleared, then a move
    "hold_commands": (False, 2200, "done", "ACTIVE", 1500, {
        200: lambda lp: _command(lp, lp.estop),
        400: lambda lp: _command(lp, lp.reset),
        600: lambda lp: _command(lp, lambda: lp.stop_move("nothing to stop")),
        700: lambda lp: _command(lp, lambda: lp.driver.inject_fault("accel-stuck")),
        800: lambda lp: _command(lp, lambda: lp.driver.inject_fault("clear")),
        1000: lambda lp: _move(lp, 0.1, 0.5, False)}),
}  # fmt: skip


@pytest.mark.parametrize("primes", [False, True], ids=["unprimed", "primed"])
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_compiled_real_time_tick_gives_the_python_ticks_samples(name, primes, monkeypatch):
    shaped, n, end, state, min_compiled, actions = SCENARIOS[name]
    fast = _loop(True, monkeypatch, shaped, primes)
    slow = _loop(False, monkeypatch, shaped)
    got, compiled = _run(fast, n, actions)
    want, none = _run(slow, n, actions)
    _same(got, want)
    assert none == 0
    assert compiled >= min_compiled  # most ticks ran compiled, holding ones too
    assert fast.lifecycle.state is slow.lifecycle.state
    assert slow.lifecycle.state.value == state
    if end is None:
        assert fast.last_move is None and slow.last_move is None
    else:
        assert slow.last_move is not None and slow.last_move["state"] == end
        assert fast.last_move == {**slow.last_move, "wall_s": fast.last_move["wall_s"]}
    assert fast.lifecycle.fault == slow.lifecycle.fault
    assert fast.stats.ticks == slow.stats.ticks == n
    assert np.all(got["tet_us"] > 0)  # the compiled ticks time themselves too
    if fast._rt is not None:  # as before a command: the compiled state back into the objects
        fast._rt_exit()
    assert fast.active.controller._z == slow.active.controller._z
    assert fast.safety._accel_same == slow.safety._accel_same
    for a, b in ((fast, slow), (fast.safety, slow.safety), (fast.driver.plant, slow.driver.plant)):
        for attr in ("base_m", "u_v", "hold_m", "t_s", "velocity_m_s", "_prev_base_m",
                     "accel_v", "tip_m", "base_true_m", "base_velocity_m_s"):  # fmt: skip
            if hasattr(b, attr):
                assert getattr(a, attr) == getattr(b, attr) or (
                    getattr(a, attr) != getattr(a, attr) and getattr(b, attr) != getattr(b, attr)
                ), attr
    fast.driver.close()
    slow.driver.close()
