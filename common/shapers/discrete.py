"""Shapers at a sample rate: discretisation to taps, and the per-tick delay-line stepper.

Two discretisations:

* ``exact`` (default): an impulse at ``t = (k + α) T_s`` becomes ``(1 - α) A`` at
  sample k and ``α A`` at k + 1. Amplitude sum and first moment (the impulse's
  time) are kept, so the taps act at the exact impulse times to first order.
* ``floor``: the seed appendix's rounding, per mode before the convolution. As
  in the MATLAB (``k2 = floor((1/2)*(Td/Ts)) + 1``, ``k3 = 2*k2 - 1``, 1-based),
  a mode counts whole samples per half damped period and puts an impulse at m
  half periods on m times that count; other impulse times are floored.

The stepper is a circular buffer of past references with one tap per non-zero
coefficient: O(taps) per tick in plain floats, the same output as
``scipy.signal.lfilter(taps.to_fir(), [1], x)``.
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass

import numpy as np

from common.checks import positive
from common.errors import ValidationError
from common.schemas import ModeSpec, ShaperFile
from common.shapers.design import design_mode, design_shaper
from common.shapers.impulses import ImpulseSequence

__all__ = [
    "DISCRETIZATIONS",
    "UNROLL_MAX_TAPS",
    "ShaperStepper",
    "Taps",
    "discretize",
    "discretize_shaper",
    "mode_damped_period_s",
]

DISCRETIZATIONS = ("exact", "floor")
#: Most taps a :class:`ShaperStepper` sums written out; more are summed in a loop.
UNROLL_MAX_TAPS = 64

# A sample position within this of an integer is on that sample (float noise:
# 0.3 / 0.001 = 299.99999999999994).
_ON_SAMPLE = 1e-9


@dataclass(frozen=True, eq=False)
class Taps:
    """A discretised shaper: FIR coefficients at sample delays.

    Attributes
    ----------
    delays : numpy.ndarray of int
        Sample delays, ascending, unique, first 0.
    amplitudes : numpy.ndarray of float
        Coefficient at each delay [-] (zeros dropped).
    sample_rate_hz : float
        Sample rate the delays count [Hz].
    """

    delays: np.ndarray
    amplitudes: np.ndarray
    sample_rate_hz: float

    @classmethod
    def from_pairs(cls, delays, amplitudes, sample_rate_hz: float) -> Taps:
        """Build from unsorted delays (duplicates add, zero coefficients dropped)."""
        d = np.asarray(delays, dtype=np.int64).ravel()
        a = np.asarray(amplitudes, dtype=float).ravel()
        if d.size == 0 or d.shape != a.shape:
            raise ValidationError("taps need matching, non-empty delays and amplitudes")
        if np.any(d < 0):
            raise ValidationError("tap delays must be >= 0 samples", field="delays")
        uniq, inv = np.unique(d, return_inverse=True)
        acc = np.zeros(uniq.size)
        np.add.at(acc, inv, a)
        keep = acc != 0.0
        if not np.any(keep):
            raise ValidationError("all tap amplitudes are zero", field="amplitudes")
        uniq, acc = uniq[keep], acc[keep]
        uniq.setflags(write=False)
        acc.setflags(write=False)
        return cls(uniq, acc, float(sample_rate_hz))

    @property
    def n_taps(self) -> int:
        """Number of non-zero coefficients."""
        return int(self.delays.size)

    @property
    def length(self) -> int:
        """Length of the dense FIR (last delay + 1): the seed's "747 elements"."""
        return int(self.delays[-1]) + 1

    @property
    def duration_s(self) -> float:
        """Delay of the last tap [s]."""
        return float(self.delays[-1]) / self.sample_rate_hz

    def to_fir(self) -> np.ndarray:
        """Dense FIR numerator (``lfilter(taps.to_fir(), [1], x)``)."""
        fir = np.zeros(self.length)
        fir[self.delays] = self.amplitudes
        return fir

    def as_impulses(self) -> ImpulseSequence:
        """The taps as impulses at their sample times [s] (for V(ω, ζ) of the discrete shaper)."""
        return ImpulseSequence(self.delays / self.sample_rate_hz, self.amplitudes)

    def convolve(self, other: Taps) -> Taps:
        """Convolution with taps at the same sample rate (multi-mode, eq. 8 of the seed)."""
        if other.sample_rate_hz != self.sample_rate_hz:
            raise ValidationError("cannot convolve taps of different sample rates")
        return Taps.from_pairs(
            np.add.outer(self.delays, other.delays).ravel(),
            np.multiply.outer(self.amplitudes, other.amplitudes).ravel(),
            self.sample_rate_hz,
        )


def _check_rate(sample_rate_hz: float) -> float:
    return positive("sample_rate_hz", sample_rate_hz)


def _check_method(method: str) -> str:
    if method not in DISCRETIZATIONS:
        raise ValidationError(
            f"discretization {method!r} is not one of {', '.join(DISCRETIZATIONS)}",
            field="discretization",
        )
    return method


def discretize(
    seq: ImpulseSequence,
    sample_rate_hz: float,
    method: str = "exact",
    *,
    damped_period_s: float | None = None,
) -> Taps:
    """Taps of one impulse sequence at a sample rate.

    Parameters
    ----------
    seq : ImpulseSequence
        The shaper [s].
    sample_rate_hz : float
        Loop rate [Hz].
    method : {"exact", "floor"}
        ``exact`` splits each impulse between its neighbouring samples; ``floor``
        rounds down as the seed's appendix.
    damped_period_s : float, optional
        With ``floor``: the mode's damped period T_d [s]; impulses at whole half
        periods then sit on multiples of ``floor((1/2)*(Td/Ts))`` samples, exactly
        as the appendix computes them.

    Returns
    -------
    Taps
        Coefficients at sample delays.
    """
    fs = _check_rate(sample_rate_hz)
    _check_method(method)
    x = seq.times_s * fs
    if method == "floor":
        k = np.floor(x + _ON_SAMPLE).astype(np.int64)
        if damped_period_s is not None:
            ts = 1.0 / fs
            half = math.floor((1 / 2) * (damped_period_s / ts))  # the appendix's k2 - 1
            m = seq.times_s / (damped_period_s / 2)
            on_half = np.abs(m - np.round(m)) < _ON_SAMPLE
            k = np.where(on_half, np.round(m).astype(np.int64) * half, k)
        return Taps.from_pairs(k, seq.amplitudes, fs)
    k = np.floor(x)
    alpha = x - k
    snap_up = alpha > 1.0 - _ON_SAMPLE
    k = np.where(snap_up, k + 1, k).astype(np.int64)
    alpha = np.where(snap_up | (alpha < _ON_SAMPLE), 0.0, alpha)
    delays = np.concatenate((k, k + 1))
    amps = np.concatenate((seq.amplitudes * (1.0 - alpha), seq.amplitudes * alpha))
    return Taps.from_pairs(delays, amps, fs)


def mode_damped_period_s(mode: ModeSpec) -> float | None:
    """Damped period T_d [s] of a mode (None for ``custom``/``si`` modes).

    ``1 / damped_freq_hz`` when the file gives the damped frequency (the seed's
    ``Td = 1/f_d``), else ``1 / (freq_hz sqrt(1 - ζ²))``.
    """
    if mode.method in ("custom", "si"):
        return None
    return 1.0 / mode.damped_hz


def discretize_shaper(shaper: ShaperFile, sample_rate_hz: float, method: str | None = None) -> Taps:
    """Taps of a shaper file at a sample rate.

    Parameters
    ----------
    shaper : ShaperFile
        The shaper.
    sample_rate_hz : float
        Loop rate [Hz].
    method : {"exact", "floor"}, optional
        Overrides ``shaper.discretization``. ``exact`` convolves the exact
        impulse times, then splits; ``floor`` rounds each mode as the seed's
        appendix, then convolves the taps (its eq. 8).

    Returns
    -------
    Taps
        The discretised multi-mode shaper.
    """
    method = _check_method(method or shaper.discretization)
    fs = _check_rate(sample_rate_hz)
    if method == "exact":
        return discretize(design_shaper(shaper), fs, "exact")
    taps = None
    for i, mode in enumerate(shaper.modes):
        t = discretize(
            design_mode(mode, f"modes.{i}"),
            fs,
            "floor",
            damped_period_s=mode_damped_period_s(mode),
        )
        taps = t if taps is None else taps.convolve(t)
    return taps  # type: ignore[return-value]


class ShaperStepper:
    """The shaper on the 1 kHz tick: a delay line with one tap per coefficient.

    Parameters
    ----------
    times_s : array_like of float
        Impulse times [s].
    amplitudes : array_like of float
        Impulse amplitudes [-].
    sample_rate_hz : float
        Tick rate [Hz].
    discretization : {"exact", "floor"}
        How impulse times map to samples (see :func:`discretize`).

    Notes
    -----
    ``step(x)`` pushes the raw reference ``x`` [m] of a tick and returns the
    shaped reference [m]. It costs O(number of taps) in plain Python floats and
    allocates nothing: a preallocated list holds the last ``length`` references
    and a negative list index wraps the circular read. Up to
    :data:`UNROLL_MAX_TAPS` taps, each stepper's ``step`` is compiled for its own
    taps, the sum written out (~25 % less per tick on the seed's 10 taps than
    the loop over the taps; same result to the bit, tested). ``step(x)`` equals
    ``lfilter(taps.to_fir(), [1], x)`` sample by sample after ``reset(0.0)``.
    """

    __slots__ = ("_buf", "_head", "_pairs", "_size", "step", "taps")

    def __init__(
        self,
        times_s,
        amplitudes,
        sample_rate_hz: float,
        discretization: str = "exact",
    ) -> None:
        seq = ImpulseSequence(times_s, amplitudes)
        self._init_taps(discretize(seq, sample_rate_hz, discretization))

    def _init_taps(self, taps: Taps) -> None:
        self.taps = taps
        self._size = taps.length
        self._pairs = tuple(
            (int(k), float(a)) for k, a in zip(taps.delays, taps.amplitudes, strict=True)
        )
        self._buf = [0.0] * self._size
        self._head = 0
        step = _unrolled_step(self._pairs) if len(self._pairs) <= UNROLL_MAX_TAPS else _step_loop
        self.step = types.MethodType(step, self)

    @classmethod
    def from_taps(cls, taps: Taps) -> ShaperStepper:
        """A stepper running already-discretised taps."""
        self = cls.__new__(cls)
        self._init_taps(taps)
        return self

    @classmethod
    def from_sequence(
        cls, seq: ImpulseSequence, sample_rate_hz: float, discretization: str = "exact"
    ) -> ShaperStepper:
        """A stepper for an impulse sequence."""
        return cls.from_taps(discretize(seq, sample_rate_hz, discretization))

    @classmethod
    def from_file(cls, shaper: ShaperFile, sample_rate_hz: float) -> ShaperStepper:
        """A stepper for a shaper file, with the file's ``discretization``."""
        return cls.from_taps(discretize_shaper(shaper, sample_rate_hz))

    @property
    def n_taps(self) -> int:
        """Taps evaluated per tick."""
        return len(self._pairs)

    @property
    def length(self) -> int:
        """Samples of history held (last delay + 1)."""
        return self._size

    def reset(self, x0: float = 0.0) -> None:
        """Fill the history with ``x0`` [m]: a shaper started at rest at x0 outputs x0."""
        x0 = float(x0)
        buf = self._buf
        for i in range(self._size):
            buf[i] = x0
        self._head = 0


def _step_loop(self: ShaperStepper, x: float) -> float:
    """``ShaperStepper.step`` for any number of taps."""
    h = self._head + 1
    if h == self._size:
        h = 0
    self._head = h
    buf = self._buf
    buf[h] = x
    y = 0.0
    for k, a in self._pairs:
        y += a * buf[h - k]  # h - k >= -(size - 1): a negative index wraps
    return y


def _unrolled_step(pairs: tuple[tuple[int, float], ...]):
    """``ShaperStepper.step`` compiled for ``pairs`` ((delay, amplitude), ...).

    The same operations as :func:`_step_loop` in the same order (``0.0 + a0*x0 +
    a1*x1 ...``, left to right), so the same floats; only the loop is gone. The
    source holds nothing but ``repr`` of floats and ints.
    """
    terms = "".join(f" + {float(a)!r} * buf[h - {int(k)}]" for k, a in pairs)
    source = (
        "def step(self, x):\n"
        "    h = self._head + 1\n"
        "    if h == self._size:\n"
        "        h = 0\n"
        "    self._head = h\n"
        "    buf = self._buf\n"
        "    buf[h] = x\n"
        f"    return 0.0{terms}\n"
    )
    namespace: dict = {}
    exec(compile(source, "<ShaperStepper.step>", "exec"), namespace)
    return namespace["step"]
