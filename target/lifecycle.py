"""Named lifecycle states of a target and the transitions between them.

::

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE
         ^                         |  ^                  |
         +-------cleanup-----------+  +---deactivate-----+
    any state --trip--> FAULT --reset--> the state it was tripped from
                                          (ACTIVE/INACTIVE; UNCONFIGURED → INACTIVE)
    any state --shutdown--> FINALIZED (terminal)

FAULT is left only by an explicit :meth:`Lifecycle.reset`. The loop thread
owns the object; other threads only read :attr:`Lifecycle.state`.
"""

from __future__ import annotations

import enum

from common.errors import StateError

__all__ = ["Lifecycle", "State"]


class State(enum.StrEnum):
    """Lifecycle state; the value is the name sent in status."""

    UNCONFIGURED = "UNCONFIGURED"
    INACTIVE = "INACTIVE"  # driver open, sensors readable, amplifier disabled
    ACTIVE = "ACTIVE"  # loop closed, commands allowed
    FINALIZED = "FINALIZED"  # driver closed; terminal
    FAULT = "FAULT"  # output 0, amplifier disabled, until reset


_ALLOWED = {
    "configure": ({State.UNCONFIGURED}, State.INACTIVE),
    "activate": ({State.INACTIVE}, State.ACTIVE),
    "deactivate": ({State.ACTIVE}, State.INACTIVE),
    "cleanup": ({State.INACTIVE}, State.UNCONFIGURED),
}


class Lifecycle:
    """The current state, the fault that caused FAULT, and legal transitions."""

    __slots__ = ("_before_fault", "fault", "state")

    def __init__(self) -> None:
        self.state = State.UNCONFIGURED
        self.fault: dict | None = None
        self._before_fault = State.UNCONFIGURED

    def _go(self, transition: str) -> State:
        sources, dest = _ALLOWED[transition]
        if self.state not in sources:
            raise StateError(
                f"cannot {transition} in state {self.state.value}; "
                f"allowed from {', '.join(s.value for s in sources)}",
                field="state",
            )
        self.state = dest
        return dest

    def configure(self) -> State:
        """UNCONFIGURED → INACTIVE (the driver has been opened)."""
        return self._go("configure")

    def activate(self) -> State:
        """INACTIVE → ACTIVE (the loop is closed, the amplifier enabled)."""
        return self._go("activate")

    def deactivate(self) -> State:
        """ACTIVE → INACTIVE (the amplifier disabled, sensors still read)."""
        return self._go("deactivate")

    def cleanup(self) -> State:
        """INACTIVE → UNCONFIGURED (the driver closed)."""
        return self._go("cleanup")

    def trip(self, code: str, message: str, t_s: float) -> bool:
        """Enter FAULT with a reason; returns False if already FAULT or FINALIZED.

        Parameters
        ----------
        code : str
            Short machine-readable reason (``"following_error"``, ``"estop"``).
        message : str
            Human-readable reason naming the value and the bound.
        t_s : float
            Target time of the trip [s].
        """
        if self.state in (State.FAULT, State.FINALIZED):
            return False
        self._before_fault = self.state
        self.state = State.FAULT
        self.fault = {"code": code, "message": message, "t_s": t_s}
        return True

    def reset(self) -> State:
        """FAULT → the state it was tripped from (UNCONFIGURED comes back as INACTIVE)."""
        if self.state is not State.FAULT:
            raise StateError(
                f"reset is only allowed in state FAULT, not {self.state.value}", field="state"
            )
        back = self._before_fault
        self.state = State.INACTIVE if back is State.UNCONFIGURED else back
        self.fault = None
        return self.state

    def shutdown(self) -> State:
        """Any state → FINALIZED."""
        self.state = State.FINALIZED
        return self.state
