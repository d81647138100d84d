"""Modal analysis from eigenvalues: each oscillatory mode's frequencies and damping ratio.

Discrete poles are mapped to the s-plane by s = ln(z)/T, as MATLAB's ``d2c`` does
in the appendix (``eig(d2c(SYScl))``). For a complex pair s = σ ± jω_d:
ω_n = |s|, ζ = −σ/|s|, f_n = ω_n/2π, f_d = ω_d/2π. (The appendix's closed form
for ζ from σ and ω_d is not exact; ζ = −σ/|s| is.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.models.linear import StateSpaceModel

__all__ = ["ModalAnalysis", "Mode", "modes", "modes_from_poles", "s_plane_poles"]

_IMAG_TOL = 1e-9


@dataclass(frozen=True)
class Mode:
    """One oscillatory mode.

    Attributes
    ----------
    freq_hz : float
        Undamped natural frequency [Hz].
    damped_freq_hz : float
        Damped frequency [Hz] (what a period measurement gives).
    zeta : float
        Damping ratio (negative for a growing mode).
    """

    freq_hz: float
    damped_freq_hz: float
    zeta: float

    def as_dict(self) -> dict[str, float]:
        """``{"freq_hz", "damped_freq_hz", "zeta"}``."""
        return {
            "freq_hz": self.freq_hz,
            "damped_freq_hz": self.damped_freq_hz,
            "zeta": self.zeta,
        }


@dataclass(frozen=True)
class ModalAnalysis:
    """Modes of a linear model.

    Attributes
    ----------
    modes : tuple of Mode
        Oscillatory modes, ascending by ``freq_hz`` (one per conjugate pair).
    real_poles_s : tuple of float
        The non-oscillatory poles as s-plane rates [1/s], ascending (0 for an
        integrator, −inf for a z-pole at the origin). A negative real z-pole
        (sign flip every sample, no continuous equivalent) appears as ln|z|/T.
    poles : tuple of complex
        The poles as given (z-plane if discrete, s-plane if continuous).
    """

    modes: tuple[Mode, ...]
    real_poles_s: tuple[float, ...]
    poles: tuple[complex, ...]

    def as_dict(self) -> dict:
        """``{"modes": [{"freq_hz", "damped_freq_hz", "zeta"}, ...]}``."""
        return {"modes": [m.as_dict() for m in self.modes]}


def s_plane_poles(poles: np.ndarray, dt_s: float | None = None) -> np.ndarray:
    """Map z-plane poles to s = ln(z)/T [1/s] (identity when ``dt_s`` is None)."""
    p = np.asarray(poles, dtype=complex).ravel()
    if dt_s is None:
        return p
    out = np.empty_like(p)
    for i, z in enumerate(p):
        out[i] = complex(-math.inf, 0.0) if z == 0 else np.log(z) / dt_s
    return out


def modes_from_poles(poles: np.ndarray, dt_s: float | None = None) -> ModalAnalysis:
    """Oscillatory modes and real poles of a pole set.

    Parameters
    ----------
    poles : array_like of complex
        z-plane poles when ``dt_s`` is given, s-plane poles [1/s] otherwise.
    dt_s : float, optional
        Sample period [s] of a discrete model.

    Returns
    -------
    ModalAnalysis
    """
    p = np.asarray(poles, dtype=complex).ravel()
    found: list[Mode] = []
    real: list[float] = []
    for z in p:
        scale = max(1.0, abs(z)) if math.isfinite(abs(z)) else 1.0
        if abs(z.imag) <= _IMAG_TOL * scale:
            if dt_s is None:
                real.append(float(z.real))
            else:
                real.append(-math.inf if z.real == 0 else math.log(abs(z.real)) / dt_s)
            continue
        if z.imag < 0:
            continue  # the conjugate of a mode already counted
        s = complex(s_plane_poles(np.array([z]), dt_s)[0])
        wn = abs(s)
        found.append(Mode(wn / (2 * math.pi), abs(s.imag) / (2 * math.pi), -s.real / wn))
    found.sort(key=lambda m: m.freq_hz)
    real.sort()
    return ModalAnalysis(tuple(found), tuple(real), tuple(complex(x) for x in p))


def modes(model: StateSpaceModel) -> ModalAnalysis:
    """Modal analysis of a continuous or discrete model from the eigenvalues of A."""
    return modes_from_poles(model.poles(), model.dt_s)
