"""A start for the gray-box fit from the data alone: an equation-error regression.

The output-error fit (:mod:`pipelines.sysid.nonlinear`) has local minima when it starts
far from the stage (another stage's masses and gains trade off against each
other along the ramp). The rigid-body force balance of the moving parts is
linear in the unknowns once the base's speed v and acceleration a are estimated
from the encoder (Savitzky–Golay derivatives) and the command u is recomputed
from the recorded error through the run's controller and clamp:

    K_m u = (m_b + m_t) a + b_b v + F_c sgn v + c_q v|v|        (command below the clamp)

(the tip taken to move with the base: its oscillation averages out over a
ramp). Divided by K_m, with each run's known m_t, it is an ordinary linear
least-squares problem in (m_b/K_m, 1/K_m, b_b/K_m, F_c/K_m, c_q/K_m). The
samples at the clamp then give the back-EMF line, K_m u_max (1 − |v|/v_nl) =
the same right-hand side, linear in 1/v_nl. Samples where the base is nearly
stopped (friction undetermined) are left out. The result is only a start: the
output-error fit refines it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.signal import savgol_filter

__all__ = ["command_v", "rigid_start"]

_WINDOW_S = 0.041  # Savitzky–Golay window [s]: ~1/10 of the closed-loop rigid mode's period
_V_MIN_M_S = 0.03  # below this the base may be stuck: friction undetermined


def command_v(run) -> np.ndarray:
    """The command [V] the run's controller gave, recomputed from ``ref_m − base_m``.

    Direct form II transposed with the run's controller limit and anti-windup,
    then the amplifier clamp (the target's tick).
    """
    c = run.controller
    a = np.asarray(c.den, dtype=float)
    b = np.asarray(c.num, dtype=float)
    b = np.concatenate([np.zeros(a.size - b.size), b]) / a[0]
    a = a / a[0]
    n = a.size - 1
    e = np.asarray(run.ref_m, dtype=float) - np.asarray(run.base_m, dtype=float)
    z = [0.0] * n
    u = np.empty(e.size)
    lim, clamp = float(run.controller_limit_v), float(run.clamp_v)
    for k, ek in enumerate(e):
        y = b[0] * ek + (z[0] if n else 0.0)
        v = min(max(y, -lim), lim)
        fb = v if run.anti_windup else y
        for i in range(n - 1):
            z[i] = z[i + 1] + b[i + 1] * ek - a[i + 1] * fb
        if n:
            z[n - 1] = b[n] * ek - a[n] * fb
        u[k] = min(max(v, -clamp), clamp)
    return u


def rigid_start(runs: Sequence) -> dict[str, float]:
    """Start values of ``m_b, k_m, b_b, coulomb_n, viscous_quadratic_n_s2_m2,
    no_load_speed_m_s`` [SI] from the runs (empty where the regression fails)."""
    rows, rhs, sat_rows = [], [], []
    for run in runs:
        fs = float(run.rate_hz)
        win = max(7, round(_WINDOW_S * fs) | 1)
        y = np.asarray(run.base_m, dtype=float)
        if y.size < 3 * win:
            continue
        v = savgol_filter(y, win, 3, deriv=1, delta=1.0 / fs)
        acc = savgol_filter(y, win, 3, deriv=2, delta=1.0 / fs)
        u = savgol_filter(command_v(run), win, 3)
        moving = np.abs(v) > _V_MIN_M_S
        # u at the clamp (with the filter's smearing): the back-EMF line may bind there
        at_clamp = np.abs(u) > 0.97 * run.clamp_v
        sgn = np.sign(v)
        # u·K⁻¹: [m_b/K, 1/K (× m_t a), b_b/K, F_c/K, c_q/K]
        reg = np.column_stack([acc, run.m_t * acc, v, sgn, v * np.abs(v)])
        keep = moving & ~at_clamp
        rows.append(reg[keep])
        rhs.append(u[keep])
        sel = moving & at_clamp & (u * v > 0)
        sat_rows.append((reg[sel], u[sel], np.abs(v[sel])))
    if not rows or sum(r.shape[0] for r in rows) < 50:
        return {}
    A = np.vstack(rows)
    bvec = np.concatenate(rhs)
    scale = np.maximum(np.sqrt(np.mean(A**2, axis=0)), 1e-12)
    theta, *_ = np.linalg.lstsq(A / scale, bvec, rcond=None)
    theta = theta / scale
    inv_k = theta[1]
    if not (math.isfinite(inv_k) and inv_k > 0):
        return {}
    k_m = 1.0 / inv_k
    out = {
        "k_m": k_m,
        "m_b": theta[0] * k_m,
        "b_b": theta[2] * k_m,
        "coulomb_n": theta[3] * k_m,
        "viscous_quadratic_n_s2_m2": theta[4] * k_m,
    }
    # the back-EMF line: K u_max (1 − |v|/v_nl) = K·(reg θ)  →  |v|/v_nl = 1 − (reg θ)/u_max
    xs, ys = [], []
    for reg, u, av in sat_rows:
        if reg.shape[0]:
            need = reg @ theta  # the command the forces need [V]
            xs.append(av)
            ys.append(1.0 - np.abs(need) / np.abs(u))
    if xs:
        x = np.concatenate(xs)
        yv = np.concatenate(ys)
        if x.size > 20 and float(x @ x) > 0:
            inv_v = float(x @ yv / (x @ x))
            if inv_v > 0:
                out["no_load_speed_m_s"] = 1.0 / inv_v
    return {k: float(v) for k, v in out.items() if math.isfinite(v) and v > 0}
