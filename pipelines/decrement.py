"""Free-response analysis by the logarithmic decrement (seed eqs. 4–5).

A free response (tip released from an initial displacement with the servo
holding the base) is low-passed, its peaks and troughs are located, and each
cycle's amplitude, period and decrement δ_n = ln(x_n / x_{n+1}) (eq. 4) give the
damped frequency and ζ = δ / √(4π² + δ²) (eq. 5).

The seed saw the decay envelope flatten after about three cycles: while the base
still moves, track friction damps the mode; once the base stops only the spring's
structural damping is left. That is detected and reported as two regimes, from
the base motion when a base signal is given, else from a change point in the
log-amplitude per cycle.

Amplitudes are measured from each peak to the mean of the troughs either side,
which makes them immune to an offset (the accelerometer's bias) while keeping
the ratio of successive amplitudes exactly exp(-δ) for a damped sinusoid.

Each regime's damped frequency comes from its zero crossings, not from its peak
times: the zeros of e^(−σt)·sin(ω_d t + φ) are exactly π/ω_d apart, and a
crossing is timed on the signal's steepest slope, where noise moves it least,
whereas a peak is timed on a parabola through the three flattest samples of a
cycle. The crossings (about one midline for the whole free response, linearly
interpolated between samples) are fitted by t_k = t_0 + k·T_d/2 ± Δ, one slope
and one intercept for the rising and one for the falling crossings: an error of
the midline moves the two directions oppositely and cancels. On a clean
1.83 Hz decay with 3 % noise the peak periods are off by up to ~1 %; the
crossings by ~0.05 %. A regime of two fast-decaying cycles (the base still
moving) has three or four crossings: there a midline taken from the regime's own
samples was off by 8 % of the amplitude on the simulated stage's loaded tip, and
a single line through an odd count of half periods kept its error (f_d +1.4 %);
with both measures, within 0.4 % of the simulator's tip-to-base oscillation.
The peak periods stay in the per-cycle table (the seed's method);
:func:`pipelines.free_response.analyze_free_response` adds a damped-sinusoid
fit per regime.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import signal

from common.errors import ValidationError
from common.strict_json import strict_json
from pipelines.filters import DEFAULT_CUTOFF_HZ, lowpass, sample_rate_from_time

__all__ = [
    "Cycle",
    "DecrementResult",
    "Regime",
    "dominant_freq_hz",
    "log_decrement",
    "zero_crossing_freq_hz",
    "zeta_from_log_decrement",
]

_MIN_REGIME_CYCLES = 3  # amplitudes per regime (two decrements at least)
_REGIME_RATIO = 1.3  # δ of the fast regime over the slow one before we call it two regimes
_BASE_STOPPED_FRAC = 0.1  # base motion per cycle below this fraction of its largest: stopped


@dataclass(frozen=True)
class Cycle:
    """One cycle of the free response.

    ``t_s`` is the time of the cycle's peak [s], ``amplitude`` half the height of
    the peak over the mean of its neighbouring troughs (signal unit),
    ``period_s`` the time to the next peak, ``log_decrement`` ln(x_n / x_{n+1})
    to the next cycle and ``zeta`` from eq. 5 (the last cycle has no successor: NaN).
    """

    index: int
    t_s: float
    amplitude: float
    period_s: float
    log_decrement: float
    zeta: float


@dataclass(frozen=True)
class Regime:
    """A run of cycles with one decay rate.

    ``name`` is ``"single"``, or ``"base_moving"`` / ``"base_stopped"`` when two
    were found; ``first_cycle``..``last_cycle`` index :attr:`DecrementResult.cycles`.
    """

    name: str
    first_cycle: int
    last_cycle: int
    t_start_s: float
    t_end_s: float
    damped_freq_hz: float
    log_decrement: float
    zeta: float

    @property
    def n_cycles(self) -> int:
        """Number of cycle amplitudes in the regime."""
        return self.last_cycle - self.first_cycle + 1


@dataclass(frozen=True)
class DecrementResult:
    """Outcome of :func:`log_decrement`.

    ``damped_freq_hz``, ``log_decrement`` and ``zeta`` are those of the regime
    with the most cycles (``primary_regime`` indexes it): the best-determined one,
    in the seed's case the long structural decay once the base has stopped, which
    is what its Table 3 reports; every regime is in ``regimes``.
    ``detected_by`` says how the regimes were split: ``"base"``, ``"change_point"``
    or ``"none"``.
    """

    damped_freq_hz: float
    zeta: float
    log_decrement: float
    cycles: list[Cycle]
    regimes: list[Regime]
    detected_by: str
    primary_regime: int
    sample_rate_hz: float
    cutoff_hz: float | None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON form (docs/cli.md#decrement, plus ``regimes``); NaN becomes None."""
        return strict_json(
            {
                "damped_freq_hz": self.damped_freq_hz,
                "zeta": self.zeta,
                "log_decrement": self.log_decrement,
                "cycles": [asdict(c) for c in self.cycles],
                "regimes": [{**asdict(r), "n_cycles": r.n_cycles} for r in self.regimes],
                "detected_by": self.detected_by,
                "primary_regime": self.primary_regime,
                "sample_rate_hz": self.sample_rate_hz,
                "cutoff_hz": self.cutoff_hz,
            }
        )


def zeta_from_log_decrement(delta: float | np.ndarray) -> float | np.ndarray:
    """Damping ratio from the log decrement per cycle, eq. (5) of the seed.

    ζ = δ / √((2π)² + δ²); δ dimensionless (per cycle), ζ dimensionless.
    """
    d = np.asarray(delta, dtype=float)
    z = d / np.sqrt((2 * np.pi) ** 2 + d**2)
    return float(z) if z.ndim == 0 else z


def dominant_freq_hz(x: np.ndarray, sample_rate_hz: float, min_freq_hz: float = 0.2) -> float:
    """Frequency [Hz] of the largest spectral peak above ``min_freq_hz`` (Hann window,
    zero-padded FFT, parabolic interpolation between bins)."""
    xs = np.asarray(x, dtype=float) - np.mean(x)
    n_fft = int(2 ** math.ceil(math.log2(max(16 * xs.size, 1 << 16))))
    spec = np.abs(np.fft.rfft(xs * np.hanning(xs.size), n_fft))
    freq = np.fft.rfftfreq(n_fft, 1.0 / sample_rate_hz)
    spec[freq < min_freq_hz] = 0.0
    k = int(np.argmax(spec))
    if 0 < k < spec.size - 1:
        a, b, c = spec[k - 1], spec[k], spec[k + 1]
        denom = a - 2 * b + c
        shift = 0.5 * (a - c) / denom if denom != 0 else 0.0
        return float(freq[k] + shift * (freq[1] - freq[0]))
    return float(freq[k])


def _refine(y: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Sub-sample extremum positions by a parabola through three samples."""
    idx = np.asarray(idx)
    a, b, c = y[np.maximum(idx - 1, 0)], y[idx], y[np.minimum(idx + 1, y.size - 1)]
    denom = a - 2 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.where(denom != 0, 0.5 * (a - c) / denom, 0.0)
    return idx + np.clip(shift, -0.5, 0.5)


def _noise_rms(x: np.ndarray, xf: np.ndarray) -> float:
    """Robust rms of what the low-pass removed (an estimate of the sensor noise)."""
    resid = x - xf
    return float(1.4826 * np.median(np.abs(resid - np.median(resid))))


def _line_fit(n: np.ndarray, ln_a: np.ndarray, w: np.ndarray) -> tuple[float, float, float]:
    """Weighted LS line ln_a ≈ p0 + p1 n; returns (p0, p1, weighted SSE)."""
    sw = np.sqrt(w)
    design = np.column_stack([np.ones_like(n), n]) * sw[:, None]
    coef, *_ = np.linalg.lstsq(design, ln_a * sw, rcond=None)
    sse = float(np.sum((design @ coef - ln_a * sw) ** 2))
    return float(coef[0]), float(coef[1]), sse


def _change_point(amps: np.ndarray) -> int | None:
    """Index of the first cycle of the slow regime, or None when one line explains it.

    Two weighted lines through ln(amplitude) versus cycle index (weights A², since
    the noise in ln A goes as 1/A); the split with the least total error wins if it
    cuts the error by 4× and the first slope is steeper by :data:`_REGIME_RATIO`.
    """
    n_amp = amps.size
    if n_amp < 2 * _MIN_REGIME_CYCLES:
        return None
    n = np.arange(n_amp, dtype=float)
    ln_a = np.log(amps)
    w = (amps / amps[0]) ** 2
    _, _, sse_one = _line_fit(n, ln_a, w)
    best: tuple[float, int, float, float] | None = None
    for k in range(_MIN_REGIME_CYCLES, n_amp - _MIN_REGIME_CYCLES + 1):
        # separate lines: the cycle straddling the change mixes both rates and
        # joins whichever line it fits
        _, s1, e1 = _line_fit(n[:k], ln_a[:k], w[:k])
        _, s2, e2 = _line_fit(n[k:], ln_a[k:], w[k:])
        if best is None or e1 + e2 < best[0]:
            best = (e1 + e2, k, -s1, -s2)
    assert best is not None
    sse_two, k, d1, d2 = best
    if d1 > 0 and d1 > _REGIME_RATIO * max(d2, 1e-12) and sse_two < 0.25 * sse_one:
        return k
    return None


def _base_stop_cycle(base: np.ndarray, peaks: np.ndarray) -> int | None:
    """First cycle after which the base's peak-to-peak motion stays below
    :data:`_BASE_STOPPED_FRAC` of its largest per-cycle motion."""
    p2p = np.array([np.ptp(base[int(a) : int(b) + 1]) for a, b in itertools.pairwise(peaks)])
    if p2p.size < 2 or not np.max(p2p) > 0:
        return None
    moving = p2p >= _BASE_STOPPED_FRAC * np.max(p2p)
    last_moving = int(np.nonzero(moving)[0][-1])
    k = last_moving + 1
    if k < _MIN_REGIME_CYCLES - 1 or peaks.size - k < _MIN_REGIME_CYCLES:
        return None
    return k


def _crossings(tw: np.ndarray, d: np.ndarray, min_gap_s: float) -> np.ndarray:
    """Times [s] where ``d`` changes sign (linear interpolation), a burst of crossings
    closer than ``min_gap_s`` (noise near a zero) merged into its mean."""
    s = np.signbit(d)
    idx = np.nonzero(s[1:] != s[:-1])[0]
    if idx.size == 0:
        return np.empty(0)
    frac = d[idx] / (d[idx] - d[idx + 1])
    tc = tw[idx] + frac * (tw[idx + 1] - tw[idx])
    groups = np.concatenate([[0], np.cumsum(np.diff(tc) > min_gap_s)])
    return np.array([tc[groups == g].mean() for g in range(int(groups[-1]) + 1)])


def _midline(tw: np.ndarray, yw: np.ndarray, gap_s: float) -> float:
    """The offset of an oscillation [signal unit]: the median of its means over whole
    cycles (crossing k to k + 2), refined once with the first guess's crossings; NaN
    when fewer than three crossings are found."""
    mid = float(np.median(yw))
    for _ in range(2):
        tc = _crossings(tw, yw - mid, gap_s)
        if tc.size < 3:
            return float("nan")
        ic = np.searchsorted(tw, tc)
        mid = float(np.median([np.mean(yw[a:b]) for a, b in zip(ic[:-2], ic[2:], strict=True)]))
    return mid


def zero_crossing_freq_hz(
    t_s: np.ndarray,
    y: np.ndarray,
    t_start_s: float,
    t_end_s: float,
    freq_guess_hz: float,
    midline: float | None = None,
) -> float:
    """Damped frequency [Hz] from the zero crossings of ``y`` in [t_start_s, t_end_s].

    Crossings of ``midline`` (default: estimated in the window, :func:`_midline`)
    are interpolated linearly between samples, bursts within a quarter period
    merged, numbered by their spacing in half periods of ``freq_guess_hz`` (a
    missed or extra crossing does not shift the rest) and fitted by
    t_k = t_0 + k T_d/2 ± Δ, one Δ for the rising and the falling crossings each
    (an error of the midline cancels to first order). NaN when fewer than three
    are found.
    """
    t = np.asarray(t_s, dtype=float)
    i0, i1 = int(np.searchsorted(t, t_start_s)), int(np.searchsorted(t, t_end_s, side="right"))
    tw, yw = t[i0:i1], np.asarray(y, dtype=float)[i0:i1]
    if tw.size < 8 or not freq_guess_hz > 0:
        return float("nan")
    gap = 0.25 / freq_guess_hz
    mid = _midline(tw, yw, gap) if midline is None else float(midline)
    if not math.isfinite(mid):
        return float("nan")
    tc = _crossings(tw, yw - mid, gap)
    if tc.size < 3:
        return float("nan")
    k = np.concatenate([[0.0], np.cumsum(np.round(np.diff(tc) * 2.0 * freq_guess_hz))])
    if k[-1] < 2:
        return float("nan")
    # A midline off by ε delays the rising crossings and advances the falling ones
    # (or the reverse) by Δ ≈ ε / (A ω_d), so successive half periods alternate
    # T_d/2 ± 2Δ, and one line through all crossings keeps what does not cancel (a
    # whole 2Δ over an odd count of half periods). One slope with an intercept per
    # direction (the parity of k) takes the period from rising to rising and
    # falling to falling crossings only, where Δ cancels.
    parity = np.where(np.mod(k, 2.0) > 0.5, 1.0, -1.0)
    design = np.column_stack([np.ones_like(k), k, parity])
    half_period = float(np.linalg.lstsq(design, tc, rcond=None)[0][1])
    return 0.5 / half_period if half_period > 0 else float("nan")


def _regime(
    name: str,
    cycles: list[Cycle],
    first: int,
    last: int,
    t: np.ndarray | None = None,
    y: np.ndarray | None = None,
    midline: float | None = None,
) -> Regime:
    amps = np.array([c.amplitude for c in cycles[first : last + 1]])
    n = np.arange(amps.size, dtype=float)
    if amps.size >= 2:
        _, slope, _ = _line_fit(n, np.log(amps), (amps / amps[0]) ** 2)
        delta = -slope
    else:
        delta = float("nan")
    periods = np.array([c.t_s for c in cycles[first : last + 1]])
    freq = (periods.size - 1) / (periods[-1] - periods[0]) if periods.size >= 2 else float("nan")
    if t is not None and periods.size >= 2:
        # from the regime's first peak to its last (a quarter period either side: the
        # crossings around them), about the midline of the whole free response
        quarter = 0.25 / freq
        fz = zero_crossing_freq_hz(
            t, y, periods[0] - quarter, periods[-1] + quarter, freq, midline=midline
        )
        if math.isfinite(fz) and abs(fz / freq - 1.0) < 0.1:
            freq = fz
    return Regime(
        name=name,
        first_cycle=first,
        last_cycle=last,
        t_start_s=cycles[first].t_s,
        t_end_s=cycles[last].t_s,
        damped_freq_hz=float(freq),
        log_decrement=float(delta),
        zeta=float(zeta_from_log_decrement(delta)),
    )


def log_decrement(
    t_s: np.ndarray,
    x: np.ndarray,
    *,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    base_m: np.ndarray | None = None,
    t_start_s: float | None = None,
    min_amplitude_frac: float = 0.02,
    detect_regimes: bool = True,
) -> DecrementResult:
    """Damped frequency and damping ratio of a free response by the log decrement.

    Parameters
    ----------
    t_s : array_like
        Sample times [s], uniformly spaced.
    x : array_like
        The free response: tip acceleration [V] or tip position [m] (any unit:
        only ratios of amplitudes matter).
    cutoff_hz : float or None
        Zero-phase low-pass cut-off [Hz] (20 Hz as in the seed); None: no filter.
    base_m : array_like, optional
        Base position [m] on the same time base; when given, the two decay
        regimes are split where the base stops moving.
    t_start_s : float, optional
        Where the free response starts [s]; default: at the largest excursion.
    min_amplitude_frac : float
        Cycles below this fraction of the first amplitude (or below 3× the noise)
        are not used.
    detect_regimes : bool
        Look for the two decay regimes; False: one regime over all cycles.

    Returns
    -------
    DecrementResult
        Per-cycle amplitudes, periods and decrements, and per-regime f_d [Hz],
        δ and ζ.

    Raises
    ------
    ValidationError
        Fewer than three usable cycles.
    """
    t = np.asarray(t_s, dtype=float)
    xs = np.asarray(x, dtype=float)
    if t.shape != xs.shape:
        raise ValidationError(f"t_s {t.shape} and x {xs.shape} differ in shape", field="x")
    fs = sample_rate_from_time(t)
    xf = lowpass(xs, fs, cutoff_hz) if cutoff_hz is not None else xs.copy()
    noise = _noise_rms(xs, xf) * (math.sqrt(2 * cutoff_hz / fs) if cutoff_hz else 1.0)

    if t_start_s is None:
        tail = xf[int(0.8 * xf.size) :]
        i0 = int(np.argmax(np.abs(xf - np.median(tail))))
    else:
        i0 = int(np.searchsorted(t, t_start_s))
    y = xf[i0:]
    if y.size < 8:
        raise ValidationError(f"free response from t = {t[i0]} s is too short", field="t_start_s")
    f_guess = dominant_freq_hz(y, fs)
    distance = max(1, int(0.6 * fs / f_guess))
    peaks, _ = signal.find_peaks(y, distance=distance)
    troughs, _ = signal.find_peaks(-y, distance=distance)

    cycles_raw: list[tuple[float, float, int]] = []  # (peak time, amplitude, peak sample)
    for p, pos in zip(peaks, _refine(y, peaks), strict=False):
        before, after = troughs[troughs < p], troughs[troughs > p]
        if before.size == 0:
            continue  # no trough before: the amplitude could not be centred on the peak
        if after.size == 0:
            break
        # peak minus the mean of the troughs either side, halved: offset-free and centred
        # on the peak, so successive ratios are exactly exp(-δ) for a damped sinusoid
        amp = 0.5 * (y[p] - 0.5 * (y[before[-1]] + y[after[0]]))
        cycles_raw.append((t[i0] + pos / fs, float(amp), int(p)))
    if not cycles_raw:
        raise ValidationError("no oscillation found in the free response", field="x")
    a0 = max(c[1] for c in cycles_raw)
    first = int(np.argmax([c[1] for c in cycles_raw]))
    floor = max(min_amplitude_frac * a0, 3.0 * noise)
    kept: list[tuple[float, float, int]] = []
    for c in cycles_raw[first:]:
        if c[1] < floor:
            break
        if kept and not 0.75 / f_guess < c[0] - kept[-1][0] < 1.25 / f_guess:
            break  # a spurious or missed peak: the cycle train ends here
        kept.append(c)
    if len(kept) < 3:
        raise ValidationError(
            f"only {len(kept)} cycles above the noise floor {floor:.3g}; need 3", field="x"
        )
    cycles: list[Cycle] = []
    for n, (tp, amp, _) in enumerate(kept):
        if n + 1 < len(kept):
            period = kept[n + 1][0] - tp
            delta = math.log(amp / kept[n + 1][1])
            zeta = float(zeta_from_log_decrement(delta))
        else:
            period = delta = zeta = float("nan")
        cycles.append(Cycle(n, float(tp), amp, float(period), float(delta), zeta))

    split: int | None = None
    detected_by = "none"
    if detect_regimes:
        if base_m is not None:
            base = np.asarray(base_m, dtype=float)[i0:]
            base = lowpass(base, fs, cutoff_hz) if cutoff_hz is not None else base
            split = _base_stop_cycle(base, np.array([c[2] for c in kept]))
            detected_by = "base" if split is not None else "none"
        else:
            split = _change_point(np.array([c.amplitude for c in cycles]))
            detected_by = "change_point" if split is not None else "none"
    tw = t[i0:]
    # one midline for every regime, over all the cycles: a regime of one or two fast-
    # decaying cycles (the base still moving) has too few whole cycles to find its own
    # (the means over them are off by the decay itself); 8 % of the amplitude on the
    # simulated stage's loaded first regime, against 0.1 % over all the cycles
    quarter = 0.25 / f_guess
    span = (tw >= cycles[0].t_s - quarter) & (tw <= cycles[-1].t_s + quarter)
    mid = _midline(tw[span], y[span], quarter)
    midline = mid if math.isfinite(mid) else None
    if split is None:
        regimes = [_regime("single", cycles, 0, len(cycles) - 1, tw, y, midline)]
    else:
        regimes = [
            _regime("base_moving", cycles, 0, split - 1, tw, y, midline),
            _regime("base_stopped", cycles, split, len(cycles) - 1, tw, y, midline),
        ]
    primary = max(range(len(regimes)), key=lambda i: (regimes[i].n_cycles, i))
    top = regimes[primary]
    return DecrementResult(
        damped_freq_hz=top.damped_freq_hz,
        zeta=top.zeta,
        log_decrement=top.log_decrement,
        cycles=cycles,
        regimes=regimes,
        detected_by=detected_by,
        primary_regime=primary,
        sample_rate_hz=fs,
        cutoff_hz=cutoff_hz,
        extra={"noise_rms": noise, "start_s": float(t[i0])},
    )
