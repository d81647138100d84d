"""Closed-loop simulation of the gray-box stage model, compiled with numba.

The model is the structure of the simulated stage (target/sim_kernel.py) as a
controls engineer would write it for identification: eq. (3) of the seed, the
tip as a mass on a spring over the base, with the base driven by

    F = F_m − b_b v − F_c·sgn(v) − c_q·v|v|,      v = base speed [m/s]
    F_m = K_m·u, its driving part capped at K_m·u_max·(1 − |v|/v_nl)  (back-EMF line)
    u = sat(C(z)(r − y_b), u_ctrl) then sat(·, u_max)                  (the run's clamp)

with the base held by Coulomb friction while it is stopped and the other forces
on it stay below F_c. The linear part is discretised exactly (zero-order hold
over one loop period, the input F held); the nonlinear forces are held over the
period from the state at its start, which is what the simulator does with its
default ``substeps: 1``. The controller is a direct-form-II-transposed filter
with the run's anti-windup and output limit, as ``common.controllers.ControllerStepper``.

With ``F_c = c_q = 0`` and no back-EMF line (``inv_v_nl = 0``) this is the
linear closed loop of eq. (3) with the clamp, exactly: the linear ``flexible``
fit uses it whenever the run's clamp is known.

:func:`simulate_cl` is compiled once (``cache=True``) and costs ~10 ns a tick.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["controller_steady_state", "discretise", "simulate_cl"]


def _njit(func):
    """``numba.njit(cache=True)``; compiled in-process where no cache dir is writable."""
    try:
        return numba.njit(cache=True)(func)
    except RuntimeError:  # pragma: no cover - unwritable __pycache__
        return numba.njit(func)


def discretise(
    m_b: float, m_t: float, b_b: float, b_t: float, k_t: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH of the linear part, states [y_b, v_b, y_t, v_t], input F [N] on the base.

    Returns
    -------
    phi : ndarray, shape (4, 4)
    gamma : ndarray, shape (4,)
    """
    M = np.zeros((5, 5))
    M[0, 1] = 1.0
    M[1, 0] = -k_t / m_b
    M[1, 1] = -(b_b + b_t) / m_b
    M[1, 2] = k_t / m_b
    M[1, 3] = b_t / m_b
    M[2, 3] = 1.0
    M[3, 0] = k_t / m_t
    M[3, 1] = b_t / m_t
    M[3, 2] = -k_t / m_t
    M[3, 3] = -b_t / m_t
    M[1, 4] = 1.0 / m_b
    E = _expm(M * dt_s)
    return np.ascontiguousarray(E[:4, :4]), np.ascontiguousarray(E[:4, 4])


@_njit
def _expm(a):  # pragma: no cover - compiled; tests compare it with scipy.linalg.expm
    """Matrix exponential by scaling and squaring of a Taylor series (small matrices).

    Scaled to a 1-norm ≤ 1/2, 18 terms leave a truncation below 0.5¹⁹/19! ≈ 1e-23
    relative: exact to rounding. scipy.linalg.expm costs ~1 ms of overhead on a
    5×5 matrix, which an identification calling it thousands of times cannot afford.
    """
    n = a.shape[0]
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(a[i, j])
        norm = max(norm, col)
    sq = 0
    while norm > 0.5:
        norm *= 0.5
        sq += 1
    x = a / (2.0**sq)
    term = np.eye(n)
    out = np.eye(n)
    for k in range(1, 19):
        term = term @ x / k
        out += term
    for _ in range(sq):
        out = out @ out
    return out


def controller_steady_state(num: np.ndarray, den: np.ndarray, err0_m: float) -> np.ndarray:
    """DF2T state of a controller that has seen the error ``err0_m`` [m] for ever.

    The target does not reset the controller at a move's start, so a run starts
    with the hold's error history. A controller with a pole at z = 1 (an
    integrator) has no such state: zeros.
    """
    b = np.asarray(num, dtype=float)
    a = np.asarray(den, dtype=float)
    n = a.size - 1
    z = np.zeros(max(n, 1))
    if n == 0 or abs(np.sum(a)) < 1e-12:
        return z
    u0 = np.sum(b) / np.sum(a) * err0_m
    for i in range(n - 1, -1, -1):
        nxt = z[i + 1] if i + 1 < n else 0.0
        z[i] = nxt + b[i + 1] * err0_m - a[i + 1] * u0
    return z


@_njit
def simulate_cl(  # pragma: no cover - compiled (the tests run it against references)
    phi, gam, ref, x0, num, den, z0, u_ctrl, anti_windup, u_max, k_m, k_t, b_t, f_c, c_q,
    inv_v_nl, f_s, v_s, y_out,
):  # fmt: skip
    """Simulate the closed loop; writes the base position [m] per tick into ``y_out``.

    Parameters
    ----------
    phi, gam : ndarray
        :func:`discretise`'s matrices.
    ref : ndarray
        Reference [m] per tick (what the controller followed).
    x0 : ndarray, shape (4,)
        Initial [y_b, v_b, y_t, v_t] [m, m/s].
    num, den : ndarray
        Controller, ``den[0] = 1``, ``len(num) == len(den)`` (padded).
    z0 : ndarray
        Controller's initial DF2T state (length ``len(den) - 1``, or 1 when 0).
    u_ctrl : float
        Controller's output limit [V] (with anti-windup when ``anti_windup`` > 0).
    u_max : float
        Amplifier clamp [V] (the run's safety limit).
    k_m, k_t, b_t, f_c, c_q, inv_v_nl : float
        Motor gain [N/V], spring [N/m] and its damping [N·s/m], Coulomb [N],
        quadratic viscous [N·s²/m²], 1/no-load speed [s/m] (0: no back-EMF line).
    f_s, v_s : float
        Break-away force [N] (≥ ``f_c``: the base stays stuck below it) and the
        Stribeck speed [m/s] over which sliding friction falls from ``f_s`` to
        ``f_c`` (0: at once).
    y_out : ndarray
        Output, same length as ``ref``.

    Returns
    -------
    float
        The largest |u| applied [V].
    """
    n = ref.size
    nc = den.size - 1
    z = z0.copy()
    yb = x0[0]
    vb = x0[1]
    yt = x0[2]
    vt = x0[3]
    f_full = k_m * u_max
    if f_s < f_c:
        f_s = f_c
    stuck = f_s > 0.0 and vb == 0.0
    at = yb
    peak = 0.0
    for k in range(n):
        y_out[k] = yb
        e = ref[k] - yb
        yv = num[0] * e + (z[0] if nc > 0 else 0.0)
        u = yv
        if u > u_ctrl:
            u = u_ctrl
        elif u < -u_ctrl:
            u = -u_ctrl
        if nc > 0:
            fb = u if anti_windup > 0.0 else yv
            for i in range(nc - 1):
                z[i] = z[i + 1] + num[i + 1] * e - den[i + 1] * fb
            z[nc - 1] = num[nc] * e - den[nc] * fb
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        au = u if u > 0.0 else -u
        if au > peak:
            peak = au
        f_cmd = k_m * u
        if f_cmd * vb > 0.0 and inv_v_nl > 0.0:
            cap = f_full * (1.0 - (vb if vb > 0.0 else -vb) * inv_v_nl)
            cap = cap if cap > 0.0 else 0.0
            f_m = cap if f_cmd > cap else (-cap if f_cmd < -cap else f_cmd)
        else:
            f_m = f_cmd
        if stuck:
            f_ext = f_m + k_t * (yt - yb) + b_t * (vt - vb)
            if -f_s <= f_ext <= f_s:
                f_fr = f_ext
            else:
                stuck = False
                f_fr = f_s if f_ext > 0.0 else -f_s
        elif vb != 0.0:
            mag = f_c
            if v_s > 0.0 and f_s > f_c:
                r = vb / v_s
                mag = f_c + (f_s - f_c) * math.exp(-r * r)
            f_fr = (mag if vb > 0.0 else -mag) + c_q * vb * (vb if vb > 0.0 else -vb)
        else:
            f_fr = 0.0
        f = f_m - f_fr
        n0 = phi[0, 0] * yb + phi[0, 1] * vb + phi[0, 2] * yt + phi[0, 3] * vt + gam[0] * f
        n1 = phi[1, 0] * yb + phi[1, 1] * vb + phi[1, 2] * yt + phi[1, 3] * vt + gam[1] * f
        n2 = phi[2, 0] * yb + phi[2, 1] * vb + phi[2, 2] * yt + phi[2, 3] * vt + gam[2] * f
        n3 = phi[3, 0] * yb + phi[3, 1] * vb + phi[3, 2] * yt + phi[3, 3] * vt + gam[3] * f
        v_old = vb
        yb, vb, yt, vt = n0, n1, n2, n3
        if stuck:
            yb = at
            vb = 0.0
        elif f_s > 0.0 and vb * v_old <= 0.0:
            f_ext = f_m + k_t * (yt - yb) + b_t * (vt - vb)
            if -f_s <= f_ext <= f_s:
                stuck = True
                at = yb
                vb = 0.0
        if not math.isfinite(yb):
            for j in range(k + 1, n):
                y_out[j] = yb
            break
    return peak
