"""Running timing statistics of the loop: O(1) per tick, percentiles on demand.

Each quantity (task execution time, wake-up lateness) goes into a fixed
histogram: 1 µs bins below 256 µs, 10 µs bins to 2.56 ms, 100 µs bins to
:data:`HIST_MAX_US`; larger values land in the last bin, and the exact maximum
is kept beside it. Percentiles are read from the histogram by the status
thread (~10 Hz), never by the loop, with a plain Python loop over the ~1000
bins: a single long C call (``numpy.asarray`` of the list) would hold the GIL
for ~0.2 ms and make the loop late.
"""

from __future__ import annotations

__all__ = ["HIST_MAX_US", "Histogram", "TimingStats"]

#: Upper edge of the histogram [µs]; larger values share the last bin.
HIST_MAX_US = 51200

_FINE_US = 256  # 1 µs bins below this
_MID_US = 2560  # 10 µs bins below this, 100 µs bins above
_N_MID = (_MID_US - _FINE_US) // 10
_N_BINS = _FINE_US + _N_MID + (HIST_MAX_US - _MID_US) // 100 + 1


def _upper_edge_us(i: int) -> float:
    if i < _FINE_US:
        return float(i + 1)
    if i < _FINE_US + _N_MID:
        return float(_FINE_US + (i - _FINE_US + 1) * 10)
    return float(_MID_US + (i - _FINE_US - _N_MID + 1) * 100)


class Histogram:
    """A log-ish histogram (1/10/100 µs bins) with an exact maximum.

    ``add`` costs a few comparisons and never allocates; ``percentile`` is
    O(bins) and meant for the reporting thread.
    """

    __slots__ = ("_bins", "count", "max_us")

    def __init__(self) -> None:
        self._bins = [0] * _N_BINS
        self.count = 0
        self.max_us = 0.0

    def add(self, value_us: float) -> None:
        """Count one value [µs]; negative values count as 0."""
        if value_us > self.max_us:
            self.max_us = value_us
        if value_us < _FINE_US:
            i = int(value_us) if value_us > 0 else 0
        elif value_us < _MID_US:
            i = _FINE_US + int((value_us - _FINE_US) * 0.1)
        elif value_us < HIST_MAX_US:
            i = _FINE_US + _N_MID + int((value_us - _MID_US) * 0.01)
        else:
            i = _N_BINS - 1
        self._bins[i] += 1
        self.count += 1

    def percentiles(self, qs: tuple[float, ...]) -> list[float]:
        """The ``qs``-th percentiles [µs] (0 < q ≤ 100), each the upper edge of its bin
        (never above the exact maximum); 0.0 before any value was added."""
        total = self.count
        if total == 0:
            return [0.0 for _ in qs]
        ranks = [max(1, -(-q * total // 100)) for q in qs]
        out = [self.max_us] * len(qs)
        cum = 0
        j = 0
        order = sorted(range(len(qs)), key=lambda k: ranks[k])
        for i, c in enumerate(self._bins):
            cum += c
            while j < len(order) and cum >= ranks[order[j]]:
                k = order[j]
                out[k] = self.max_us if i == _N_BINS - 1 else min(_upper_edge_us(i), self.max_us)
                j += 1
            if j == len(order):
                break
        return [float(v) for v in out]

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile [µs]; see :meth:`percentiles`."""
        return self.percentiles((q,))[0]

    def summary(self) -> dict[str, float]:
        """``{"p50", "p99", "max"}`` [µs]."""
        p50, p99 = self.percentiles((50.0, 99.0))
        return {"p50": p50, "p99": p99, "max": float(self.max_us)}

    def reset(self) -> None:
        """Forget every value."""
        self._bins = [0] * _N_BINS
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
        """Count one executed tick: its execution time and wake-up lateness [µs].

        :meth:`Histogram.add` of each, inlined: this runs every tick after the TET, on
        caches the loop's sleep left cold, where two calls fewer are ~25 % of it."""
        self.ticks += 1
        h = self.tet
        if tet_us > h.max_us:
            h.max_us = tet_us
        if tet_us < _FINE_US:
            i = int(tet_us) if tet_us > 0 else 0
        elif tet_us < _MID_US:
            i = _FINE_US + int((tet_us - _FINE_US) * 0.1)
        elif tet_us < HIST_MAX_US:
            i = _FINE_US + _N_MID + int((tet_us - _MID_US) * 0.01)
        else:
            i = _N_BINS - 1
        h._bins[i] += 1
        h.count += 1
        h = self.lateness
        if late_us > h.max_us:
            h.max_us = late_us
        if late_us < _FINE_US:
            i = int(late_us) if late_us > 0 else 0
        elif late_us < _MID_US:
            i = _FINE_US + int((late_us - _FINE_US) * 0.1)
        elif late_us < HIST_MAX_US:
            i = _FINE_US + _N_MID + int((late_us - _MID_US) * 0.01)
        else:
            i = _N_BINS - 1
        h._bins[i] += 1
        h.count += 1

    def add_tet(self, tet_us: float) -> None:
        """Count one tick of a virtual clock: its execution time [µs]. Its lateness is
        0 by definition, and an empty lateness histogram reports what one of zeros
        would (0.0 for every percentile and the maximum), for half the cost a tick."""
        self.ticks += 1
        self.tet.add(tet_us)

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
