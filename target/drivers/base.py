"""The abstract driver every stage back end implements, and the sensor record it fills.

The loop talks to a stage only through :class:`Driver`: ``read()`` the sensors,
compute, ``write()`` the amplifier command, once per tick. Public methods are
template methods (as python-can's ``BusABC``): they keep the contract — ``read``
never raises, ``close`` is idempotent, a disabled amplifier gets 0 V — and call
the private ``_open``/``_read``/``_write``/``_close`` a back end overrides.
"""

from __future__ import annotations

import abc
import contextlib
import math
from dataclasses import dataclass
from types import TracebackType

from common.errors import StateError, ValidationError

__all__ = ["Driver", "PreparedRun", "Sensors"]

_INF = math.inf


@dataclass(frozen=True)
class PreparedRun:
    """Per-run knobs validated by :meth:`Driver.prepare_run`, with the driver's precomputation.

    Attributes
    ----------
    tip_mass_kg : float or None
        True tip mass [kg] for the run.
    tip_offset_m : float or None
        Initial tip displacement relative to the base [m].
    data : object
        What the driver computed for them (e.g. the discretised plant), or None.
    """

    tip_mass_kg: float | None = None
    tip_offset_m: float | None = None
    data: object = None


@dataclass(slots=True)
class Sensors:
    """One tick's sensor readings, updated in place by the driver (no allocation per tick).

    Attributes
    ----------
    base_m : float
        Base position from the encoder [m] (quantised, relative to the track).
    accel_v : float
        Raw tip accelerometer signal [V].
    tip_m : float
        Ground truth tip position [m] in track coordinates (simulator only; NaN on hardware).
    base_true_m : float
        Ground truth base position [m] in track coordinates (simulator only; NaN on hardware).
    ok : bool
        False when a sensor reports a fault (``reason`` says which).
    reason : str
        Why ``ok`` is False (``"encoder over-speed"``, ``"io timeout"``); empty when ok.
    """

    base_m: float = 0.0
    accel_v: float = 0.0
    tip_m: float = math.nan
    base_true_m: float = math.nan
    ok: bool = True
    reason: str = ""


class Driver(abc.ABC):
    """A stage: encoder, tip accelerometer and amplifier, read and written once per tick.

    Lifecycle: construct (no I/O) → :meth:`open` (sensors readable) → :meth:`enable`
    (amplifier follows :meth:`write`) → :meth:`disable` → :meth:`close`. Also a context
    manager: ``with get_driver("sim") as drv: ...`` closes on exit.
    """

    #: Registry name of the back end (``"sim"``, ``"zenoh-io"``).
    name: str = ""

    def __init__(self) -> None:
        self.sensors = Sensors()
        self.sample_rate_hz = 0.0
        self._is_open = False
        self._closed = False
        self._enabled = False

    # ------------------------------------------------------------------ public API

    @property
    def is_open(self) -> bool:
        """True between :meth:`open` and :meth:`close`."""
        return self._is_open

    @property
    def enabled(self) -> bool:
        """True when the amplifier is enabled (it follows :meth:`write`)."""
        return self._enabled

    def open(self, sample_rate_hz: float) -> None:
        """Connect to the stage; afterwards :meth:`read` returns valid sensors.

        Parameters
        ----------
        sample_rate_hz : float
            Loop rate [Hz]; each :meth:`write` applies its command for 1/rate seconds.

        Raises
        ------
        ValidationError
            ``sample_rate_hz`` is not a positive finite number.
        StateError
            The driver was closed (a closed driver cannot be reopened).
        """
        if self._closed:
            raise StateError(f"driver {self.name!r} is closed; create a new one")
        rate = float(sample_rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValidationError(
                f"sample_rate_hz = {sample_rate_hz} must be a positive number",
                field="sample_rate_hz",
            )
        self.sample_rate_hz = rate
        self._enabled = False
        self._open(rate)
        self._is_open = True

    def read(self) -> Sensors:
        """The sensors for the current tick (the same :class:`Sensors` object every time).

        Never raises: a failure shows as ``ok = False`` with a ``reason``.
        """
        s = self.sensors
        if not self._is_open:
            s.ok = False
            s.reason = "driver not open"
            return s
        try:
            self._read(s)
        except Exception as err:  # the loop must never see an exception
            s.ok = False
            s.reason = f"driver error: {type(err).__name__}: {err}"
        return s

    def write(self, u_v: float) -> None:
        """Apply the amplifier command for the next period.

        Parameters
        ----------
        u_v : float
            Command [V]; 0 is applied while the amplifier is disabled, and a
            non-finite value is applied as 0 (the safety layer reports it).
        """
        if not self._is_open:
            return
        if not (self._enabled and -_INF < u_v < _INF):  # NaN compares False
            u_v = 0.0
        try:
            self._write(u_v)
        except Exception as err:  # reported on the next read, never raised into the loop
            self.sensors.ok = False
            self.sensors.reason = f"driver error: {type(err).__name__}: {err}"

    def enable(self) -> None:
        """Enable the amplifier (it then follows :meth:`write`)."""
        if not self._is_open:
            raise StateError(f"driver {self.name!r} is not open")
        self._set_enabled(True)
        self._enabled = True

    def disable(self) -> None:
        """Disable the amplifier immediately (output 0 from now on). Never raises."""
        self._enabled = False
        if self._is_open:
            try:
                self._set_enabled(False)
            except Exception as err:
                self.sensors.ok = False
                self.sensors.reason = f"driver error: {type(err).__name__}: {err}"

    def prepare_run(
        self, *, tip_mass_kg: float | None = None, tip_offset_m: float | None = None
    ) -> PreparedRun:
        """Validate per-run knobs of a simulated stage and do their heavy work, off the loop.

        Pure (the stage is not changed): call it on any thread, e.g. the command
        handler that accepts the move; the loop's thread then applies the result
        with :meth:`configure_run` in O(1). Hardware refuses the knobs.

        Parameters
        ----------
        tip_mass_kg : float, optional
            True tip mass [kg] for the next run (unloaded 1.481 kg).
        tip_offset_m : float, optional
            Initial tip displacement relative to the base [m], base at rest.

        Returns
        -------
        PreparedRun
            For :meth:`configure_run`.

        Raises
        ------
        ValidationError
            This driver cannot change them (any non-None value on hardware).
        """
        for field, value in (("tip_mass_kg", tip_mass_kg), ("tip_offset_m", tip_offset_m)):
            if value is not None:
                raise ValidationError(
                    f"{field} = {value}: driver {self.name!r} drives real hardware and "
                    "cannot change it (simulated stage only)",
                    field=field,
                )
        return PreparedRun(tip_mass_kg=tip_mass_kg, tip_offset_m=tip_offset_m)

    def configure_run(
        self,
        prepared: PreparedRun | None = None,
        *,
        tip_mass_kg: float | None = None,
        tip_offset_m: float | None = None,
    ) -> None:
        """Apply per-run knobs of a simulated stage, on the loop's thread between ticks.

        Parameters
        ----------
        prepared : PreparedRun, optional
            From :meth:`prepare_run` (then applying it is O(1)); when absent, the
            keyword knobs are prepared here.
        tip_mass_kg : float, optional
            True tip mass [kg] for the next run (without ``prepared``).
        tip_offset_m : float, optional
            Initial tip displacement relative to the base [m] (without ``prepared``).

        Raises
        ------
        ValidationError
            This driver cannot change them (any non-None value on hardware).
        """
        if prepared is None:
            prepared = self.prepare_run(tip_mass_kg=tip_mass_kg, tip_offset_m=tip_offset_m)
        self._apply_run(prepared)

    def _apply_run(self, prepared: PreparedRun) -> None:
        """Apply prepared knobs (O(1)); hardware has none to apply."""
        Driver.prepare_run(
            self, tip_mass_kg=prepared.tip_mass_kg, tip_offset_m=prepared.tip_offset_m
        )

    def close(self) -> None:
        """Disable the amplifier and release the stage. Idempotent, never raises."""
        if self._closed:
            return
        self._closed = True
        was_open = self._is_open
        self.disable()
        self._is_open = False
        if was_open:
            with contextlib.suppress(Exception):  # closing must not fail the caller's shutdown
                self._close()

    def __enter__(self) -> Driver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        # A forgotten driver still leaves the amplifier disabled.
        with contextlib.suppress(Exception):
            self.close()

    # ------------------------------------------------------------------ back end hooks

    @abc.abstractmethod
    def _open(self, sample_rate_hz: float) -> None:
        """Connect; fill :attr:`sensors` with the first reading. May raise."""

    @abc.abstractmethod
    def _read(self, sensors: Sensors) -> None:
        """Update ``sensors`` in place for the current tick. May raise (caught)."""

    @abc.abstractmethod
    def _write(self, u_v: float) -> None:
        """Apply ``u_v`` [V] (finite, 0 when disabled) for one period. May raise (caught)."""

    @abc.abstractmethod
    def _set_enabled(self, enabled: bool) -> None:
        """Enable or disable the amplifier now."""

    def _close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release resources (called once)."""
