"""The CiA 402 power drive state machine, on the drive's side (no bus, no clock).

This is the device state machine of CiA 402-2 (IEC 61800-7-201, "State machine",
its figure and transition table), as a drive implements it: the controlword
(0x6040) commands transitions, the statusword (0x6041) shows the state. The
emulator (:mod:`target.cia402_sim`) runs it; tests check each numbered
transition against the standard's table.

Controlword bits: 0 switch on, 1 enable voltage, 2 quick stop (active low),
3 enable operation, 7 fault reset (rising edge). Device commands (bits 7 3 2 1 0,
x: any):

=========================  ===========  ====================
command                    bits         transitions
=========================  ===========  ====================
Shutdown                   0 x 1 1 0    2, 6, 8
Switch on                  0 0 1 1 1    3 (and 5, "disable operation")
Switch on + enable op.     0 1 1 1 1    3 + 4
Disable voltage            0 x x 0 x    7, 9, 10, 12
Quick stop                 0 x 0 1 x    7, 10, 11
Enable operation           0 1 1 1 1    4, 16
Fault reset                rising 7     15
=========================  ===========  ====================

Statusword state patterns (bits 6 5 3 2 1 0): not ready to switch on x0 0000,
switch on disabled 1x 0000, ready to switch on 01 0001, switched on 01 0011,
operation enabled 01 0111, quick stop active 00 0111, fault reaction active
0x 1111, fault 0x 1000; bit 4 (voltage enabled) and bit 9 (remote) are set
while the emulated DC bus is up and the drive is under bus control.
"""

from __future__ import annotations

__all__ = [
    "FAULT",
    "FAULT_REACTION_ACTIVE",
    "NOT_READY_TO_SWITCH_ON",
    "OPERATION_ENABLED",
    "QUICK_STOP_ACTIVE",
    "READY_TO_SWITCH_ON",
    "STATES",
    "STATUS_BITS",
    "SWITCHED_ON",
    "SWITCH_ON_DISABLED",
    "Drive402",
]

NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

#: State -> its statusword bits 0-6 (the standard's patterns, x bits 0).
STATUS_BITS = {
    NOT_READY_TO_SWITCH_ON: 0x00,
    SWITCH_ON_DISABLED: 0x40,
    READY_TO_SWITCH_ON: 0x21,
    SWITCHED_ON: 0x23,
    OPERATION_ENABLED: 0x27,
    QUICK_STOP_ACTIVE: 0x07,
    FAULT_REACTION_ACTIVE: 0x0F,
    FAULT: 0x08,
}
STATES = tuple(STATUS_BITS)

_VOLTAGE_ENABLED = 0x0010
_REMOTE = 0x0200
_FOLLOWS_COMMAND = 0x1000  # cyclic synchronous modes: the drive follows the target
_FAULT_RESET = 0x80


class Drive402:
    """One drive's CiA 402 state, driven by controlwords and faults.

    Parameters
    ----------
    quick_stop_option : int
        Object 0x605A: 0 disables the drive at once on quick stop (transition 12
        right away), 1-4 stop and then go to SWITCH ON DISABLED (12), 5-8 stop and
        stay in QUICK STOP ACTIVE (16 can re-enable). Default 2 (quick stop ramp,
        then switch on disabled), the common default.

    Attributes
    ----------
    state : str
        One of :data:`STATES`.
    error_code : int
        Object 0x603F: the last fault's error code (0 after a fault reset).
    transitions : list of (int, str, str)
        ``(number, from, to)`` of every transition taken (tests read it).
    """

    def __init__(self, quick_stop_option: int = 2) -> None:
        self.state = NOT_READY_TO_SWITCH_ON
        self.quick_stop_option = int(quick_stop_option)
        self.error_code = 0
        self.transitions: list[tuple[int, str, str]] = []
        self._cw = 0
        self._go(0, NOT_READY_TO_SWITCH_ON)

    # ------------------------------------------------------------------ outputs

    @property
    def statusword(self) -> int:
        """Object 0x6041 for the current state."""
        sw = STATUS_BITS[self.state] | _VOLTAGE_ENABLED | _REMOTE
        if self.state == OPERATION_ENABLED:
            sw |= _FOLLOWS_COMMAND
        return sw

    @property
    def power_enabled(self) -> bool:
        """True when the power stage drives the motor (OPERATION ENABLED, QUICK STOP ACTIVE)."""
        return self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE)

    @property
    def follows_target(self) -> bool:
        """True when the drive applies the target (OPERATION ENABLED only)."""
        return self.state == OPERATION_ENABLED

    # ------------------------------------------------------------------ inputs

    def _go(self, number: int, to: str) -> None:
        self.transitions.append((number, self.state, to))
        self.state = to

    def power_up(self) -> None:
        """Transition 1: self-test and initialisation done (NOT READY → SWITCH ON DISABLED)."""
        if self.state == NOT_READY_TO_SWITCH_ON:
            self._go(1, SWITCH_ON_DISABLED)

    def command(self, cw: int) -> None:
        """Apply a controlword (0x6040) per the standard's command table."""
        cw = int(cw) & 0xFFFF
        prev, self._cw = self._cw, cw
        state = self.state
        if state == FAULT:
            if cw & _FAULT_RESET and not prev & _FAULT_RESET:
                self.error_code = 0
                self._go(15, SWITCH_ON_DISABLED)
            return
        if state in (NOT_READY_TO_SWITCH_ON, FAULT_REACTION_ACTIVE) or cw & _FAULT_RESET:
            return  # no command is accepted there; bit 7 set is no device command
        disable_voltage = not cw & 0x02
        quick_stop = (cw & 0x06) == 0x02
        shutdown = (cw & 0x07) == 0x06
        switch_on = (cw & 0x0F) == 0x07
        enable = (cw & 0x0F) == 0x0F
        if state == SWITCH_ON_DISABLED:
            if shutdown:
                self._go(2, READY_TO_SWITCH_ON)
        elif state == READY_TO_SWITCH_ON:
            if switch_on:
                self._go(3, SWITCHED_ON)
            elif enable:
                self._go(3, SWITCHED_ON)
                self._go(4, OPERATION_ENABLED)
            elif disable_voltage or quick_stop:
                self._go(7, SWITCH_ON_DISABLED)
        elif state == SWITCHED_ON:
            if enable:
                self._go(4, OPERATION_ENABLED)
            elif shutdown:
                self._go(6, READY_TO_SWITCH_ON)
            elif disable_voltage or quick_stop:
                self._go(10, SWITCH_ON_DISABLED)
        elif state == OPERATION_ENABLED:
            if switch_on:
                self._go(5, SWITCHED_ON)
            elif shutdown:
                self._go(8, READY_TO_SWITCH_ON)
            elif disable_voltage:
                self._go(9, SWITCH_ON_DISABLED)
            elif quick_stop:
                self._go(11, QUICK_STOP_ACTIVE)
                if self.quick_stop_option == 0:
                    self._go(12, SWITCH_ON_DISABLED)
        elif state == QUICK_STOP_ACTIVE:
            if disable_voltage:
                self._go(12, SWITCH_ON_DISABLED)
            elif enable and 5 <= self.quick_stop_option <= 8:
                self._go(16, OPERATION_ENABLED)

    def stopped(self) -> None:
        """The quick stop has brought the motor to rest (option codes 1-4: transition 12)."""
        if self.state == QUICK_STOP_ACTIVE and 1 <= self.quick_stop_option <= 4:
            self._go(12, SWITCH_ON_DISABLED)

    def fault(self, error_code: int) -> None:
        """A drive error: transition 13 (→ FAULT REACTION ACTIVE), reaction, 14 (→ FAULT).

        The reaction here is immediate (power stage off), so both are taken at once.
        """
        if self.state in (FAULT, FAULT_REACTION_ACTIVE):
            return
        self.error_code = int(error_code) & 0xFFFF
        self._go(13, FAULT_REACTION_ACTIVE)
        self._go(14, FAULT)
