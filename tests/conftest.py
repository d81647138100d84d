"""How ``make test`` splits the suite: a parallel pass, then a quiet serial one.

A test whose assertions read the wall clock tightly, against a real-time (1 kHz)
target (fault-trip latencies of ms, lateness percentiles, overruns, a reply within
0.5 s, a loop death seen within 1 s, watchdog ping intervals) or against a CPU-time
budget (the simulation, a shaper step), is marked ``realtime``. ``make test`` runs
the others on two pytest-xdist workers (``-m "not realtime" -n 2 --dist loadgroup``),
then the ``realtime`` ones alone, one after another (``-m realtime``): on a 2-core
machine a real-time target beside another worker's test misses its deadlines, which
the first split (realtime tests on one worker while the other worker ran the rest)
showed as failures that never reproduced alone.

A test that only needs a real-time clock and real processes, and reads the wall clock
with seconds of margin (a stack online within 30 s, offline within 5 s, a move ended
within 4.5 s of a kill where 2 s is expected, a SIGKILL mid-move losing at most the
last second of samples), is marked ``wallclock``: it runs in the parallel pass and,
as the serial pass's tests, is re-run up to twice before it fails (pytest-rerunfailures;
``flaky(reruns=2)``): a loaded 2-core VM delays a process now and then, a real
regression fails all three times; the re-runs are listed in the summary (``R``).
Their real-time targets do not spin before deadlines (tests/_spin.py: ``spin_us: 0``
when the test is not ``realtime``), which saves ~40 % of an idle target's CPU.

On an xdist worker every test gets an ``xdist_group``: a test is grouped with its
module, so a module-scoped fixture (a target + host stack, a recorded run, a dask
cluster) is built once, on one worker; the modules that share the session-scoped
stack of tests/host/conftest.py form one group (``SESSION_STACK``) for the same reason
(that stack is killed after the group's last test, not at the end of the worker's
session). The tests of a long module whose tests share no costly fixture, and the
parts of the schemathesis fuzz, are groups of their own (``PER_TEST``), and a long
module with two costly module-scoped fixtures is one group per fixture
(``BY_FIXTURE``), so both workers can take them.

The serial pass re-runs a failed real-time test up to twice (``--reruns 2``): this VM
skips ticks now and then whatever the target does (the floor in docs/target.md), and a
fault-trip timing assertion, e.g. the 200th tick of a stuck accelerometer within 2 ms,
fails about one run in three on landed code with nothing else running.

Groups are queued slowest first (``SLOW_FIRST``, from ``--durations``) so that a long
module does not start last and leave the other worker idle; ``make test`` passes
``--no-loadscope-reorder`` so this order, not the count of tests, is the queue. Without
xdist (``pytest -q``, ``-p no:xdist``) nothing here changes the order.
"""

from __future__ import annotations

import pytest

from tests import _spin
from tests._wheel import demo_run, wheel, wheel_demo, wheel_venv  # noqa: F401 (fixtures)

#: Files (or tests) whose assertions read the wall clock tightly: the quiet serial pass.
REALTIME = (
    "tests/reliability/test_sensor_faults.py",  # a stuck sensor's fault within 2 ms
    "tests/reliability/test_hung_target.py",  # < 800 ticks while stopped, offline ≤ 2 s
    "tests/reliability/test_loop_process_faults.py",  # a dead loop seen within 1 s
    "tests/target/test_loop_clock.py",  # drift and lateness of the real-time clock
    "tests/target/test_cmd_fuzz.py",  # lateness p99 and overruns under fuzzing
    # a 1 kHz closed loop over Zenoh; reads with a 20 ms deadline
    "tests/target/test_zenoh_io.py::test_closed_loop_at_1_khz_matches_local_sim_and_kill",
    "tests/target/test_zenoh_io.py::test_max_missed_tolerates_late_samples",
    "tests/target/test_cia402.py",  # heartbeat loss within 1 s, lockstep TPDOs
    "tests/target/test_command_plane.py",  # every reply within 0.5 s
    "tests/target/test_sdnotify.py",  # watchdog ping intervals
    "tests/host/test_zenoh_client.py",  # a query's timeout between 0.45 and 1.6 s
    # In the parallel pass these failed in both fresh-clone runs they had there: three
    # virtual-clock targets, one of which went offline and whose loop declared its
    # service lost (host_lost_s 1 s); not reproduced alone or beside three CPU burners.
    "tests/host/test_fleet.py",
    # a move from where the stage is: in the session stack's group a stage still
    # settling from another test's move was 0.77 mm further on at the move's start
    "tests/host/test_end_to_end.py",
    # CPU-time budgets measured with perf_counter
    "tests/common/test_models.py::test_simulation_is_fast_enough_for_an_optimiser",
    "tests/common/test_shapers_discrete.py::test_step_cost_is_a_few_taps_not_the_delay_line",
)

#: Tests of ``REALTIME`` files that read no clock (validation, a refused start, imports):
#: the parallel pass (the serial pass took ~20 s of wall time over them, mostly starting
#: an emulator or a target process per test).
UNTIMED = (
    "tests/target/test_cia402.py::test_bad_options_name_the_field",
    "tests/target/test_cia402.py::test_unsupported_mode_is_refused_by_the_drive",
    "tests/target/test_cia402.py::test_bad_target_config_fails_before_any_bus_traffic",
    "tests/target/test_cia402.py::test_registered_and_lazy",
)


def _realtime(nodeid: str) -> bool:
    return nodeid.startswith(REALTIME) and not nodeid.startswith(UNTIMED)


#: Files whose real-time targets or wall-clock bounds have seconds of margin: the
#: parallel pass, each test re-run up to twice before it fails.
WALLCLOCK = (
    "tests/reliability/test_disk_full.py",
    "tests/reliability/test_move_reconcile.py",
    "tests/reliability/test_process_faults.py",
    "tests/target/test_shm.py",
    "tests/target/test_zenoh_io.py::TestZenohIODriver",  # the contract, 50 ms deadlines
    "tests/target/test_service.py",
    "tests/target/test_loop_process.py",
    "tests/target/test_cia402_stack.py",
    "tests/host/test_telemetry_stream.py",
    "tests/host/test_faults.py",
    "tests/host/test_doc_client.py",
    "tests/host/test_ops_cmd.py::test_up_starts_target_and_host_until_terminated",
)

#: Long modules whose tests (each parametrised case) are groups of their own: no
#: module-scoped fixture, or (test_schemathesis) one stack a worker, shared by the parts
#: that worker runs one after the other.
PER_TEST = (
    "tests/host/test_schemathesis.py",
    "tests/target/test_cia402_stack.py",
    "tests/reliability/test_process_faults.py",
    "tests/reliability/test_move_reconcile.py",
    "tests/host/test_faults.py",
    "tests/security/test_zenoh_tls_acl.py",
    "tests/pipelines/test_scheduler.py",  # two_runs: two recorded runs, < 1.2 s
)

#: Long modules whose tests are grouped by the module-scoped fixture they use (the first
#: of these in the test's fixture closure; a test that uses none is a group of its own):
#: each fixture is built once, on the worker that runs its tests.
BY_FIXTURE = {
    "tests/host/test_tune_family.py": ("default_run", "design_run"),  # a tune run each
    "tests/pipelines/test_sysid_nl.py": ("stage_runs", "linear_stage"),  # recorded runs
}

#: Groups that take longest, longest first, so that neither worker is left with a long
#: one at the end (the durations of a full parallel pass on 2 cores, ``--durations``,
#: summed per group: about 90, 76, 55, 43, 38, 30, 29, 4 x 25, 23, 20, 3 x 18, 17,
#: 15 s); an entry ranks every group whose name starts with it.
SLOW_FIRST = (
    "session-stack",
    "tests/host/test_console.py",
    "wheel-demo",
    "tests/target/test_service.py",
    "tests/target/test_cia402_stack.py::test_seed_moves",
    "tests/host/test_tune_family.py::default_run",
    "tests/pipelines/test_dask.py",
    "tests/host/test_schemathesis.py",
    "tests/target/test_loop_process.py",
    "tests/target/test_cia402_stack.py",
    "tests/reliability/test_process_faults.py",
    "tests/pipelines/test_scheduler.py::test_worker_killed_midway",
    "tests/pipelines/test_sysid_nl.py::stage_runs",
    "tests/host/test_tune_family.py",
    "tests/reliability/test_move_reconcile.py",
    "tests/pipelines/test_sysid_nl.py",
    "tests/host/test_faults.py",
    "tests/pipelines/test_scheduler.py",
    "tests/security/test_zenoh_tls_acl.py",
    "tests/reliability/test_disk_full.py",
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
    "tests/host/test_telemetry_stream.py",
)


#: Modules that share tests/_wheel.py's session-scoped wheel and demo run: one group.
WHEEL_DEMO = ("tests/test_packaging.py", "tests/host/test_demo.py")


def _group(item: pytest.Item) -> str:
    nodeid = item.nodeid
    module = nodeid.split("::", 1)[0]
    if _realtime(nodeid):
        return "realtime"
    if nodeid.startswith(SESSION_STACK):
        return "session-stack"
    if nodeid.startswith(WHEEL_DEMO):
        return "wheel-demo"
    if module in BY_FIXTURE:
        used = [name for name in BY_FIXTURE[module] if name in item.fixturenames]
        nodeid = f"{module}::{used[0]}" if used else nodeid
        return nodeid.replace("[", "(").replace("]", ")")
    if nodeid.startswith(PER_TEST):  # no "]" in a group name: xdist would not see it
        return nodeid.replace("[", "(").replace("]", ")")
    return module


def _rank(group: str) -> int:
    """Place of ``group`` in the queue: its ``SLOW_FIRST`` entry's, else after them."""
    for i, name in enumerate(SLOW_FIRST):
        if group.startswith(name):
            return i
    return len(SLOW_FIRST)


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects on the mark added here
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _realtime(item.nodeid):
            item.add_marker(pytest.mark.realtime)
        elif item.nodeid.startswith(WALLCLOCK):
            item.add_marker(pytest.mark.wallclock)
            if item.get_closest_marker("flaky") is None:
                item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))
    if not hasattr(config, "workerinput"):  # not an xdist worker: the plain order
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    # stable: the tests of one group keep their order (module fixtures stay contiguous)
    items.sort(key=lambda item: _rank(_group(item)))


def pytest_ignore_collect(collection_path, config: pytest.Config) -> bool | None:
    """With ``-m realtime`` (the serial pass), collect only the files of ``REALTIME``: the
    other ~1100 tests would be collected (their modules imported) only to be deselected."""
    if config.getoption("markexpr", "") != "realtime" or collection_path.suffix != ".py":
        return None
    if not collection_path.name.startswith("test_"):
        return None
    rel = collection_path.relative_to(config.rootpath).as_posix()
    return not any(entry.split("::", 1)[0] == rel for entry in REALTIME)


@pytest.hookimpl(tryfirst=True)  # before the test's fixtures (a module's stack) are set up
def pytest_runtest_setup(item: pytest.Item) -> None:
    _spin.state["quiet"] = item.get_closest_marker("realtime") is not None
