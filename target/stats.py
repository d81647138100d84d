"""Running timing statistics of the loop: O(1) per tick, percentiles on demand.

Each quantity (task execution time, wake-up lateness) goes into a fixed
histogram of 1 µs bins up to :data:`HIST_MAX_US`; values above land in the
last bin, and the exact maximum is kept beside it. Percentiles are read from
the histogram by the status thread (~10 Hz), never by the loop.
"""

from __future__ import annotations

import numpy as np

__all__ = ["HIST_MAX_US", "Histogram", "TimingStats"]

#: Upper edge of the 1 µs histogram [µs]; larger values share the last bin.
HIST_MAX_US = 5000


class Histogram:
    """A 1 µs histogram with an exact maximum.

    ``add`` costs a few list operations and never allocates; ``percentile``
    is O(bins) and meant for the reporting thread.
    """

    __slots__ = ("_bins", "count", "max_us")

    def __init__(self) -> None:
        self._bins = [0] * (HIST_MAX_US + 1)
        self.count = 0
        self.max_us = 0.0

    def add(self, value_us: float) -> None:
        """Count one value [µs]; negative values count as 0."""
        if value_us > self.max_us:
            self.max_us = value_us
        i = int(value_us)
        if i < 0:
            i = 0
        elif i > HIST_MAX_US:
            i = HIST_MAX_US
        self._bins[i] += 1
        self.count += 1

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile [µs] (0 < q ≤ 100), to the upper edge of its 1 µs bin.

        Values beyond :data:`HIST_MAX_US` are reported as the exact maximum.
        Returns 0.0 before any value was added.
        """
        if self.count == 0:
            return 0.0
        cum = np.cumsum(np.asarray(self._bins, dtype=np.int64))
        total = int(cum[-1])
        rank = max(1, int(np.ceil(q / 100.0 * total)))
        i = int(np.searchsorted(cum, rank))
        if i >= HIST_MAX_US:
            return float(self.max_us)
        return float(min(i + 1, self.max_us))

    def summary(self) -> dict[str, float]:
        """``{"p50", "p99", "max"}`` [µs]."""
        return {
            "p50": self.percentile(50.0),
            "p99": self.percentile(99.0),
            "max": float(self.max_us),
        }

    def reset(self) -> None:
        """Forget every value."""
        for i in range(len(self._bins)):
            self._bins[i] = 0
        self.count = 0
        self.max_us = 0.0


class TimingStats:
    """TET and lateness of every tick, and the count of overruns (skipped ticks)."""

    __slots__ = ("lateness", "overruns", "tet", "ticks")

    def __init__(self) -> None:
        self.tet = Histogram()
        self.lateness = Histogram()
        self.ticks = 0
        self.overruns = 0

    def add(self, tet_us: float, late_us: float) -> None:
        """Count one executed tick: its execution time and wake-up lateness [µs]."""
        self.ticks += 1
        self.tet.add(tet_us)
        self.lateness.add(late_us)

    def add_overruns(self, n: int) -> None:
        """Count ``n`` ticks that were skipped because the loop was late."""
        self.overruns += n

    def summary(self) -> dict:
        """The status ``timing`` object: ``{"ticks", "overruns", "lateness_us", "tet_us"}``."""
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "lateness_us": self.lateness.summary(),
            "tet_us": self.tet.summary(),
        }
