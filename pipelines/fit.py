"""Damped-sinusoid least-squares fit: the second, noise-robust free-response estimator.

x(t) = e^{-στ} (a cos ω_d τ + b sin ω_d τ) + c, τ = t - t_0, fitted with
``scipy.optimize.least_squares`` (analytic Jacobian). Unlike the log decrement,
which uses one sample per half cycle, the fit uses every sample, so it wins under
heavy noise; it assumes one decay rate, so on the seed's two-regime decay it must
be run per regime (window ``t_start_s``/``t_end_s``, e.g. from
:func:`pipelines.decrement.log_decrement`), where the decrement finds the
boundary.

Uncertainty: covariance s²(JᵀJ)⁻¹ at the optimum, s² the residual variance; when
the data were low-passed, neighbouring residuals are correlated, so the
covariance is inflated by ``fs / (2 f_c)`` (samples per independent sample).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import optimize

from common.errors import ValidationError
from pipelines.decrement import DecrementResult, dominant_freq_hz
from pipelines.filters import sample_rate_from_time

__all__ = ["FitResult", "fit_damped_sinusoid", "fit_regimes"]


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_damped_sinusoid` (1-σ uncertainties in ``*_std``)."""

    damped_freq_hz: float
    damped_freq_hz_std: float
    zeta: float
    zeta_std: float
    freq_hz: float
    amplitude: float
    offset: float
    decay_rate_1_s: float
    nrmse: float
    t_start_s: float
    t_end_s: float
    n_samples: int

    def to_dict(self) -> dict:
        """JSON form."""
        return {k: (None if not math.isfinite(v) else v) for k, v in asdict(self).items()}


def _model(p: np.ndarray, tau: np.ndarray) -> np.ndarray:
    sigma, omega, a, b, c = p
    env = np.exp(-sigma * tau)
    return env * (a * np.cos(omega * tau) + b * np.sin(omega * tau)) + c


def _jac(p: np.ndarray, tau: np.ndarray) -> np.ndarray:
    sigma, omega, a, b, _ = p
    env = np.exp(-sigma * tau)
    cw, sw = np.cos(omega * tau), np.sin(omega * tau)
    osc = a * cw + b * sw
    return np.column_stack(
        [
            -tau * env * osc,
            env * tau * (-a * sw + b * cw),
            env * cw,
            env * sw,
            np.ones_like(tau),
        ]
    )


def fit_damped_sinusoid(
    t_s: np.ndarray,
    x: np.ndarray,
    *,
    damped_freq_hz: float | None = None,
    zeta: float | None = None,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    filtered_cutoff_hz: float | None = None,
) -> FitResult:
    """Least-squares fit of one exponentially decaying sinusoid plus an offset.

    Parameters
    ----------
    t_s : array_like
        Sample times [s], uniformly spaced.
    x : array_like
        Free response (any unit).
    damped_freq_hz, zeta : float, optional
        Initial guesses (e.g. from the log decrement); default: spectral peak, 0.05.
    t_start_s, t_end_s : float, optional
        Fit window [s]; default: from the largest excursion to the end.
    filtered_cutoff_hz : float, optional
        Cut-off [Hz] of a low-pass already applied to ``x``; widens the
        uncertainty for the correlation it puts between residuals.

    Returns
    -------
    FitResult
        f_d [Hz], ζ, their 1-σ uncertainties, and the fit quality (NRMSE of the
        residual over the data's range).

    Raises
    ------
    ValidationError
        Window holds fewer than 1.5 periods' worth of samples, or the fit fails.
    """
    t = np.asarray(t_s, dtype=float)
    xs = np.asarray(x, dtype=float)
    fs = sample_rate_from_time(t)
    if t_start_s is None:
        tail = xs[int(0.8 * xs.size) :]
        t_start_s = float(t[int(np.argmax(np.abs(xs - np.median(tail))))])
    t_end_s = float(t[-1]) if t_end_s is None else t_end_s
    sel = (t >= t_start_s) & (t <= t_end_s)
    tau, y = t[sel] - t_start_s, xs[sel]
    f0 = dominant_freq_hz(y, fs) if damped_freq_hz is None else damped_freq_hz
    if tau.size < 10 or tau[-1] * f0 < 1.5:
        raise ValidationError(
            f"fit window [{t_start_s}, {t_end_s}] s holds fewer than 1.5 periods of {f0:.3g} Hz",
            field="t_start_s",
        )
    z0 = 0.05 if zeta is None else max(zeta, 1e-4)
    omega0 = 2 * math.pi * f0
    sigma0 = z0 * omega0 / math.sqrt(1 - z0**2)
    c0 = float(np.median(y[int(0.5 * y.size) :]))
    a0 = float(y[0] - c0)
    p0 = np.array([sigma0, omega0, a0, 0.0, c0])
    try:
        sol = optimize.least_squares(
            lambda p: _model(p, tau) - y,
            p0,
            jac=lambda p: _jac(p, tau),
            x_scale="jac",
            method="lm",
        )
    except (ValueError, np.linalg.LinAlgError) as err:
        raise ValidationError(f"damped-sinusoid fit failed: {err}", field="x") from err
    sigma, omega, a, b, c = sol.x
    omega = abs(omega)
    dof = max(tau.size - sol.x.size, 1)
    s2 = 2 * sol.cost / dof
    if filtered_cutoff_hz:
        s2 *= max(1.0, fs / (2 * filtered_cutoff_hz))
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
    except np.linalg.LinAlgError:
        cov = np.full((5, 5), np.nan)
    wn2 = sigma**2 + omega**2
    zeta_fit = sigma / math.sqrt(wn2)
    # delta method: ζ = σ / √(σ² + ω²)
    g = np.array([omega**2 / wn2**1.5, -sigma * omega / wn2**1.5])
    zeta_std = float(math.sqrt(max(g @ cov[:2, :2] @ g, 0.0)))
    freq_std = float(math.sqrt(max(cov[1, 1], 0.0)) / (2 * math.pi))
    span = float(np.ptp(y)) or 1.0
    return FitResult(
        damped_freq_hz=omega / (2 * math.pi),
        damped_freq_hz_std=freq_std,
        zeta=float(zeta_fit),
        zeta_std=zeta_std,
        freq_hz=math.sqrt(wn2) / (2 * math.pi),
        amplitude=float(math.hypot(a, b)),
        offset=float(c),
        decay_rate_1_s=float(sigma),
        nrmse=float(math.sqrt(2 * sol.cost / tau.size) / span),
        t_start_s=float(t_start_s),
        t_end_s=float(t_end_s),
        n_samples=int(tau.size),
    )


def fit_regimes(
    t_s: np.ndarray,
    x: np.ndarray,
    decrement: DecrementResult,
    *,
    filtered_cutoff_hz: float | None = None,
) -> list[FitResult | None]:
    """One damped-sinusoid fit per decay regime the log decrement found.

    Each window runs from the regime's first peak to half a period past its last
    one (the last regime: to the end of the record); the decrement's f_d and ζ
    are the initial guesses. A regime too short to fit gets None.

    Parameters
    ----------
    t_s, x : array_like
        The same free response [s], [any unit] given to the decrement.
    decrement : DecrementResult
        Regimes and initial guesses.
    filtered_cutoff_hz : float, optional
        See :func:`fit_damped_sinusoid`.

    Returns
    -------
    list of FitResult or None
        In the order of ``decrement.regimes``.
    """
    fits: list[FitResult | None] = []
    last = len(decrement.regimes) - 1
    for i, regime in enumerate(decrement.regimes):
        t_end = None if i == last else regime.t_end_s + 0.5 / regime.damped_freq_hz
        try:
            fits.append(
                fit_damped_sinusoid(
                    t_s,
                    x,
                    damped_freq_hz=regime.damped_freq_hz,
                    zeta=regime.zeta if math.isfinite(regime.zeta) else None,
                    t_start_s=regime.t_start_s,
                    t_end_s=t_end,
                    filtered_cutoff_hz=filtered_cutoff_hz,
                )
            )
        except ValidationError:
            fits.append(None)
    return fits
