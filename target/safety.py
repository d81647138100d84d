"""Per-tick safety checks of the target: each returns a trip code, never raises.

:meth:`Safety.check` runs every tick on the loop's thread with plain floats
and allocates nothing unless it trips; the loop then zeroes the output and
disables the amplifier in the same tick. Voltage saturation is a clamp
(:meth:`Safety.clamp`), not a trip. The host watchdog and E-stop arrive as
commands and are acted on by the loop; their codes are listed here too.
"""

from __future__ import annotations

import math

from common.schemas import LimitsFile

__all__ = ["TRIP_CODES", "Safety"]

#: Every reason the target can fault for.
TRIP_CODES = (
    "sensor_nan",  # NaN/Inf from a sensor
    "sensor_fault",  # the driver reports a fault other than over-speed
    "sensor_stuck",  # the accelerometer repeats one reading for accel_stuck_s during a move
    "encoder_overspeed",  # the encoder card's speed limit (driver report or measured)
    "velocity_limit",  # measured base speed above LimitsFile.velocity_max_m_s
    "travel_limit",  # base outside [travel_min_m, travel_max_m]
    "following_error",  # |ref - base| above following_error_max_m
    "estop",
    "host_lost",  # the host that started the move disappeared (watchdog)
    "internal",  # an exception inside the tick
)


class Safety:
    """The limits checked every tick.

    Parameters
    ----------
    limits : LimitsFile
        Travel, velocity, output and following-error limits.
    period_s : float
        Loop period [s], for the velocity estimate.
    encoder_max_speed_m_s : float
        Speed above which the encoder card loses counts [m/s].
    """

    __slots__ = (
        "_accel_prev",
        "_accel_same",
        "_accel_same_max",
        "_f_max",
        "_prev_base_m",
        "_t_max",
        "_t_min",
        "_u_max",
        "_v_enc",
        "_v_max",
        "inv_period",
        "message",
        "velocity_m_s",
    )

    def __init__(
        self, limits: LimitsFile, period_s: float, encoder_max_speed_m_s: float = 1.25
    ) -> None:
        self.inv_period = 1.0 / period_s
        self._v_enc = float(encoder_max_speed_m_s)
        self.set_limits(limits)
        self._prev_base_m = math.nan
        self.velocity_m_s = 0.0
        self.message = ""
        self._accel_prev = math.nan
        self._accel_same = 0

    def set_limits(self, limits: LimitsFile) -> None:
        """Use new limits from the next tick on (called between moves)."""
        self._t_min = limits.travel_min_m
        self._t_max = limits.travel_max_m
        self._v_max = limits.velocity_max_m_s
        self._u_max = limits.output_limit_v
        self._f_max = limits.following_error_max_m
        ticks = round(limits.accel_stuck_s * self.inv_period)
        self._accel_same_max = ticks if ticks > 0 else -1  # -1: off

    def rebase(self, base_m: float) -> None:
        """Restart the velocity estimate from ``base_m`` [m] (after a reset)."""
        self._prev_base_m = base_m
        self.velocity_m_s = 0.0

    def check_sensors(self, base_m: float, accel_v: float, ok: bool, reason: str) -> str:
        """Checks that hold in every state: sensor values, encoder speed, travel.

        Returns
        -------
        str
            ``""`` when all is well, else a code of :data:`TRIP_CODES`; the
            human-readable reason is left in :attr:`message`.
        """
        if not (math.isfinite(base_m) and math.isfinite(accel_v)):
            self.message = f"sensor value not finite: base_m={base_m}, accel_v={accel_v}"
            return "sensor_nan"
        if not ok:
            self.message = f"driver reports: {reason}"
            return "encoder_overspeed" if "speed" in reason else "sensor_fault"
        prev = self._prev_base_m
        self._prev_base_m = base_m
        if prev == prev:  # not NaN: there is a previous sample
            v = (base_m - prev) * self.inv_period
            self.velocity_m_s = v
            speed = v if v >= 0.0 else -v
            if speed > self._v_enc:
                self.message = (
                    f"measured base speed {speed:.4f} m/s > encoder limit {self._v_enc} m/s"
                )
                return "encoder_overspeed"
            if speed > self._v_max:
                self.message = (
                    f"measured base speed {speed:.4f} m/s > velocity_max_m_s {self._v_max}"
                )
                return "velocity_limit"
        if base_m < self._t_min or base_m > self._t_max:
            self.message = (
                f"base position {base_m:.6f} m outside travel [{self._t_min}, {self._t_max}] m"
            )
            return "travel_limit"
        return ""

    def check_following(self, err_m: float) -> str:
        """The following-error check (only while the loop is closed)."""
        if err_m > self._f_max or err_m < -self._f_max:
            self.message = (
                f"following error {err_m:.6f} m beyond following_error_max_m {self._f_max}"
            )
            return "following_error"
        return ""

    def check_accel(self, accel_v: float) -> str:
        """The stuck-accelerometer check (only during a move; see :meth:`rest_accel`).

        ``accel_stuck_s`` of bit-identical readings [V] in a row trip ``sensor_stuck``.
        """
        if accel_v != self._accel_prev:
            self._accel_prev = accel_v
            self._accel_same = 0
            return ""
        n = self._accel_same + 1
        self._accel_same = n
        if n == self._accel_same_max:
            self.message = (
                f"accelerometer reading {accel_v!r} V unchanged for {n} ticks during a move "
                f"(accel_stuck_s {n / self.inv_period:g} s)"
            )
            return "sensor_stuck"
        return ""

    def rest_accel(self) -> None:
        """Forget the accelerometer's history (between moves: a stage at rest may
        legitimately read the same value)."""
        self._accel_prev = math.nan
        self._accel_same = 0

    def clamp(self, u_v: float) -> float:
        """Saturate the output to ±``output_limit_v`` [V]."""
        u_max = self._u_max
        if u_v > u_max:
            return u_max
        if u_v < -u_max:
            return -u_max
        return u_v
