"""Fixtures of the host tests: a real target process and a real uvicorn host process.

Both run on free loopback ports (``host.stack.LocalStack``: ``python -m target``
and ``python -m host``); the fixture waits until ``GET /targets`` lists the target
online and tears down by killing both.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from host.http_client import HostClient
from host.stack import LocalStack, StackConfig
from tests._loop_procs import kill_loop_processes
from tests._spin import no_spin_args

TOKEN = "test-token-0123456789"
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

#: A short move: 0.1 m ramp at the seed's 1 m/s, then 0.4 s of recording.
SHORT_MOVE = {"velocity_m_s": 1.0, "dwell_s": 0.4}


def start_stack(data_dir: Path, **kwargs) -> LocalStack:
    """Start a target and a host under ``data_dir``; the caller kills them. A real-time
    target of a test that does not time it does not spin (tests/_spin.py)."""
    kwargs["target_args"] = no_spin_args(
        data_dir, kwargs.get("target_args", []), kwargs.get("virtual_clock", False)
    )
    stack = LocalStack(StackConfig(data_dir=data_dir, token=TOKEN, **kwargs))
    try:
        stack.start(timeout_s=60.0)
    except BaseException:
        kill_stack(stack)
        raise
    return stack


def kill_stack(stack: LocalStack) -> None:
    """SIGKILL both processes and the target's loop process if it has one (a killed
    target's loop process holds the stage for 30 s by design), release the log files."""
    for name in ("host", "target"):
        stack.kill(name, signal.SIGKILL)
    kill_loop_processes(Path(stack.config.data_dir))
    stack.stop()


#: The session's ``stack`` while it runs: its fixture definition and request, for
#: ``pytest_runtest_teardown`` to finish it early.
_live: dict = {}


@pytest.fixture(scope="session")
def stack(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[LocalStack]:
    """One target + host shared by the tests that leave it ACTIVE and online; killed as
    soon as no test still to run needs it (``pytest_runtest_teardown`` below)."""
    s = start_stack(tmp_path_factory.mktemp("stack"))
    _live["stack"] = (request._fixturedef, request)
    yield s
    _live.pop("stack", None)
    kill_stack(s)


@pytest.fixture(scope="session")
def client(stack: LocalStack) -> Iterator[HostClient]:
    """An authenticated client of the module's host."""
    with HostClient(stack.base_url, TOKEN, timeout_s=30.0) as c:
        yield c


def _uses_stack(item: pytest.Item | None) -> bool:
    return item is not None and "stack" in getattr(item, "fixturenames", ())


def _xdist_group(item: pytest.Item | None) -> str | None:
    mark = item.get_closest_marker("xdist_group") if item is not None else None
    return mark.args[0] if mark is not None else None


@pytest.hookimpl(wrapper=True, trylast=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None):
    """Kill the session's ``stack`` after the last test that may need it, not at the end
    of the session: an idle real-time target + host cost ~40 % of a core (measured with
    psutil), and on an xdist worker the stack's group (tests/conftest.py) runs first and
    the worker then runs other groups for minutes. On an xdist worker that is when the
    next test is of another group and does not use it; in a plain run, after its last
    user in the collection (its users are not contiguous there). Its fixture (and
    ``client``, ``run`` and the module fixtures built on it) is finished as pytest would
    at the session's end; a later test that needs it would start a new one."""
    result = yield
    if "stack" not in _live or _uses_stack(nextitem):
        return result
    if hasattr(item.config, "workerinput"):
        if nextitem is not None and _xdist_group(nextitem) == _xdist_group(item):
            return result
    elif _uses_stack(item) or nextitem is None:
        items = item.session.items
        if any(_uses_stack(later) for later in items[items.index(item) + 1 :]):
            return result
    else:
        return result  # between two users in a plain run: checked after the user
    fixturedef, request = _live.pop("stack")
    fixturedef.finish(request)
    return result


@pytest.fixture
def fresh_stack(tmp_path: Path) -> Iterator[LocalStack]:
    """A target + host of the test's own (it may kill and restart them)."""
    s = start_stack(tmp_path / "stack")
    yield s
    kill_stack(s)
