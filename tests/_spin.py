"""Real-time targets of tests that do not time them: sleep to each deadline, no spin.

A real-time target sleeps until ``spin_us`` (200 µs) before each 1 ms deadline and
then spins (target.clock.RealTimeClock): an idle one costs ~23 % of a core, ~14 %
without the spin. Only the tests of the quiet pass (``quiet``, tests/conftest.py)
assert on lateness, overruns or fault-trip latencies; every other test's real-time
target gets ``spin_us: 0`` (a ``--config`` file), so it wakes ~50 µs late at worst
(the kernel's timer slack) and leaves the CPU to the other worker. A test that gives
its own ``--config`` keeps it as it is.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["no_spin_args", "state"]

#: Set per test by tests/conftest.py (``pytest_runtest_setup``): True when the test
#: times its target (marked ``quiet``), so its targets keep the configured spin.
state = {"quiet": True}

NO_SPIN_YAML = "kind: target\nspin_us: 0\n"


def no_spin_args(data_dir: Path, args: list[str], virtual_clock: bool) -> list[str]:
    """``args`` of a target started under ``data_dir``, with ``--config`` of a
    ``spin_us: 0`` file prepended unless the test is quiet, the clock virtual, or the
    arguments already name a config file."""
    if state["quiet"] or virtual_clock or "--config" in args or "--virtual-clock" in args:
        return list(args)
    path = Path(data_dir) / "target-no-spin.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(NO_SPIN_YAML)
    return ["--config", str(path), *args]
