"""How ``make test`` splits the suite: a parallel pass, then a quiet serial one.

Every test whose assertions read the wall clock, of a real-time (1 kHz) target
(fault-trip latencies, lateness percentiles, "answered within 1 s", a stack online within
30 s, a SIGKILL mid-move losing at most the last second) or of a CPU-time budget (the
simulation, a shaper step), is marked ``realtime``. ``make test`` runs the others on two
pytest-xdist workers (``-m "not realtime" -n 2 --dist loadgroup``), then the ``realtime``
ones alone, one after another (``-m realtime``): on a 2-core machine a real-time target
beside another worker's test misses its deadlines, which the first split (realtime tests
on one worker while the other worker ran the rest) showed as failures that never
reproduced alone.

On an xdist worker every test gets an ``xdist_group``: a test is grouped with its
module, so a module-scoped fixture (a target + host stack, a recorded run, a dask
cluster) is built once, on one worker; the modules that share the session-scoped
stack of tests/host/conftest.py form one group (``SESSION_STACK``) for the same reason.

The serial pass re-runs a failed real-time test up to twice (pytest-rerunfailures): this VM
skips ticks now and then whatever the target does (the floor in docs/target.md), and a
fault-trip timing assertion, e.g. the 200th tick of a stuck accelerometer within 2 ms,
fails about one run in three on landed code with nothing else running. A real
regression fails all three times; the re-runs are listed in the summary (``R``).

Groups are queued slowest first (``SLOW_FIRST``, from ``--durations``) so that a long
module does not start last and leave the other worker idle; ``make test`` passes
``--no-loadscope-reorder`` so this order, not the count of tests, is the queue. Without
xdist (``pytest -q``, ``-p no:xdist``) nothing here changes the order.
"""

from __future__ import annotations

import pytest

#: Files (or tests) whose assertions read the wall clock.
REALTIME = (
    "tests/reliability/",
    "tests/target/test_loop_clock.py",
    "tests/target/test_cmd_fuzz.py",
    "tests/target/test_zenoh_io.py",
    "tests/target/test_shm.py",
    "tests/target/test_cia402.py",
    "tests/host/test_zenoh_client.py",
    "tests/host/test_fleet.py",
    "tests/host/test_telemetry_stream.py",
    "tests/host/test_faults.py",
    "tests/host/test_end_to_end.py",
    "tests/host/test_doc_client.py",
    "tests/target/test_service.py",
    "tests/target/test_sdnotify.py",
    "tests/target/test_cia402_stack.py",
    "tests/target/test_loop_process.py",
    "tests/target/test_command_plane.py",
    "tests/test_packaging.py",
    # CPU-time budgets measured with perf_counter
    "tests/common/test_models.py::test_simulation_is_fast_enough_for_an_optimiser",
    "tests/common/test_shapers_discrete.py::test_step_cost_is_a_few_taps_not_the_delay_line",
)

#: Groups that take longest, longest first (a full run's ``--durations``, on 2 cores).
SLOW_FIRST = (
    "tests/host/test_schemathesis.py",
    "tests/pipelines/test_scheduler.py",
    "tests/pipelines/test_dask.py",
    "tests/host/test_demo.py",
    "tests/security/test_auth.py",
)


#: Modules of the parallel pass that use tests/host/conftest.py's session-scoped ``stack``
#: (a real-time target and a host): one group, so one worker starts it, not each worker
#: (a start is four Python processes; the idle real-time loop spins ~20 % of a core).
SESSION_STACK = (
    "tests/host/test_api_errors.py",
    "tests/host/test_console_api.py",
    "tests/host/test_design_api.py",
    "tests/host/test_live_page.py",
    "tests/host/test_ops_cmd.py",
)


def _group(nodeid: str) -> str:
    if nodeid.startswith(REALTIME):
        return "realtime"
    if nodeid.startswith(SESSION_STACK):
        return "session-stack"
    return nodeid.split("::", 1)[0]


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects on the mark added here
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.nodeid.startswith(REALTIME):
            item.add_marker(pytest.mark.realtime)
    if not hasattr(config, "workerinput"):  # not an xdist worker: the plain order
        return
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item.nodeid)))
    # stable: the tests of one group keep their order (module fixtures stay contiguous)
    items.sort(key=lambda item: rank.get(_group(item.nodeid), len(rank)))
