"""The emulator's CiA 402 state machine against the standard's transition table.

Reference: CiA 402-2 (IEC 61800-7-201), "State machine": the state transition
table (transitions 0-16, the event that causes each) and the controlword command
coding (bits 7, 3, 2, 1, 0), both reproduced in target/cia402_state.py's
docstring. The statusword patterns are checked against canopen's
``State402.SW_MASK``, an independent transcription of the same table.
"""

from __future__ import annotations

import pytest
from canopen.profiles.p402 import State402

from target import cia402_state as st

# The standard's controlword commands (x bits 0 here; variants with x = 1 below).
SHUTDOWN = 0x06
SWITCH_ON = 0x07
ENABLE_OPERATION = 0x0F
DISABLE_VOLTAGE = 0x00
QUICK_STOP = 0x02
DISABLE_OPERATION = 0x07
FAULT_RESET = 0x80


def _drive_in(state: str, quick_stop_option: int = 2) -> st.Drive402:
    """A drive brought into ``state`` by the standard's own path."""
    d = st.Drive402(quick_stop_option)
    d.power_up()
    path = {
        st.SWITCH_ON_DISABLED: [],
        st.READY_TO_SWITCH_ON: [SHUTDOWN],
        st.SWITCHED_ON: [SHUTDOWN, SWITCH_ON],
        st.OPERATION_ENABLED: [SHUTDOWN, SWITCH_ON, ENABLE_OPERATION],
        st.QUICK_STOP_ACTIVE: [SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, QUICK_STOP],
    }
    for cw in path[state]:
        d.command(cw)
    assert d.state == state
    d.transitions.clear()
    return d


# (number, from, controlword, to) -- one row per controlword-triggered transition.
TABLE = [
    (2, st.SWITCH_ON_DISABLED, SHUTDOWN, st.READY_TO_SWITCH_ON),
    (3, st.READY_TO_SWITCH_ON, SWITCH_ON, st.SWITCHED_ON),
    (4, st.SWITCHED_ON, ENABLE_OPERATION, st.OPERATION_ENABLED),
    (5, st.OPERATION_ENABLED, DISABLE_OPERATION, st.SWITCHED_ON),
    (6, st.SWITCHED_ON, SHUTDOWN, st.READY_TO_SWITCH_ON),
    (7, st.READY_TO_SWITCH_ON, DISABLE_VOLTAGE, st.SWITCH_ON_DISABLED),
    (7, st.READY_TO_SWITCH_ON, QUICK_STOP, st.SWITCH_ON_DISABLED),
    (8, st.OPERATION_ENABLED, SHUTDOWN, st.READY_TO_SWITCH_ON),
    (9, st.OPERATION_ENABLED, DISABLE_VOLTAGE, st.SWITCH_ON_DISABLED),
    (10, st.SWITCHED_ON, DISABLE_VOLTAGE, st.SWITCH_ON_DISABLED),
    (10, st.SWITCHED_ON, QUICK_STOP, st.SWITCH_ON_DISABLED),
    (11, st.OPERATION_ENABLED, QUICK_STOP, st.QUICK_STOP_ACTIVE),
    (12, st.QUICK_STOP_ACTIVE, DISABLE_VOLTAGE, st.SWITCH_ON_DISABLED),
]


@pytest.mark.parametrize(("number", "start", "cw", "end"), TABLE)
def test_transition_of_the_table(number, start, cw, end):
    d = _drive_in(start)
    d.command(cw)
    assert d.state == end
    assert d.transitions == [(number, start, end)]


@pytest.mark.parametrize(("number", "start", "cw", "end"), TABLE)
def test_dont_care_bits_do_not_change_the_transition(number, start, cw, end):
    # the "x" bits of the command coding: bit 3 for shutdown, bits 2 and 0 for
    # disable voltage, bits 3 and 0 for quick stop; high bits (e.g. 8 halt) too
    x = {SHUTDOWN: 0x08, DISABLE_VOLTAGE: 0x0D, QUICK_STOP: 0x09}.get(cw, 0) | 0x0100
    d = _drive_in(start)
    d.command(cw | x)
    assert d.state == end


def test_power_up_is_transitions_0_and_1():
    d = st.Drive402()
    assert d.state == st.NOT_READY_TO_SWITCH_ON
    d.command(SHUTDOWN)  # no command is accepted before the self-test ends
    assert d.state == st.NOT_READY_TO_SWITCH_ON
    d.power_up()
    assert [t[0] for t in d.transitions] == [0, 1]
    assert d.state == st.SWITCH_ON_DISABLED


def test_switch_on_and_enable_at_once_is_3_then_4():
    d = _drive_in(st.READY_TO_SWITCH_ON)
    d.command(ENABLE_OPERATION)
    assert [t[0] for t in d.transitions] == [3, 4]
    assert d.state == st.OPERATION_ENABLED


def test_commands_not_in_a_states_row_are_ignored():
    d = _drive_in(st.SWITCH_ON_DISABLED)
    for cw in (SWITCH_ON, ENABLE_OPERATION, QUICK_STOP, DISABLE_VOLTAGE):
        d.command(cw)
        assert d.state == st.SWITCH_ON_DISABLED
    d = _drive_in(st.QUICK_STOP_ACTIVE)
    d.command(ENABLE_OPERATION)  # 16 needs quick stop option 5-8
    assert d.state == st.QUICK_STOP_ACTIVE


def test_faults_are_13_14_and_reset_is_15_on_a_rising_edge():
    for start in (st.SWITCH_ON_DISABLED, st.OPERATION_ENABLED, st.QUICK_STOP_ACTIVE):
        d = _drive_in(start)
        d.fault(0x2310)
        assert d.transitions == [
            (13, start, st.FAULT_REACTION_ACTIVE),
            (14, st.FAULT_REACTION_ACTIVE, st.FAULT),
        ]
        assert not d.power_enabled and d.error_code == 0x2310
        d.command(ENABLE_OPERATION)  # nothing but a fault reset leaves FAULT
        assert d.state == st.FAULT
        d.command(FAULT_RESET)
        assert d.state == st.SWITCH_ON_DISABLED and d.transitions[-1][0] == 15
        assert d.error_code == 0
    d = _drive_in(st.SWITCH_ON_DISABLED)
    d.command(FAULT_RESET)  # bit 7 already high when the fault comes: no edge
    d.fault(0x7305)
    d.command(FAULT_RESET)
    assert d.state == st.FAULT
    d.command(DISABLE_VOLTAGE)
    d.command(FAULT_RESET)
    assert d.state == st.SWITCH_ON_DISABLED


@pytest.mark.parametrize(("option", "stays"), [(1, False), (2, False), (4, False), (6, True)])
def test_quick_stop_option_code_decides_12_or_16(option, stays):
    d = _drive_in(st.OPERATION_ENABLED, quick_stop_option=option)
    d.command(QUICK_STOP)
    assert d.state == st.QUICK_STOP_ACTIVE
    d.stopped()  # the motor is at rest
    if stays:
        assert d.state == st.QUICK_STOP_ACTIVE
        d.command(ENABLE_OPERATION)
        assert d.transitions[-1] == (16, st.QUICK_STOP_ACTIVE, st.OPERATION_ENABLED)
    else:
        assert d.transitions[-1] == (12, st.QUICK_STOP_ACTIVE, st.SWITCH_ON_DISABLED)


def test_option_0_disables_at_once():
    d = _drive_in(st.OPERATION_ENABLED, quick_stop_option=0)
    d.command(QUICK_STOP)
    assert [t[0] for t in d.transitions] == [11, 12]
    assert d.state == st.SWITCH_ON_DISABLED


def test_statusword_patterns_match_canopens_table():
    d = st.Drive402()
    for state in st.STATES:
        d.state = state
        mask, bits = State402.SW_MASK[state]
        assert d.statusword & mask == bits, state
        matches = [s for s, (m, b) in State402.SW_MASK.items() if d.statusword & m == b]
        assert matches == [state]
        assert d.statusword & 0x0010  # voltage enabled
    assert d.power_enabled is False  # FAULT was last


def test_power_stage_only_in_operation_enabled_and_quick_stop():
    d = st.Drive402()
    on = {s for s in st.STATES if (setattr(d, "state", s) or d.power_enabled)}
    assert on == {st.OPERATION_ENABLED, st.QUICK_STOP_ACTIVE}
