"""``host.tune_session.MoveGuard.admit``: every move of ``lsctl tune`` is checked,
kept for the report, and refused naming the option when a prediction breaks a limit.

The limits are the defaults of ``common.lab_defaults`` (encoder 1.25 m/s) with the
default margins (10 % on speed: 1.125 m/s allowed); the peaks are given directly,
so no simulation is involved.
"""

from __future__ import annotations

import pytest

from common.errors import LimitError
from common.lab_defaults import default_limits_file, seed_controller_doc
from host.tune_session import MoveGuard
from pipelines.move_feasibility import LoopController, MoveMargins, MovePeaks


def _guard() -> MoveGuard:
    ctrl = LoopController.from_document(seed_controller_doc())
    return MoveGuard(default_limits_file(), 1.25, MoveMargins(), ctrl)


def _peaks(speed_m_s: float) -> list[MovePeaks]:
    return [MovePeaks(speed_m_s, 0.001, 1.0, 0.0, 0.2, 0.5, "table2", 1.481)]


def test_a_feasible_move_is_admitted_and_kept():
    guard = _guard()
    guard.admit("move A", _peaks(1.0), what="move A", field="velocity_m_s", velocity_m_s=1.0)
    (check,) = guard.checks
    assert check["move"] == "move A"
    assert check["violations"] == []
    assert check["velocity_m_s"] == 1.0


def test_a_move_over_the_speed_limit_is_refused_naming_the_field_and_kept():
    guard = _guard()
    with pytest.raises(LimitError) as err:
        guard.admit("pluck", _peaks(1.2), what="pluck (0 -> 1 m)", field="pluck_m",
                    hint=" (give a smaller --pluck)")  # fmt: skip
    assert err.value.field == "pluck_m"
    msg = err.value.message
    assert msg.startswith("pluck (0 -> 1 m) not started: predicted peak base speed")
    assert "allowed 1.125 m/s" in msg
    assert msg.endswith(" (give a smaller --pluck)")
    assert len(guard.checks[0]["violations"]) == 1
