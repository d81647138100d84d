"""Numerical shapers for damped modes where no exact closed form is published.

Multi-hump extra-insensitive (EI, 2-hump EI, 3-hump EI) and unity-magnitude
negative shapers (UM-ZV, UM-ZVD) have closed forms for ζ = 0 only (Singhose,
Seering & Singer 1994, 1997; Vaughan, Yano & Singhose 2008); for ζ > 0 the
literature gives curve fits. Here the defining constraint equations are solved
exactly with :func:`scipy.optimize.root`, starting from the undamped closed form
stretched for damping, and following ζ in steps when a direct jump fails.

Everything is in normalised units: undamped natural frequency 1 rad/s, so times
are in radians of ω_n t; the caller divides by ω_n [rad/s].

Constraints (V is the residual vibration at normalised frequency r):

* n-hump EI (n + 2 impulses, positive): at each hump V = V_tol and dV/dr = 0;
  at each of the n + 1 zeros V = 0 (both parts of the complex sum). The design
  frequency r = 1 is the middle hump (n odd) or the middle zero (n even).
* UM-ZV: amplitudes 1, -1, 1 and V(1) = 0; UM-ZVD: 1, -1, 1, -1, 1 and V(1) = 0
  with zero derivative (a double zero).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.optimize import root

from common.errors import ValidationError

__all__ = ["ei_normalized", "um_normalized"]

_RESIDUAL_TOL = 1e-11
_MAX_HALVINGS = 10
_MAX_STEP = 0.05  # largest ζ step of the continuation


def _sum_and_derivative(
    amps: np.ndarray, times: np.ndarray, r: float, zeta: float
) -> tuple[complex, complex]:
    """S(r) = Σ A_i exp(r p (t_N - t_i)) with p = -ζ + i sqrt(1-ζ²), and dS/dr.

    |S(r)| is V(r): V = |Σ A_i exp(-r (ζ + i sqrt(1-ζ²)) (t_N - t_i))| and S is its
    conjugate (same modulus, same zeros); with lags t_N - t_i >= 0 nothing overflows.
    """
    p = complex(-zeta, math.sqrt(1.0 - zeta * zeta))
    lag = times[-1] - times
    e = amps * np.exp(r * p * lag)
    return complex(e.sum()), complex((e * p * lag).sum())


# --------------------------------------------------------------------------- multi-hump EI


def _ei_closed_form(n_humps: int, v_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Undamped EI family (Singhose, Seering & Singer 1997; Vaughan et al. 2008)."""
    v = v_tol
    if n_humps == 1:
        a = [(1 + v) / 4, (1 - v) / 2, (1 + v) / 4]
    elif n_humps == 2:
        x = (v * v * (math.sqrt(1 - v * v) + 1)) ** (1 / 3)
        a1 = (3 * x * x + 2 * x + 3 * v * v) / (16 * x)
        a = [a1, 0.5 - a1, 0.5 - a1, a1]
    elif n_humps == 3:
        a1 = (1 + 3 * v + 2 * math.sqrt(2 * v * (v + 1))) / 16
        a2 = (1 - v) / 4
        a = [a1, a2, 1 - 2 * (a1 + a2), a2, a1]
    else:  # pragma: no cover - callers pass 1..3
        raise ValueError(n_humps)
    amps = np.array(a)
    return amps, math.pi * np.arange(amps.size, dtype=float)


def _extrema(amps: np.ndarray, times: np.ndarray) -> tuple[list[float], list[float]]:
    """Zeros and humps of an undamped shaper's V(r) near r = 1, refined on a fine grid."""
    r = np.linspace(0.2, 1.8, 16001)
    v = np.abs(np.exp(1j * np.outer(r, times)) @ amps)
    inner = np.arange(1, r.size - 1)
    mins = inner[(v[inner] <= v[inner - 1]) & (v[inner] < v[inner + 1])]
    maxs = inner[(v[inner] >= v[inner - 1]) & (v[inner] > v[inner + 1])]
    zeros = [float(r[i]) for i in mins if v[i] < 1e-2]
    humps = [float(r[i]) for i in maxs if zeros and zeros[0] < r[i] < zeros[-1]]
    return zeros, humps


class _EiProblem:
    """Unknowns and equations of the n-hump EI constraints at one ζ."""

    def __init__(self, n_humps: int, v_tol: float) -> None:
        self.n_humps = n_humps
        self.n_imp = n_humps + 2
        self.v_tol = v_tol
        # Which extremum sits at the design frequency r = 1 (fixed, not unknown).
        self.fixed_hump = n_humps // 2 if n_humps % 2 == 1 else None
        self.fixed_zero = n_humps // 2 if n_humps % 2 == 0 else None

    def pack(self, amps, times, humps, zeros) -> np.ndarray:
        free_h = [h for i, h in enumerate(humps) if i != self.fixed_hump]
        free_z = [z for i, z in enumerate(zeros) if i != self.fixed_zero]
        return np.concatenate([amps[:-1], times[1:], free_h, free_z])

    def unpack(self, x: np.ndarray):
        n = self.n_imp
        amps = np.append(x[: n - 1], 1.0 - x[: n - 1].sum())
        times = np.concatenate(([0.0], x[n - 1 : 2 * n - 2]))
        rest = list(x[2 * n - 2 :])
        n_free_h = self.n_humps - (self.fixed_hump is not None)
        free_h, free_z = rest[:n_free_h], rest[n_free_h:]
        humps = list(free_h)
        if self.fixed_hump is not None:
            humps.insert(self.fixed_hump, 1.0)
        zeros = list(free_z)
        if self.fixed_zero is not None:
            zeros.insert(self.fixed_zero, 1.0)
        return amps, times, humps, zeros

    def equations(self, x: np.ndarray, zeta: float) -> np.ndarray:
        amps, times, humps, zeros = self.unpack(x)
        out = []
        for r in humps:
            s, ds = _sum_and_derivative(amps, times, r, zeta)
            out.append(abs(s) ** 2 - self.v_tol**2)
            out.append(2.0 * (s.conjugate() * ds).real)
        for r in zeros:
            s, _ = _sum_and_derivative(amps, times, r, zeta)
            out.extend((s.real, s.imag))
        return np.array(out)

    def valid(self, x: np.ndarray) -> bool:
        amps, times, humps, zeros = self.unpack(x)
        ext = sorted([*humps, *zeros])
        interleaved = all(zeros[i] < humps[i] < zeros[i + 1] for i in range(self.n_humps)) and len(
            set(ext)
        ) == len(ext)
        return bool(np.all(amps > 0) and np.all(np.diff(times) > 0) and interleaved and ext[0] > 0)


def _continue(solve_at, x0: np.ndarray, zeta: float) -> np.ndarray:
    """Follow the solution from ζ = 0 (x0) to ``zeta``, halving steps that fail."""
    x, z_done, step = x0, 0.0, min(zeta, _MAX_STEP)
    halvings = 0
    while z_done < zeta:
        z_next = min(zeta, z_done + step)
        with np.errstate(all="ignore"):
            try:
                x_next = solve_at(x, z_done, z_next)
            except (OverflowError, FloatingPointError, ZeroDivisionError):
                x_next = None  # the solver wandered off; retry with a smaller step
        if x_next is None:
            halvings += 1
            if halvings > _MAX_HALVINGS:
                raise ValidationError(
                    f"zeta = {zeta!r}: the shaper's constraint equations have no solution "
                    f"this far from zeta = 0 (solved up to {z_done:.3g}); lower zeta or v_tol",
                    field="zeta",
                )
            step /= 2
            continue
        x, z_done = x_next, z_next
    return x


@lru_cache(maxsize=512)
def ei_normalized(n_humps: int, v_tol: float, zeta: float) -> tuple[tuple, tuple]:
    """n-hump EI shaper for ω_n = 1 rad/s: ``(amplitudes, times)`` (times in rad).

    Parameters
    ----------
    n_humps : int
        1 (EI), 2 (2-hump EI) or 3 (3-hump EI).
    v_tol : float
        Hump height, the tolerable vibration [-].
    zeta : float
        Damping ratio [-].
    """
    amps0, times0 = _ei_closed_form(n_humps, v_tol)
    if zeta == 0.0:
        return tuple(amps0), tuple(times0)
    problem = _EiProblem(n_humps, v_tol)
    zeros0, humps0 = _extrema(amps0, times0)
    x0 = problem.pack(amps0, times0, humps0, zeros0)

    def solve_at(x_prev: np.ndarray, z_prev: float, z: float) -> np.ndarray | None:
        amps, times, humps, zeros = problem.unpack(x_prev)
        # Re-stretch the previous solution from z_prev to z as the starting point.
        scale = math.sqrt(1.0 - z_prev * z_prev) / math.sqrt(1.0 - z * z)
        a_guess = amps * np.exp(-(z - z_prev) * times * scale)
        guess = problem.pack(a_guess / a_guess.sum(), times * scale, humps, zeros)
        sol = root(problem.equations, guess, args=(z,), method="hybr", tol=1e-14)
        if not problem.valid(sol.x):
            return None
        if np.max(np.abs(problem.equations(sol.x, z))) > _RESIDUAL_TOL:
            return None
        return sol.x

    x = _continue(solve_at, x0, zeta)
    amps, times, _, _ = problem.unpack(x)
    return tuple(amps), tuple(times)


# --------------------------------------------------------------------------- unity magnitude

# Undamped UM times in natural periods: UM-ZV is exact (T/6, T/3); UM-ZVD is the
# ζ = 0 value of Singhose's fit (0.08945, 0.36613, 0.64277, 0.73228), refined below.
_UM_START = {
    1: (1 / 6, 1 / 3),
    2: (0.08945, 0.36613, 0.64277, 0.73228),
}


def _um_equations(x: np.ndarray, zeta: float, order: int) -> np.ndarray:
    times = np.concatenate(([0.0], x))
    amps = np.array([(-1.0) ** i for i in range(times.size)])
    s, ds = _sum_and_derivative(amps, times, 1.0, zeta)
    out = [s.real, s.imag]
    if order == 2:
        out.extend((ds.real, ds.imag))
    return np.array(out)


@lru_cache(maxsize=512)
def um_normalized(order: int, zeta: float) -> tuple[tuple, tuple]:
    """Unity-magnitude negative shaper for ω_n = 1 rad/s: ``(amplitudes, times)``.

    Parameters
    ----------
    order : int
        1 (UM-ZV, amplitudes 1, -1, 1) or 2 (UM-ZVD, 1, -1, 1, -1, 1).
    zeta : float
        Damping ratio [-].
    """
    x0 = 2 * math.pi * np.array(_UM_START[order])

    def solve_at(x_prev: np.ndarray, z_prev: float, z: float) -> np.ndarray | None:
        scale = math.sqrt(1.0 - z_prev * z_prev) / math.sqrt(1.0 - z * z)
        sol = root(_um_equations, x_prev * scale, args=(z, order), method="hybr", tol=1e-14)
        t = np.concatenate(([0.0], sol.x))
        if not np.all(np.diff(t) > 0):
            return None
        if np.max(np.abs(_um_equations(sol.x, z, order))) > _RESIDUAL_TOL:
            return None
        return sol.x

    # ζ = 0 too goes through one solve, which refines the 5-digit UM-ZVD start.
    x = solve_at(x0, 0.0, 0.0)
    if x is None:  # pragma: no cover - the undamped start converges
        raise ValidationError("no UM shaper solution at zeta = 0", field="zeta")
    if zeta > 0:
        x = _continue(solve_at, x, zeta)
    times = np.concatenate(([0.0], x))
    amps = np.array([(-1.0) ** i for i in range(times.size)])
    return tuple(amps), tuple(times)
