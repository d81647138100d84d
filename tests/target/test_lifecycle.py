"""Lifecycle states and transitions (target.lifecycle)."""

from __future__ import annotations

import pytest

from common.errors import StateError
from target.lifecycle import Lifecycle, State


def test_normal_path_and_names():
    lc = Lifecycle()
    assert lc.state is State.UNCONFIGURED
    assert lc.configure() is State.INACTIVE
    assert lc.activate() is State.ACTIVE
    assert lc.deactivate() is State.INACTIVE
    assert lc.cleanup() is State.UNCONFIGURED
    assert lc.shutdown() is State.FINALIZED
    assert State.ACTIVE.value == "ACTIVE"  # the status spelling (common.schemas.StatusMsg)


@pytest.mark.parametrize(
    ("setup", "transition"),
    [
        ([], "activate"),  # UNCONFIGURED cannot go ACTIVE directly
        (["configure"], "configure"),
        (["configure", "activate"], "activate"),
        ([], "deactivate"),
        ([], "reset"),  # reset only from FAULT
    ],
)
def test_illegal_transitions_raise_state_error(setup, transition):
    lc = Lifecycle()
    for step in setup:
        getattr(lc, step)()
    before = lc.state
    with pytest.raises(StateError, match=f"{transition}"):
        getattr(lc, transition)()
    assert lc.state is before


def test_fault_is_left_only_by_reset_back_to_where_it_tripped():
    lc = Lifecycle()
    lc.configure()
    lc.activate()
    assert lc.trip("following_error", "following error 0.3 m beyond 0.25", 1.5)
    assert lc.state is State.FAULT
    assert lc.fault == {
        "code": "following_error",
        "message": "following error 0.3 m beyond 0.25",
        "t_s": 1.5,
    }
    # a second trip keeps the first reason
    assert not lc.trip("estop", "E-stop", 1.6)
    assert lc.fault["code"] == "following_error"
    for transition in ("activate", "deactivate", "configure"):
        with pytest.raises(StateError):
            getattr(lc, transition)()
    assert lc.reset() is State.ACTIVE
    assert lc.fault is None


def test_fault_from_inactive_and_unconfigured():
    lc = Lifecycle()
    lc.trip("sensor_nan", "NaN", 0.0)
    assert lc.reset() is State.INACTIVE  # the driver had to be open to trip at all
    lc.trip("estop", "E-stop", 0.0)
    assert lc.reset() is State.INACTIVE


def test_finalized_is_terminal():
    lc = Lifecycle()
    lc.shutdown()
    assert not lc.trip("estop", "E-stop", 0.0)
    with pytest.raises(StateError):
        lc.configure()
