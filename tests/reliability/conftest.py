"""Fixtures of the fault matrix: a real sim target + host (``host.stack.LocalStack``, real-time
clock) and an observer Zenoh session of the test's own straight on the target, so what
the stage did is seen even while the host is dead or cut off."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from host.stack import LocalStack
from tests._wait import wait_for as wait_for  # the fault tests import it from here
from tests.host.conftest import kill_stack, start_stack
from tests.target.conftest import TargetClient, client_config
from tests.target.conftest import target_factory as target_factory  # the fixture, shared

#: A slow move: 0.5 m at 0.1 m/s, five seconds of motion, then 0.5 s of dwell.
SLOW_MOVE = {"velocity_m_s": 0.1, "dwell_s": 0.5}


def observe(stack: LocalStack, endpoint: str | None = None) -> TargetClient:
    """A Zenoh session on the stack's target (no host token: it is no host)."""
    import zenoh

    session = zenoh.open(client_config(endpoint or stack.zenoh_endpoint))
    client = TargetClient(session, stack.config.stage_id)
    wait_for(lambda: _answers(client), 10.0, 0.1)
    return client


def _answers(client: TargetClient) -> bool:
    try:
        client.call("status", timeout_s=1.0)
    except TimeoutError:
        return False
    return True


def close_observer(client: TargetClient) -> None:
    client.close()
    client.session.close()


def move_ended(st: dict, run_id: str) -> bool:
    """``status`` shows the move of ``run_id`` over and its file closed."""
    last = st.get("last_move") or {}
    return last.get("run_id") == run_id and st.get("move") is None and not st["run_busy"]


def run_entry(client: TargetClient, run_id: str) -> dict | None:
    """The target's ``runs`` listing entry of ``run_id`` (None: not listed)."""
    return {r["run_id"]: r for r in client.call("runs")["runs"]}.get(run_id)


@pytest.fixture
def rstack(tmp_path: Path) -> Iterator[LocalStack]:
    """A real-time target + host of the test's own (it may kill and restart them)."""
    s = start_stack(tmp_path / "stack")
    yield s
    kill_stack(s)
