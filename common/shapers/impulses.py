"""The impulse sequence: what every shaper method returns and every consumer reads.

An input shaper is a train of impulses ``A_i δ(t - t_i)``; the shaped reference is
the raw reference convolved with it. Times start at 0 and ascend; a shaper that
does not change the final value has amplitudes summing to 1.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from common.errors import ValidationError

__all__ = ["MERGE_TOL_S", "ImpulseSequence", "convolve"]

#: Impulses closer than this [s] are one impulse (their amplitudes add).
MERGE_TOL_S = 1e-12


@dataclass(frozen=True, eq=False)
class ImpulseSequence:
    """An immutable impulse train, times from 0 ascending, coincident impulses merged.

    Parameters
    ----------
    times_s : array_like of float
        Impulse times [s], any order, all finite and >= 0 (shifted so the first is 0).
    amplitudes : array_like of float
        Impulse amplitudes [-] (same length as ``times_s``).

    Raises
    ------
    ValidationError
        Empty, mismatched lengths, non-finite values or negative times.
    """

    times_s: np.ndarray
    amplitudes: np.ndarray

    def __init__(self, times_s: Iterable[float], amplitudes: Iterable[float]) -> None:
        t = np.asarray(times_s, dtype=float).ravel()
        a = np.asarray(amplitudes, dtype=float).ravel()
        if t.size == 0:
            raise ValidationError("an impulse sequence needs at least one impulse", field="times_s")
        if t.shape != a.shape:
            raise ValidationError(
                f"times_s has {t.size} values but amplitudes has {a.size}", field="amplitudes"
            )
        if not np.all(np.isfinite(t)):
            raise ValidationError("times_s must be finite", field="times_s")
        if not np.all(np.isfinite(a)):
            raise ValidationError("amplitudes must be finite", field="amplitudes")
        if np.any(t < 0):
            raise ValidationError(
                f"times_s must be >= 0 s, got {float(t.min())!r}", field="times_s"
            )
        t, a = _merge(t, a)
        t = t - t[0]
        t.setflags(write=False)
        a.setflags(write=False)
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "amplitudes", a)

    # -------------------------------------------------------------- properties

    @property
    def duration_s(self) -> float:
        """Time of the last impulse [s] (the delay the shaper adds to a move)."""
        return float(self.times_s[-1])

    @property
    def n_impulses(self) -> int:
        """Number of impulses after merging."""
        return int(self.times_s.size)

    @property
    def amplitude_sum(self) -> float:
        """Sum of the amplitudes [-] (1 for a shaper that keeps the final value)."""
        return float(self.amplitudes.sum())

    def __len__(self) -> int:
        return self.n_impulses

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ImpulseSequence):
            return NotImplemented
        return np.array_equal(self.times_s, other.times_s) and np.array_equal(
            self.amplitudes, other.amplitudes
        )

    def __hash__(self) -> int:
        return hash((self.times_s.tobytes(), self.amplitudes.tobytes()))

    def __repr__(self) -> str:
        pairs = ", ".join(
            f"({t:.6g} s, {a:.6g})" for t, a in zip(self.times_s, self.amplitudes, strict=True)
        )
        return f"ImpulseSequence([{pairs}])"

    # -------------------------------------------------------------- operations

    def convolve(self, other: ImpulseSequence) -> ImpulseSequence:
        """Convolution with ``other`` (multi-mode shaping): every pair of impulses."""
        return convolve(self, other)

    def scaled_in_time(self, factor: float) -> ImpulseSequence:
        """The same shape with every time multiplied by ``factor`` (> 0)."""
        return ImpulseSequence(self.times_s * float(factor), self.amplitudes)

    def to_dict(self) -> dict:
        """JSON form ``{"impulses": [{"time_s", "amplitude"}...], "duration_s"}``."""
        return {
            "impulses": [
                {"time_s": float(t), "amplitude": float(a)}
                for t, a in zip(self.times_s, self.amplitudes, strict=True)
            ],
            "duration_s": self.duration_s,
        }


def convolve(*sequences: ImpulseSequence) -> ImpulseSequence:
    """Convolve impulse sequences (the multi-mode shaper of the seed's eq. 8).

    Parameters
    ----------
    *sequences : ImpulseSequence
        One or more sequences.

    Returns
    -------
    ImpulseSequence
        Impulses at every sum of times [s], amplitudes the products; coincident
        impulses merged. Its duration is the sum of the durations.
    """
    if not sequences:
        raise ValidationError("convolve needs at least one impulse sequence")
    t = sequences[0].times_s
    a = sequences[0].amplitudes
    for seq in sequences[1:]:
        t = np.add.outer(t, seq.times_s).ravel()
        a = np.multiply.outer(a, seq.amplitudes).ravel()
    return ImpulseSequence(t, a)


def _merge(t: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort by time and add the amplitudes of impulses closer than MERGE_TOL_S."""
    order = np.argsort(t, kind="stable")
    t = t[order]
    a = a[order]
    new_group = np.concatenate(([True], np.diff(t) > MERGE_TOL_S))
    starts = np.flatnonzero(new_group)
    return t[starts].copy(), np.add.reduceat(a, starts)
