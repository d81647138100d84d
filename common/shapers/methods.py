"""Shaper methods: one pure function per method and the one table of methods and limits.

Each function takes the mode's undamped natural frequency [Hz] and damping ratio
and returns an :class:`ImpulseSequence`. Closed forms are exact for damped modes
(ZV, ZVD, ZVDD: Singer & Seering 1990, Singhose; MZV: Singhose's modified ZV,
impulses 3/8 of a damped period apart). The EI family and the unity-magnitude
shapers are solved numerically from their constraint equations for ζ > 0
(:mod:`common.shapers.robust`); SI is an optimisation (:mod:`common.shapers.si`).

:data:`METHODS` is both the registry and the limits: a mode file, the CLI and
the REST API look methods up there, and every design function checks its inputs
against its own row (:func:`check_mode_inputs`, the one check of a mode's inputs).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from common.errors import ValidationError
from common.shapers.impulses import ImpulseSequence
from common.shapers.robust import ei_normalized, um_normalized

__all__ = [
    "CUSTOM_SUM_TOL",
    "DEFAULT_V_TOL",
    "METHODS",
    "MethodInfo",
    "check_mode_inputs",
    "custom",
    "ei",
    "mzv",
    "three_hump_ei",
    "two_hump_ei",
    "um_zv",
    "um_zvd",
    "zv",
    "zvd",
    "zvdd",
]

#: Tolerable vibration of the EI family and SI when a file does not say [-].
DEFAULT_V_TOL = 0.05
#: A custom shaper's amplitudes must sum to 1 within this [-].
CUSTOM_SUM_TOL = 1e-9


@dataclass(frozen=True)
class MethodInfo:
    """One row of the method table.

    Attributes
    ----------
    name : str
        Spelling in files, the CLI and the API.
    design : callable or None
        ``design(freq_hz, zeta, v_tol=None)`` -> ImpulseSequence, its inputs checked
        by :func:`check_mode_inputs` (a ``v_tol`` refused where it does not apply);
        None: ``custom``/``si``, designed from other inputs, see
        :mod:`common.shapers.design`.
    duration_periods : float or None
        Duration in damped periods at ζ = 0 (Vaughan, Yano & Singhose 2008); None
        when it depends on the inputs.
    takes_v_tol : bool
        Whether ``v_tol`` applies.
    zeta_max : float
        Largest damping ratio accepted [-] (inclusive; closed forms accept ζ < 1).
    v_tol_range : tuple of float or None
        Accepted ``v_tol`` [-] (inclusive), when it applies.
    n_impulses : int or None
        Impulses per mode (None: depends on the inputs).
    negative : bool
        Has negative impulses (unity-magnitude shapers).
    exact : str
        How the damped case is obtained: ``"closed form"``, ``"numerical"``, ...
    """

    name: str
    design: Callable[..., ImpulseSequence] | None
    duration_periods: float | None
    takes_v_tol: bool
    zeta_max: float
    v_tol_range: tuple[float, float] | None
    n_impulses: int | None
    negative: bool
    exact: str


# ζ must stay below 1 for a damped period to exist; the numerical shapers are
# verified (tests) on 0 <= ζ <= 0.3, the range the literature's fits cover.
_ZETA_MAX_CLOSED = 0.99
_ZETA_MAX_NUMERIC = 0.3
# Above ζ ≈ 0.27 the 3-hump EI's highest zero escapes to several times the mode
# frequency and the solution branch from ζ = 0 is no longer continuous.
_ZETA_MAX_3HUMP = 0.25
_V_TOL_RANGE = (0.001, 0.2)


def _damped_period_s(freq_hz: float, zeta: float) -> float:
    return 1.0 / (freq_hz * math.sqrt(1.0 - zeta * zeta))


def _k(zeta: float, fraction: float = 1.0) -> float:
    """Decay of a mode over ``fraction`` of half a damped period."""
    return math.exp(-fraction * zeta * math.pi / math.sqrt(1.0 - zeta * zeta))


def check_mode_inputs(
    method: str, freq_hz: float, zeta: float, v_tol: float | None = None
) -> float | None:
    """Check a mode against its method's row of :data:`METHODS`.

    Parameters
    ----------
    method : str
        Method name (a key of :data:`METHODS`).
    freq_hz : float
        Undamped natural frequency [Hz], finite and > 0.
    zeta : float
        Damping ratio [-], in [0, zeta_max].
    v_tol : float or None
        Tolerable vibration [-]; only for methods that take it (None: the default).

    Returns
    -------
    float or None
        The ``v_tol`` to use (the default when None was given), or None.

    Raises
    ------
    ValidationError
        Naming the field, the value and the bound.
    """
    info = METHODS.get(method)
    if info is None:
        raise ValidationError(
            f"method {method!r} is not one of {', '.join(METHODS)}", field="method"
        )
    freq_hz = float(freq_hz)
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise ValidationError(f"freq_hz = {freq_hz!r} must be > 0 Hz", field="freq_hz")
    zeta = float(zeta)
    if not (math.isfinite(zeta) and 0.0 <= zeta <= info.zeta_max):
        raise ValidationError(
            f"zeta = {zeta!r} is out of range for {method}: must be in [0, {info.zeta_max}]",
            field="zeta",
        )
    if not info.takes_v_tol:
        if v_tol is not None:
            raise ValidationError(
                f"v_tol does not apply to method {method!r} (only to "
                f"{', '.join(n for n, m in METHODS.items() if m.takes_v_tol)})",
                field="v_tol",
            )
        return None
    v_tol = DEFAULT_V_TOL if v_tol is None else float(v_tol)
    lo, hi = info.v_tol_range  # type: ignore[misc]
    if not (math.isfinite(v_tol) and lo <= v_tol <= hi):
        raise ValidationError(
            f"v_tol = {v_tol!r} is out of range for {method}: must be in [{lo}, {hi}]",
            field="v_tol",
        )
    return v_tol


# --------------------------------------------------------------------------- closed forms


def zv(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Zero-vibration shaper: 2 impulses over half a damped period (Singer & Seering 1990).

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-].
    v_tol : None
        Refused (the method takes none); here so that every method is called alike.

    Returns
    -------
    ImpulseSequence
        ``A = [1, K] / (1 + K)`` at ``t = [0, T_d/2]``, ``K = exp(-ζπ/sqrt(1-ζ²))``.
    """
    check_mode_inputs("zv", freq_hz, zeta, v_tol)
    k, td = _k(zeta), _damped_period_s(freq_hz, zeta)
    return ImpulseSequence([0.0, td / 2], [1 / (1 + k), k / (1 + k)])


def zvd(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Zero-vibration-derivative shaper: 3 impulses over one damped period.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-].
    v_tol : None
        Refused (the method takes none); here so that every method is called alike.

    Returns
    -------
    ImpulseSequence
        ``A = [1, 2K, K²] / (1 + K)²`` at ``t = [0, T_d/2, T_d]`` (the seed's appendix).
    """
    check_mode_inputs("zvd", freq_hz, zeta, v_tol)
    k, td = _k(zeta), _damped_period_s(freq_hz, zeta)
    d = (1 + k) ** 2
    return ImpulseSequence([0.0, td / 2, td], [1 / d, 2 * k / d, k * k / d])


def zvdd(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """ZVDD shaper: 4 impulses over 1.5 damped periods (V and its first two derivatives 0).

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-].
    v_tol : None
        Refused (the method takes none); here so that every method is called alike.

    Returns
    -------
    ImpulseSequence
        ``A = [1, 3K, 3K², K³] / (1 + K)³`` at multiples of ``T_d/2``.
    """
    check_mode_inputs("zvdd", freq_hz, zeta, v_tol)
    k, td = _k(zeta), _damped_period_s(freq_hz, zeta)
    d = (1 + k) ** 3
    return ImpulseSequence([0.0, td / 2, td, 1.5 * td], [1 / d, 3 * k / d, 3 * k * k / d, k**3 / d])


def mzv(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Modified ZV (MZV): 3 impulses 3/8 of a damped period apart, over 0.75 periods.

    Zero vibration at the mode, more insensitive than ZV, shorter than ZVD
    (Singhose; impulses 135° apart). Exact for damped modes: with
    ``K = exp(-0.75 ζπ/sqrt(1-ζ²))`` the damped vectors close for
    ``A ∝ [1, sqrt(2) K, K²]``.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-].
    v_tol : None
        Refused (the method takes none); here so that every method is called alike.

    Returns
    -------
    ImpulseSequence
        Three impulses at ``t = [0, 3/8, 3/4] T_d``.
    """
    check_mode_inputs("mzv", freq_hz, zeta, v_tol)
    k, td = _k(zeta, 0.75), _damped_period_s(freq_hz, zeta)
    a = [1.0, math.sqrt(2.0) * k, k * k]
    s = sum(a)
    return ImpulseSequence([0.0, 0.375 * td, 0.75 * td], [x / s for x in a])


def custom(times_s, amplitudes) -> ImpulseSequence:
    """A shaper from given impulses, checked like any shaper a target would run.

    Parameters
    ----------
    times_s : array_like of float
        Impulse times [s], >= 0, the first at 0.
    amplitudes : array_like of float
        Amplitudes [-], summing to 1 within :data:`CUSTOM_SUM_TOL`.

    Returns
    -------
    ImpulseSequence
        The impulses (sorted, coincident ones merged).

    Raises
    ------
    ValidationError
        Negative or non-finite values, a first impulse after 0, or a sum not 1.
    """
    seq = ImpulseSequence(times_s, amplitudes)
    if float(min(times_s)) != 0.0:
        raise ValidationError("impulses: the first impulse must be at time_s = 0", field="impulses")
    total = seq.amplitude_sum
    if abs(total - 1.0) > CUSTOM_SUM_TOL:
        raise ValidationError(
            f"impulses: amplitudes sum to {total!r}; must be 1 within {CUSTOM_SUM_TOL}",
            field="impulses",
        )
    return seq


# --------------------------------------------------------------------------- numerical


def _from_normalized(amps_times: tuple[tuple, tuple], freq_hz: float) -> ImpulseSequence:
    amps, times = amps_times
    w = 2.0 * math.pi * freq_hz
    return ImpulseSequence([t / w for t in times], amps)


def ei(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Extra-insensitive shaper: 3 positive impulses, V = v_tol at the mode, one hump.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-]; ζ > 0 solved numerically.
    v_tol : float, optional
        Tolerable vibration [-] (default :data:`DEFAULT_V_TOL`).

    Returns
    -------
    ImpulseSequence
        At ζ = 0: ``A = [(1+V)/4, (1-V)/2, (1+V)/4]`` at ``[0, T/2, T]`` (Singhose 1994).
    """
    v = check_mode_inputs("ei", freq_hz, zeta, v_tol)
    return _from_normalized(ei_normalized(1, v, float(zeta)), freq_hz)


def two_hump_ei(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Two-hump EI shaper: 4 positive impulses over 1.5 periods, V = 0 at the mode.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-]; ζ > 0 solved numerically.
    v_tol : float, optional
        Height of both humps [-] (default :data:`DEFAULT_V_TOL`).

    Returns
    -------
    ImpulseSequence
        At ζ = 0 the closed form of Singhose, Seering & Singer (1997).
    """
    v = check_mode_inputs("2hump-ei", freq_hz, zeta, v_tol)
    return _from_normalized(ei_normalized(2, v, float(zeta)), freq_hz)


def three_hump_ei(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Three-hump EI shaper: 5 positive impulses over 2 periods, V = v_tol at the mode.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-]; ζ > 0 solved numerically.
    v_tol : float, optional
        Height of the three humps [-] (default :data:`DEFAULT_V_TOL`).

    Returns
    -------
    ImpulseSequence
        At ζ = 0 the closed form of Singhose, Seering & Singer (1997).
    """
    v = check_mode_inputs("3hump-ei", freq_hz, zeta, v_tol)
    return _from_normalized(ei_normalized(3, v, float(zeta)), freq_hz)


def um_zv(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Unity-magnitude ZV: impulses 1, -1, 1 over a third of a period (Singhose 1994).

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-]; ζ > 0 solved numerically (exact, not a curve fit).
    v_tol : None
        Refused (the method takes none); here so that every method is called alike.

    Returns
    -------
    ImpulseSequence
        At ζ = 0: ``t = [0, T/6, T/3]``.
    """
    check_mode_inputs("um-zv", freq_hz, zeta, v_tol)
    return _from_normalized(um_normalized(1, float(zeta)), freq_hz)


def um_zvd(freq_hz: float, zeta: float = 0.0, v_tol: float | None = None) -> ImpulseSequence:
    """Unity-magnitude ZVD: impulses 1, -1, 1, -1, 1, a double zero at the mode.

    Parameters
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    zeta : float
        Damping ratio [-]; solved numerically.
    v_tol : None
        Refused (the method takes none); here so that every method is called alike.

    Returns
    -------
    ImpulseSequence
        At ζ = 0 about ``t = [0, 0.0895, 0.3662, 0.6430, 0.7325] T`` (Singhose 1994).
    """
    check_mode_inputs("um-zvd", freq_hz, zeta, v_tol)
    return _from_normalized(um_normalized(2, float(zeta)), freq_hz)


def _row(name, design, periods, v_tol, zeta_max, n, negative, exact) -> MethodInfo:
    return MethodInfo(
        name=name,
        design=design,
        duration_periods=periods,
        takes_v_tol=v_tol,
        zeta_max=zeta_max,
        v_tol_range=_V_TOL_RANGE if v_tol else None,
        n_impulses=n,
        negative=negative,
        exact=exact,
    )


#: The method table: registry and limits in one place.
METHODS: dict[str, MethodInfo] = {
    m.name: m
    for m in (
        _row("zv", zv, 0.5, False, _ZETA_MAX_CLOSED, 2, False, "closed form"),
        _row("zvd", zvd, 1.0, False, _ZETA_MAX_CLOSED, 3, False, "closed form"),
        _row("zvdd", zvdd, 1.5, False, _ZETA_MAX_CLOSED, 4, False, "closed form"),
        _row("mzv", mzv, 0.75, False, _ZETA_MAX_CLOSED, 3, False, "closed form"),
        _row("ei", ei, 1.0, True, _ZETA_MAX_NUMERIC, 3, False, "numerical for ζ > 0"),
        _row("2hump-ei", two_hump_ei, 1.5, True, _ZETA_MAX_NUMERIC, 4, False, "numerical"),
        _row("3hump-ei", three_hump_ei, 2.0, True, _ZETA_MAX_3HUMP, 5, False, "numerical"),
        _row("um-zv", um_zv, 1 / 3, False, _ZETA_MAX_NUMERIC, 3, True, "numerical for ζ > 0"),
        _row("um-zvd", um_zvd, 0.7325, False, _ZETA_MAX_NUMERIC, 5, True, "numerical"),
        _row("si", None, None, True, _ZETA_MAX_NUMERIC, None, False, "optimisation"),
        _row("custom", None, None, False, _ZETA_MAX_CLOSED, None, False, "given"),
    )
}
