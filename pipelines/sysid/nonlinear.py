"""Gray-box identification of the flexible stage: ``--model flexible-nl``.

The model (:mod:`pipelines.sysid.nonlinear_sim`) is eq. (3) of the seed plus the three
things that make a real stage's ramp response differ from it: Coulomb friction
``coulomb_n`` (holding the base while it is stopped), a speed-dependent viscous
term ``viscous_quadratic_n_s2_m2``·v|v|, and the amplifier's back-EMF line
``no_load_speed_m_s`` (no driving force left at that speed), with the run's
known clamp and the run's controller in the loop.

It is fitted jointly over several closed-loop runs (ramps at different tip
masses): the eight parameters ``m_b, b_b, b_t, k_t, k_m, coulomb_n,
viscous_quadratic_n_s2_m2, no_load_speed_m_s`` and, by default, the break-away
force ``stiction_n`` (the base stays stopped below it; with it the errors on the
default stage halve) are shared, each run's tip mass
is known (weighed), and each run's initial tip state (deflection [m] and
velocity [m/s] relative to the base) is estimated. The objective is the sum over
runs of the squared base-position errors, minimised by bounded trust-region
least squares.

Identifiability. Unlike the linear fit on one run, nothing here is only
determined up to a scale: the tip mass is known, and the clamp (in volts) fixes
K_m (at saturation the force is K_m·u_max, whatever the controller wants).
Several tip masses separate m_b from the tip. The speed-dependent forces are
told apart by their shape in speed (F_c constant, b_b linear, c_q quadratic)
and the back-EMF line acts only while the command is at the clamp, so the
ramps must saturate (the seed's does, for ~0.9 s) for ``no_load_speed_m_s`` to
be determined; when they do not, it ends at its upper bound (reported). b_t is
weakly determined by ramps (the tip's damping barely shows in the base): take
it from a free response's base-stopped decay (:func:`b_t_from_free_response`).

Search. The tip-mode frequency is the only parameter with a multi-modal cost
(a wrong k_t can lock onto another ripple): after a first fit from the start,
k_t is scanned over 0.3–30 Hz (base held, the mean tip mass) with the other
parameters held, and the fit is repeated from the best few scan points and from
any k_t measured otherwise (``k_t_hints``: :func:`pipelines.sysid.runs.identify_runs`
passes the free responses' base-held mode, m_t ω_n²). With b_t fixed from those
free responses to a light tip damping (ζ 0.004–0.04), the cost in k_t is sharply
rippled and the scan alone locked onto a wrong valley (tune's runs on the stage
family: k_t 0.03–226× the truth; the same runs with b_t fitted recover it); that
start is what finds the spring.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.models import FlexibleParams, closed_loop, modes, plant_discrete
from pipelines.sysid.bounds import bounds_hit, check_bounds, describe_hits
from pipelines.sysid.fit import SysIdResult
from pipelines.sysid.nonlinear_sim import controller_steady_state, discretise, simulate_cl

__all__ = [
    "NL_KEYS",
    "NL_LINEAR_KEYS",
    "NlRun",
    "appendix_bounds_nl",
    "b_t_from_free_response",
    "default_bounds_nl",
    "identify_flexible_nl",
    "simulate_nl",
]

#: The gray-box model's shared parameters (SI; names as the simulator's ``sim:``).
NL_KEYS = (
    "m_b",
    "b_b",
    "b_t",
    "k_t",
    "k_m",
    "coulomb_n",
    "viscous_quadratic_n_s2_m2",
    "no_load_speed_m_s",
)
#: Optional extra parameters (``extra=``): the break-away force and the Stribeck
#: speed over which sliding friction falls from it to Coulomb.
NL_EXTRA_KEYS = ("stiction_n", "stribeck_velocity_m_s")
#: The ones eq. (3) has too.
NL_LINEAR_KEYS = ("m_b", "b_b", "b_t", "k_t", "k_m")

_Z95 = 1.959963984540054
_TIP_D_BOUND_M = 0.2
_TIP_W_BOUND_M_S = 5.0


@dataclass(frozen=True)
class NlRun:
    """One closed-loop run for the gray-box fit.

    Attributes
    ----------
    run_id : str
    ref_m, base_m : ndarray
        Reference and measured base position [m], uniform at ``rate_hz``.
    rate_hz : float
        Loop rate [Hz].
    m_t : float
        The run's (known) tip mass [kg].
    controller : DiscreteTF
        The controller in the loop (at ``rate_hz``).
    controller_limit_v : float
        The controller's output limit [V] (its anti-windup acts there).
    anti_windup : bool
    clamp_v : float
        The amplifier clamp [V] (the deployed limits' ``output_limit_v``).
    """

    run_id: str
    ref_m: np.ndarray
    base_m: np.ndarray
    rate_hz: float
    m_t: float
    controller: DiscreteTF
    controller_limit_v: float = 10.0
    anti_windup: bool = True
    clamp_v: float = 10.0
    prior: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.ref_m.size)


def _mean_tip(runs: Sequence[NlRun]) -> float:
    return float(np.mean([r.m_t for r in runs]))


def _peak_speed_m_s(runs: Sequence[NlRun]) -> float:
    peak = 0.0
    for r in runs:
        v = np.diff(r.base_m) * r.rate_hz
        if v.size > 20:
            k = max(1, int(0.005 * r.rate_hz))  # 5 ms average: the encoder's quantum is noise
            v = np.convolve(v, np.ones(k) / k, mode="valid")
        peak = max(peak, float(np.max(np.abs(v))) if v.size else 0.0)
    return peak


def default_bounds_nl(runs: Sequence[NlRun]) -> dict[str, tuple[float, float]]:
    """Physical, wide, scale-aware bounds from the runs' tip masses and clamp.

    With m̄ the mean tip mass [kg] and u the clamp [V]: m_b ∈ [0.1, 200]·m̄;
    k_t from the tip's frequency with the base held, 0.3–30 Hz at m̄; b_b,
    b_t ∈ [0, 1000·m̄] N·s/m; k_m ∈ [0.01, 1000]·m̄ N/V; Coulomb up to the
    clamp's force at the largest k_m ... bounded instead by 100·m̄·g; c_q ∈
    [0, 1000·m̄]; the no-load speed from just above the fastest base speed
    measured to 1000 m/s (no back-EMF line in effect).
    """
    mt = _mean_tip(runs)
    w_lo, w_hi = 2 * math.pi * 0.3, 2 * math.pi * 30.0
    v_peak = _peak_speed_m_s(runs)
    return {
        "m_b": (0.1 * mt, 200.0 * mt),
        "b_b": (0.0, 1000.0 * mt),
        "b_t": (0.0, 1000.0 * mt),
        "k_t": (mt * w_lo**2, mt * w_hi**2),
        "k_m": (0.01 * mt, 1000.0 * mt),
        "coulomb_n": (0.0, 100.0 * mt * 9.81),
        "viscous_quadratic_n_s2_m2": (0.0, 1000.0 * mt),
        "no_load_speed_m_s": (max(1.02 * v_peak, 1e-3), math.inf),
        "stiction_n": (0.0, 100.0 * mt * 9.81),
        "stribeck_velocity_m_s": (1e-4, 0.2),
    }


def appendix_bounds_nl(runs: Sequence[NlRun]) -> dict[str, tuple[float, float]]:
    """The seed appendix's box for the linear parameters; the others as the defaults."""
    from pipelines.sysid.linear import APPENDIX_BOUNDS

    out = default_bounds_nl(runs)
    out.update({k: APPENDIX_BOUNDS[k] for k in NL_LINEAR_KEYS})
    return out


def b_t_from_free_response(damped_freq_hz: float, zeta: float, m_t: float) -> float:
    """Spring damping [N·s/m] of a free response's base-stopped decay.

    With the base stopped the tip is a single degree of freedom: m_t ẍ + b_t ẋ +
    k_t x = 0, so b_t = 2 ζ ω_n m_t with ω_n = 2π f_d / √(1 − ζ²).
    """
    if not (damped_freq_hz > 0 and 0 <= zeta < 1 and m_t > 0):
        raise ValidationError(
            f"free response f_d {damped_freq_hz} Hz, zeta {zeta}, m_t {m_t} kg: need f_d > 0, "
            "0 <= zeta < 1, m_t > 0",
            field="free",
        )
    w_n = 2 * math.pi * damped_freq_hz / math.sqrt(1.0 - zeta * zeta)
    return 2.0 * zeta * w_n * m_t


# --------------------------------------------------------------------------- simulation


@dataclass
class _Prepared:
    run: NlRun
    ref: np.ndarray
    y: np.ndarray
    num: np.ndarray
    den: np.ndarray
    z0: np.ndarray
    ss_tot: float
    out: np.ndarray


def _prepare(run: NlRun) -> _Prepared:
    o = float(run.ref_m[0])
    ref = np.ascontiguousarray(run.ref_m - o, dtype=float)
    y = np.ascontiguousarray(run.base_m - o, dtype=float)
    c = run.controller
    a = np.asarray(c.den, dtype=float)
    b = np.asarray(c.num, dtype=float)
    b = np.concatenate([np.zeros(a.size - b.size), b]) / a[0]
    a = a / a[0]
    z0 = controller_steady_state(b, a, float(ref[0] - y[0]))
    ss = float(np.sum((y - y.mean()) ** 2)) or 1.0
    return _Prepared(run, ref, y, b, a, z0, ss, np.empty_like(ref))


def _sim(pr: _Prepared, p: Mapping[str, float], d0: float, w0: float) -> np.ndarray:
    r = pr.run
    phi, gam = discretise(p["m_b"], r.m_t, p["b_b"], p["b_t"], p["k_t"], 1.0 / r.rate_hz)
    y0 = pr.y[0]
    x0 = np.array([y0, 0.0, y0 + d0, w0])
    v_nl = p.get("no_load_speed_m_s", math.inf)
    inv = 1.0 / v_nl if math.isfinite(v_nl) and v_nl > 0 else 0.0
    simulate_cl(
        phi, gam, pr.ref, x0, pr.num, pr.den, pr.z0, float(r.controller_limit_v),
        1.0 if r.anti_windup else 0.0, float(r.clamp_v), p["k_m"], p["k_t"], p["b_t"],
        p.get("coulomb_n", 0.0), p.get("viscous_quadratic_n_s2_m2", 0.0), inv,
        p.get("stiction_n", 0.0), p.get("stribeck_velocity_m_s", 0.0), pr.out,
    )  # fmt: skip
    return pr.out


def simulate_nl(
    run: NlRun, params: Mapping[str, float], tip_state: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """Base position [m] of the gray-box closed loop for ``run`` (its ref, clamp, controller).

    ``params`` holds :data:`NL_KEYS` (the nonlinear ones may be omitted: none);
    ``tip_state`` is the initial tip deflection [m] and velocity [m/s]. The
    output is relative to ``run.ref_m[0]`` plus that offset (as ``run.base_m``).
    """
    pr = _prepare(run)
    return _sim(pr, params, *tip_state).copy() + float(run.ref_m[0])


# --------------------------------------------------------------------------- the fit


def _start(runs: Sequence[NlRun], bounds, fix, x0) -> dict[str, float]:
    """Start: the user's x0, else the rigid-body regression of the data
    (:func:`pipelines.sysid.nonlinear_start.rigid_start`), else the runs' plant-file belief
    (``prior``), else generic values on the tip mass's scale."""
    from pipelines.sysid.nonlinear_start import rigid_start

    mt = _mean_tip(runs)
    lo, hi = bounds["no_load_speed_m_s"]
    prior = dict(runs[0].prior or {})
    prior.update(rigid_start(runs))
    start = {
        "m_b": prior.get("m_b", 8.0 * mt),
        "b_b": prior.get("b_b", 30.0 * mt),
        "b_t": prior.get("b_t", 1.0 * mt),
        "k_t": prior.get("k_t", mt * (2 * math.pi * 2.0) ** 2),
        "k_m": prior.get("k_m", 8.0 * mt),
        "coulomb_n": prior.get("coulomb_n", 1.0),
        "viscous_quadratic_n_s2_m2": prior.get("viscous_quadratic_n_s2_m2", 1.0),
        "no_load_speed_m_s": prior.get("no_load_speed_m_s", min(max(3.0 * lo / 1.02, 1.0), hi)),
        "stiction_n": 1.2 * prior.get("coulomb_n", 1.0),
        "stribeck_velocity_m_s": 0.01,
    }
    start.update({k: float(v) for k, v in (x0 or {}).items()})
    for k, (a, b) in bounds.items():
        span = b - a if math.isfinite(b - a) else max(abs(a), abs(start[k]), 1.0)
        start[k] = float(np.clip(start[k], a + 1e-3 * span, b - 1e-3 * span))
    start.update(fix)
    return start


_INVERSE = "no_load_speed_m_s"  # fitted as 1/v_nl [s/m]: 0 is an ideal amplifier, smoothly


def _to_internal(k: str, v: float) -> float:
    if k != _INVERSE:
        return float(v)
    return 0.0 if math.isinf(v) else (1.0 / v if v > 0 else 1e12)


def _from_internal(k: str, u: float) -> float:
    if k != _INVERSE:
        return u
    return 1.0 / u if u > 0 else math.inf


class _Problem:
    """Residuals of the joint fit in scaled coordinates (each parameter / its scale)."""

    def __init__(self, runs, fix, bounds, start, keys=NL_KEYS):
        self.prep = [_prepare(r) for r in runs]
        self.fix = dict(fix)
        self.free = [k for k in keys if k not in self.fix]
        self.bounds = bounds
        lo = [_to_internal(k, bounds[k][0]) for k in self.free]
        hi = [_to_internal(k, bounds[k][1]) for k in self.free]
        lo, hi = zip(*(sorted(pair) for pair in zip(lo, hi, strict=True)), strict=True)
        s0 = [_to_internal(k, start[k]) for k in self.free]
        self.scale = np.array(
            [max(abs(v), 1e-3 * (b - a), 1e-9) for v, a, b in zip(s0, lo, hi, strict=True)]
            + [1e-3, 1e-2] * len(runs)
        )
        self.lo = np.array([*lo, *[-_TIP_D_BOUND_M, -_TIP_W_BOUND_M_S] * len(runs)]) / self.scale
        self.hi = np.array([*hi, *[_TIP_D_BOUND_M, _TIP_W_BOUND_M_S] * len(runs)]) / self.scale
        self.y = np.concatenate([p.y for p in self.prep])
        self.ss_tot = float(sum(p.ss_tot for p in self.prep))
        self.nfev = 0

    def vector(self, params: Mapping[str, float], tips) -> np.ndarray:
        vals = [_to_internal(k, params[k]) for k in self.free] + [v for t in tips for v in t]
        return np.array(vals, dtype=float) / self.scale

    def unpack(self, x: np.ndarray) -> tuple[dict[str, float], list[tuple[float, float]]]:
        v = x * self.scale
        p = dict(self.fix)
        nf = len(self.free)
        p.update({k: _from_internal(k, float(v[i])) for i, k in enumerate(self.free)})
        tips = [(float(v[nf + 2 * i]), float(v[nf + 2 * i + 1])) for i in range(len(self.prep))]
        return p, tips

    def residual(self, x: np.ndarray) -> np.ndarray:
        self.nfev += 1
        p, tips = self.unpack(x)
        parts = [_sim(pr, p, *tp) - pr.y for pr, tp in zip(self.prep, tips, strict=True)]
        r = np.concatenate(parts)
        if not np.all(np.isfinite(r)):
            return np.full(r.size, 1e3)
        return r

    def cost(self, x: np.ndarray) -> float:
        r = self.residual(x)
        return float(r @ r)

    def solve(self, x0: np.ndarray, max_nfev: int, mask: np.ndarray | None = None):
        """Bounded least squares from ``x0``; ``mask`` selects the coordinates moved."""
        x0 = np.clip(x0, self.lo + 1e-9 * (self.hi - self.lo), self.hi - 1e-9 * (self.hi - self.lo))
        if mask is None:
            fun, lo, hi, sub0 = self.residual, self.lo, self.hi, x0
        else:

            def fun(s):
                x = x0.copy()
                x[mask] = s
                return self.residual(x)

            lo, hi, sub0 = self.lo[mask], self.hi[mask], x0[mask]
        res = least_squares(
            fun, sub0, bounds=(lo, hi), method="trf", x_scale=1.0, max_nfev=max_nfev,
            ftol=1e-12, xtol=1e-10, gtol=1e-12, diff_step=1e-7,
        )  # fmt: skip
        x = x0.copy()
        if mask is None:
            x = res.x
        else:
            x[mask] = res.x
        return x, res


def _kt_scan(prob: _Problem, x: np.ndarray, m_t: float, n: int = 48) -> list[float]:
    """k_t values [N/m] ordered by cost, others held at ``x`` (0.3–30 Hz, base held)."""
    if "k_t" not in prob.free:
        return []
    i = prob.free.index("k_t")
    lo, hi = prob.bounds["k_t"]
    f = np.geomspace(0.3, 30.0, n)
    ks = np.clip(m_t * (2 * math.pi * f) ** 2, lo, hi)
    costs = []
    for k in ks:
        xx = x.copy()
        xx[i] = k / prob.scale[i]
        costs.append(prob.cost(xx))
    order = np.argsort(costs)
    # local minima only (a scan's neighbours of one valley are one candidate)
    picked: list[float] = []
    for j in order:
        if all(abs(math.log(ks[j] / p)) > 0.25 for p in picked):
            picked.append(float(ks[j]))
        if len(picked) == 3:
            break
    return picked


def _spring_search(prob: _Problem, x, mask, max_nfev: int, m_t: float, res=None, hints=()):
    """Solve from ``x`` with k_t at the best scan point, then from the scan's other
    valleys and from ``hints`` (k_t [N/m] measured otherwise: a free response's
    base-held mode), the spring and the tip states alone first; the best solution."""
    if "k_t" not in prob.free:
        return prob.solve(x, max_nfev, mask)
    i = prob.free.index("k_t")
    nl = len(prob.free)
    ks = _kt_scan(prob, x, m_t)
    if res is None:
        if ks:
            x = x.copy()
            x[i] = ks[0] / prob.scale[i]
        x, res = prob.solve(x, max_nfev, mask)
        ks = _kt_scan(prob, x, m_t)
    best_x, best_res = x, res
    lo, hi = prob.bounds["k_t"]
    ks = [*ks, *(min(max(float(k), lo), hi) for k in hints if k > 0 and math.isfinite(k))]
    for k in ks:
        if abs(math.log(k / (x[i] * prob.scale[i]))) < 0.05:
            continue
        xx = x.copy()
        xx[i] = k / prob.scale[i]
        sub = np.zeros(x.size, dtype=bool)
        sub[i] = True
        sub[nl:] = True
        if "b_t" in prob.free:
            sub[prob.free.index("b_t")] = True
        xx, _ = prob.solve(xx, 60, sub)
        xx, r2 = prob.solve(xx, max_nfev, mask)
        if float(r2.cost) < float(best_res.cost) * (1 - 1e-9):
            best_x, best_res = xx, r2
    return best_x, best_res


_FRICTION_LEVELS = (0.0, 0.005, 0.015, 0.04)  # Coulomb as a fraction of K_m u_max


def _friction_start(prob: _Problem, x, friction, fr_start, runs) -> np.ndarray:
    """The best of a few Coulomb levels (break-away 1.2× it), each with b_b, c_q, v_nl,
    k_m and m_b re-solved briefly; the regression's level is one candidate."""
    p, _ = prob.unpack(x)
    clamps = [r.clamp_v if math.isfinite(r.clamp_v) else 10.0 for r in runs]
    f_full = p["k_m"] * float(np.mean(clamps))
    i_c = prob.free.index("coulomb_n") if "coulomb_n" in prob.free else None
    levels = [f * f_full for f in _FRICTION_LEVELS]
    if i_c is not None:
        levels.append(float(fr_start[friction.index(i_c)] * prob.scale[i_c]))
    moved = np.zeros(x.size, dtype=bool)
    for k in ("m_b", "b_b", "k_m", "viscous_quadratic_n_s2_m2", "no_load_speed_m_s"):
        if k in prob.free:
            moved[prob.free.index(k)] = True
    best, best_cost = x, math.inf
    for level in levels:
        xx = x.copy()
        for i in friction:
            factor = 1.0 if prob.free[i] == "coulomb_n" else 1.2
            xx[i] = np.clip(factor * level / prob.scale[i], prob.lo[i], prob.hi[i])
        xx, r = prob.solve(xx, 40, moved)
        if float(r.cost) < best_cost:
            best, best_cost = xx, float(r.cost)
    return best


def identify_flexible_nl(
    runs: Sequence[NlRun],
    *,
    fix: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    bounds_preset: str = "default",
    x0: Mapping[str, float] | None = None,
    sources: Mapping[str, str] | None = None,
    max_nfev: int = 600,
    extra: Sequence[str] = ("stiction_n",),
    k_t_hints: Sequence[float] = (),
) -> SysIdResult:
    """Joint gray-box fit over closed-loop runs (see the module docstring).

    Parameters
    ----------
    runs : sequence of NlRun
        At least one; more tip masses determine m_b and the spring better.
    fix : dict, optional
        Parameters held (e.g. ``{"b_t": 0.8}`` from a free response).
    bounds : dict, optional
        ``name -> (low, high)`` over the preset's.
    bounds_preset : {"default", "appendix"}
        :func:`default_bounds_nl` or :func:`appendix_bounds_nl`.
    x0 : dict, optional
        Start values.
    sources : dict, optional
        Where a fixed parameter came from (``{"b_t": "free response"}``); the
        others are ``"ramps"`` (fitted) or ``"fixed"`` (given).
    max_nfev : int
        Cap on the optimiser's simulations of all runs, per stage.
    extra : sequence of str
        Optional parameters fitted too (:data:`NL_EXTRA_KEYS`).
    k_t_hints : sequence of float
        Spring stiffnesses [N/m] measured otherwise (a free response's base-held
        mode, m_t ω_n²): each is one more start of the spring search, kept only
        where it fits the ramps better. With b_t fixed to a light damping the
        scan alone can lock onto a wrong k_t valley (the stage family's tune
        runs: k_t 0.03–226× the truth).

    Returns
    -------
    SysIdResult
        ``model = "flexible-nl"``; ``params`` the eight shared parameters,
        ``fit`` with ``nrmse``, ``at_bounds``, ``bounds_hit``, ``sources``,
        ``fit_time_s``; ``per_run`` with each run's ``m_t``, ``nrmse`` and
        initial tip state.
    """
    t0 = time.perf_counter()
    c0 = time.process_time()
    if not runs:
        raise ValidationError("no runs to identify from", field="runs")
    fix = {k: float(v) for k, v in (fix or {}).items()}
    unknown = [k for k in fix if k not in NL_KEYS + NL_EXTRA_KEYS]
    if unknown:
        raise ValidationError(
            f"unknown fix parameter(s) {unknown}; the model takes {list(NL_KEYS)}", field="fix"
        )
    for k, v in fix.items():
        if not (v >= 0 and (math.isfinite(v) or k == "no_load_speed_m_s")):
            raise ValidationError(f"fix {k}={v} must be >= 0", field=k)
    if bounds_preset not in ("default", "appendix"):
        raise ValidationError(
            f"bounds preset {bounds_preset!r} must be 'default' or 'appendix'", field="bounds"
        )
    keys = NL_KEYS + tuple(k for k in NL_EXTRA_KEYS if k in extra)
    merged = (default_bounds_nl if bounds_preset == "default" else appendix_bounds_nl)(runs)
    merged.update(check_bounds(keys, bounds))
    start = _start(runs, merged, fix, x0)
    prob = _Problem(runs, fix, merged, start, keys)
    x = prob.vector(start, [(0.0, 0.0)] * len(runs))
    with threadpool_limits(1, user_api="blas"):
        # 1. smooth: no Coulomb/stiction (the stick-slip switching makes the cost
        #    piecewise; far from the optimum it traps the optimiser), the spring from
        #    the best of a k_t scan, and again from the scan's other valleys
        friction = [prob.free.index(k) for k in ("coulomb_n", "stiction_n") if k in prob.free]
        fr_start = x[friction].copy()
        x[friction] = prob.lo[friction]
        smooth = np.ones(x.size, dtype=bool)
        smooth[friction] = False
        x, res = _spring_search(prob, x, smooth, max_nfev, _mean_tip(runs), hints=k_t_hints)
        # 2. friction: a few levels (fractions of the clamp's force K_m u_max), each
        #    with the speed-dependent terms re-solved around it; then everything from
        #    the best (the stick-slip cost has local minima in the friction level)
        if friction:
            x = _friction_start(prob, x, friction, fr_start, runs)
            x, res = prob.solve(x, max_nfev)
            # the spring's valleys once more, with friction (cheap: usually no change)
            x, res = _spring_search(prob, x, None, max_nfev, _mean_tip(runs), res, hints=k_t_hints)
            # the break-away force has no gradient where it does not act: try it at
            # Coulomb's level (none beyond it) and keep what fits better
            if "stiction_n" in prob.free and "coulomb_n" in prob.free:
                i_s, i_c = prob.free.index("stiction_n"), prob.free.index("coulomb_n")
                xx = x.copy()
                xx[i_s] = np.clip(
                    x[i_c] * prob.scale[i_c] / prob.scale[i_s], prob.lo[i_s], prob.hi[i_s]
                )
                xx, r2 = prob.solve(xx, max_nfev)
                if float(r2.cost) < float(res.cost):
                    x, res = xx, r2
    out = _result(prob, runs, x, res, merged, fix, dict(sources or {}), t0, keys)
    out.fit["fit_cpu_s"] = time.process_time() - c0
    return out


def _result(prob: _Problem, runs, x, res, merged, fix, sources, t0, keys) -> SysIdResult:
    p, tips = prob.unpack(x)
    r = np.asarray(res.fun)
    sse = float(r @ r)
    n = r.size
    nrmse = math.sqrt(sse / prob.ss_tot)
    hit = bounds_hit(p, merged, prob.free)
    # 95 % intervals from the Jacobian (white residuals assumed: optimistic on hardware)
    J = np.asarray(res.jac) / prob.scale[None, :] if res.jac.shape[1] == x.size else None
    conf: dict[str, list[float]] = {}
    if J is not None:
        s2 = sse / max(n - x.size, 1)
        cov = s2 * np.linalg.pinv(J.T @ J)
        for i, k in enumerate(prob.free):
            half = _Z95 * math.sqrt(max(cov[i, i], 0.0))
            conf[k] = [p[k] - half, p[k] + half]
    per_run = []
    off = 0
    for pr, (d0, w0) in zip(prob.prep, tips, strict=True):
        rr = r[off : off + pr.y.size]
        off += pr.y.size
        per_run.append(
            {
                "run_id": pr.run.run_id,
                "m_t": pr.run.m_t,
                "nrmse": math.sqrt(float(rr @ rr) / pr.ss_tot),
                "rmse_m": math.sqrt(float(rr @ rr) / max(rr.size, 1)),
                "n_samples": int(pr.y.size),
                "tip_deflection_m": d0,
                "tip_velocity_m_s": w0,
                "modes": _modes(p, pr.run),
            }
        )
    src = {}
    for k in keys:
        src[k] = sources.get(k, "fixed") if k in fix else "ramps"
    fit = {
        "cost": sse,
        "nrmse": nrmse,
        "r2": 1.0 - nrmse**2,
        "rmse_m": math.sqrt(sse / max(n, 1)),
        "n_samples": int(n),
        "n_runs": len(runs),
        "nfev": int(prob.nfev),
        "success": bool(res.success),
        "message": str(res.message),
        "at_bounds": describe_hits(hit, merged),
        "bounds_hit": hit,
        "bounds": {k: list(merged[k]) for k in keys},
        "sources": src,
        "fit_time_s": time.perf_counter() - t0,
    }
    notes = [
        "gray-box eq. (3) + Coulomb and break-away + c_q v|v| + back-EMF line, the run's clamp and "
        f"controller in the loop; {len(runs)} run(s), tip masses "
        + ", ".join(f"{r.m_t:g}" for r in runs)
        + " kg known"
    ]
    if fit["at_bounds"]:
        notes.append("at a bound: " + "; ".join(fit["at_bounds"]) + " (widen it with --bound)")
    identifiable = {f"{k}/k_m": p[k] / p["k_m"] for k in NL_LINEAR_KEYS if k != "k_m"}
    return SysIdResult(
        model="flexible-nl",
        params={k: float(p[k]) for k in keys},
        scale_source="known tip mass and clamp",
        fixed=dict(fix),
        identifiable=identifiable,
        confidence_95=conf,
        fit=fit,
        modes=per_run[0]["modes"],
        notes=notes,
        per_run=per_run,
    )


def _modes(p: Mapping[str, float], run: NlRun) -> list[dict]:
    """Closed-loop modes of the linear part at the run's tip mass (friction left out)."""
    lin = FlexibleParams(
        m_b=p["m_b"], m_t=run.m_t, b_b=p["b_b"], b_t=p["b_t"], k_t=p["k_t"], k_m=p["k_m"]
    )
    try:
        cl = closed_loop(plant_discrete(lin, run.rate_hz), run.controller)
        return [m.as_dict() for m in modes(cl).modes]
    except (ValidationError, np.linalg.LinAlgError):
        return []


def linear_clamped_simulator(
    ref_m: np.ndarray,
    rate_hz: float,
    controller: DiscreteTF,
    *,
    controller_limit_v: float,
    anti_windup: bool,
    clamp_v: float,
):
    """``simulate(FlexibleParams) -> base [m]``: eq. (3) closed with ``controller`` and the clamp.

    The linear ``flexible`` fit's simulation when the run's clamp is known: from
    rest at ``ref_m[0] = 0`` (the caller subtracts the offset), no friction, no
    back-EMF line, the controller's limit and the amplifier clamp applied.
    """
    run = NlRun(
        run_id="",
        ref_m=np.asarray(ref_m, dtype=float),
        base_m=np.asarray(ref_m, dtype=float),
        rate_hz=float(rate_hz),
        m_t=1.0,
        controller=controller,
        controller_limit_v=float(controller_limit_v),
        anti_windup=bool(anti_windup),
        clamp_v=float(clamp_v),
    )
    pr = _prepare(run)
    pr.z0[:] = 0.0
    pr.y[:] = 0.0
    phi_cache: dict = {}

    def simulate(p) -> np.ndarray:
        key = (p.m_b, p.m_t, p.b_b, p.b_t, p.k_t)
        if key not in phi_cache:
            phi_cache.clear()
            phi_cache[key] = discretise(p.m_b, p.m_t, p.b_b, p.b_t, p.k_t, 1.0 / rate_hz)
        phi, gam = phi_cache[key]
        simulate_cl(
            phi, gam, pr.ref, np.zeros(4), pr.num, pr.den, pr.z0, run.controller_limit_v,
            1.0 if run.anti_windup else 0.0, run.clamp_v, p.k_m, p.k_t, p.b_t, 0.0, 0.0, 0.0,
            0.0, 0.0, pr.out,
        )  # fmt: skip
        return pr.out.copy()

    return simulate
