"""System identification of the seed's plant models from recorded runs.

* Mass–damper, eq. (1) of the seed, Y_b/U = K_m/(M s² + b s), from an open-loop
  constant-voltage run (``u_v`` in, ``base_m`` out) — the seed's "Preliminary
  System ID" (Table 1).
* Flexible two-mass model, eq. (3), from a closed-loop ramp run (``ref_m`` in,
  ``base_m`` out) with the controller in the loop — the seed's "Final System
  Identification" (Table 2) and the appendix's ``fmincon`` routine
  (``pos_error``, ``nonlcon``): bounded (the appendix's LB/UB by default) and,
  optionally, constrained to a measured damped frequency.

The objective is the appendix's: the sum of squared differences between the
measured and the simulated base position. The model is simulated exactly and
fast (ZOH plant, closed loop, :func:`pipelines.sysid.sim.modal_lsim`), and the
residual vector is minimised by ``scipy.optimize.least_squares`` (trust-region
reflective, bounded).

The frequency constraint is a penalty row appended to the residual vector,
w·√SS_tot·(f_d − f_target)/f_target. ``least_squares`` takes no equality
constraints; SLSQP would, but it sees only the scalar cost, so it loses the
Gauss–Newton structure of the problem and needs many more simulations;
eliminating k_t by solving f_d(k_t) = f_target inside the objective would be
exact but needs a root search per evaluation and has no solution for some
points inside the bounds. With the default weight (100) the constraint is met
to about 0.01 µHz; the result reports the achieved violation.

Identifiability: a base-position response fixes these models only up to a
common scale — multiplying all masses, dampings, the stiffness and the gain by
one factor leaves the response unchanged (the plant's transfer function is
K_m/(M s² + b s) divided through by K_m). The data determine the ratios
p/K_m; the result always reports them (``identifiable``) with confidence
intervals. With a parameter fixed (``fix={"m_t": 1.481}``, as the appendix pins
the tip mass it weighed) the other physical values follow, with intervals.
Without one the fit runs, like the appendix's, on all six parameters inside
the bounds; the scale is then whatever point of the flat direction the bounds
and the optimiser leave (``scale_source = "bounds"``, with the k_m range the
bounds allow), and the physical values get no intervals.

Confidence intervals are 95 % normal intervals from the Jacobian at the
optimum, cov = s² (JᵀJ)⁻¹ with s² = SSE/(n − p), p the number of identifiable
parameters (for the ratios, J is taken along the ratios with k_m held: the
flat scale direction is left out). They assume white residuals;
on hardware the residuals are correlated (unmodelled friction), so the
intervals are then optimistic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Literal

import numpy as np

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.lab_defaults import UNLOADED_TIP_MASS_KG, seed_pd_tf
from common.models import (
    PlantParams,
    closed_loop,
    continuous_ss,
    modes,
    plant_discrete,
)
from pipelines.sysid.bounds import BOUND_PRESETS, check_bounds
from pipelines.sysid.fit import (
    FLEXIBLE_KEYS,
    MASS_DAMPER_KEYS,
    FitProblem,
    SysIdResult,
    check_keys,
    finish_result,
    make_params,
    merge_bounds,
    solve,
)
from pipelines.sysid.sim import modal_lsim

__all__ = [
    "APPENDIX_BOUNDS",
    "APPENDIX_X0",
    "FLEXIBLE_KEYS",
    "MASS_DAMPER_BOUNDS",
    "MASS_DAMPER_KEYS",
    "SEED_CONTROLLER",
    "SysIdResult",
    "appendix_x0_clipped",
    "default_bounds_flexible",
    "identify_flexible",
    "identify_mass_damper",
    "simulate_base_m",
]


#: The appendix's ``LB`` and ``UB`` (SI units), per parameter.
APPENDIX_BOUNDS: dict[str, tuple[float, float]] = {
    "m_b": (7.0, 30.0),
    "m_t": (1.48, 1.49),
    "b_b": (0.0, 45.0),
    "b_t": (0.0, 10.0),
    "k_t": (300.0, 390.0),
    "k_m": (1.0, 100.0),
}
#: The appendix's start ``X0 = [mb mt bb bt kt Km]``. Note that it lies outside
#: its own bounds (m_t 2 > 1.49, b_b 50 > 45, k_t 3400 > 390): see
#: :func:`appendix_x0_clipped`.
APPENDIX_X0: dict[str, float] = {
    "m_b": 8.0,
    "m_t": 2.0,
    "b_b": 50.0,
    "b_t": 1.0,
    "k_t": 3400.0,
    "k_m": 9.9 * 1.35,
}
#: Wide default bounds for the mass–damper (the seed gives none).
MASS_DAMPER_BOUNDS: dict[str, tuple[float, float]] = {
    "m": (0.1, 1000.0),
    "b": (0.0, 1e4),
    "k_m": (0.01, 1e4),
}
#: The seed's PD, eq. (2): C(z) = 2750 (z − 0.95)/z at 1 kHz.
SEED_CONTROLLER = seed_pd_tf()

_UNIFORM_TOL = 0.01


# --------------------------------------------------------------------------- helpers


def appendix_x0_clipped(bounds: Mapping[str, tuple[float, float]] | None = None) -> dict:
    """The appendix's ``X0`` clipped into ``bounds`` (default the appendix's own).

    ``fmincon`` moves an infeasible start into the bounds itself; here it is
    explicit: m_t 2 → 1.49, b_b 50 → 45, k_t 3400 → 390.
    """
    b = APPENDIX_BOUNDS if bounds is None else bounds
    return {k: float(np.clip(v, *b[k])) for k, v in APPENDIX_X0.items()}


def _check_rate_and_series(t_s, series: dict[str, np.ndarray]) -> tuple[float, dict, int]:
    """(rate [Hz], series on a uniform grid, number of samples filled in).

    Skipped ticks (the target counts and skips a late tick: a gap of a whole
    number of periods) are filled by linear interpolation, so the model's
    uniform-time simulation lines up; any other irregular sampling is refused.
    """
    t = np.asarray(t_s, dtype=float).ravel()
    out = {}
    for name, values in series.items():
        v = np.asarray(values, dtype=float).ravel()
        if v.size != t.size:
            raise ValidationError(f"{name} has {v.size} samples but t_s has {t.size}", field=name)
        if not np.all(np.isfinite(v)):
            raise ValidationError(f"{name} has non-finite samples", field=name)
        out[name] = v
    if t.size < 20:
        raise ValidationError(f"t_s has {t.size} samples; at least 20 are needed", field="t_s")
    dt = np.diff(t)
    dt_s = float(np.median(dt))
    steps = dt / dt_s if dt_s > 0 else dt
    whole = np.round(steps)
    if not (dt_s > 0 and np.all(whole >= 1) and np.max(np.abs(steps - whole)) <= _UNIFORM_TOL):
        raise ValidationError(
            f"t_s is not uniformly sampled (median step {dt_s:g} s, worst deviation "
            f"{np.max(np.abs(dt - dt_s * np.maximum(whole, 1))):g} s > {_UNIFORM_TOL:.0%} of it)",
            field="t_s",
        )
    filled = int(np.sum(whole) - whole.size)
    if filled:
        grid = t[0] + dt_s * np.arange(int(np.sum(whole)) + 1)
        out = {k: np.interp(grid, t, v) for k, v in out.items()}
    return 1.0 / dt_s, out, filled


def _gap_note(filled: int) -> list[str]:
    if not filled:
        return []
    return [f"{filled} skipped tick(s) in t_s filled by linear interpolation"]


def _controller_at(controller: DiscreteTF | None, rate_hz: float) -> DiscreteTF:
    ctrl = SEED_CONTROLLER if controller is None else controller
    if not math.isclose(ctrl.sample_rate_hz, rate_hz, rel_tol=1e-3):
        raise ValidationError(
            f"controller sample_rate_hz {ctrl.sample_rate_hz:g} does not match the data's "
            f"{rate_hz:g} Hz",
            field="controller",
        )
    return DiscreteTF(ctrl.num, ctrl.den, rate_hz)


def simulate_base_m(
    params: PlantParams,
    input_: np.ndarray,
    sample_rate_hz: float,
    controller: DiscreteTF | None = None,
) -> np.ndarray:
    """Base position [m] of the linear model from rest, exact to rounding.

    Parameters
    ----------
    params : FlexibleParams or MassDamperParams
    input_ : numpy.ndarray
        The reference ``ref_m`` [m] when ``controller`` is given (closed loop,
        the appendix's ``feedback(Cz*Gz,1,1,1)``), else the voltage ``u_v`` [V].
    sample_rate_hz : float
        Loop rate [Hz].
    controller : DiscreteTF, optional
        Closes the loop on base position.

    Returns
    -------
    numpy.ndarray
        Base position [m], one sample per input sample.
    """
    plant = plant_discrete(params, sample_rate_hz)
    if controller is None:
        return modal_lsim(plant.A, plant.B, plant.C[:1], plant.D[:1], input_)[0]
    if controller.sample_rate_hz != sample_rate_hz:
        controller = DiscreteTF(controller.num, controller.den, sample_rate_hz)
    cl = closed_loop(plant, controller)
    return modal_lsim(cl.A, cl.B, cl.C[:1], cl.D[:1], input_)[0]


def _closed_loop_modes(params: PlantParams, controller: DiscreteTF, rate_hz: float):
    return modes(closed_loop(plant_discrete(params, rate_hz), controller)).modes


def _plant_damped_freq_hz(params: PlantParams) -> float:
    eig = np.linalg.eigvals(continuous_ss(params).A)
    osc = eig[eig.imag > 1e-9]
    return float(np.max(osc.imag) / (2 * math.pi)) if osc.size else 0.0


# --------------------------------------------------------------------------- public API


def identify_flexible(
    t_s: np.ndarray,
    ref_m: np.ndarray,
    base_m: np.ndarray,
    *,
    controller: DiscreteTF | None = None,
    fix: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    x0: Mapping[str, float] | None = None,
    freq_constraint_hz: float | None = None,
    constraint_on: Literal["plant", "closed-loop"] = "plant",
    constraint_weight: float = 100.0,
    max_nfev: int = 400,
    bounds_preset: str = "appendix",
    clamp_v: float | None = None,
    controller_limit_v: float | None = None,
    anti_windup: bool = True,
) -> SysIdResult:
    """Identify the flexible two-mass model from a closed-loop ramp run.

    Parameters
    ----------
    t_s : numpy.ndarray
        Sample times [s], uniform (the loop rate is taken from them).
    ref_m : numpy.ndarray
        Reference the controller followed [m] (the shaped one, ``ref_m``).
    base_m : numpy.ndarray
        Measured base position [m] (encoder). Both are taken relative to
        ``ref_m[0]``: the model starts at rest on the reference (it is
        invariant to a position offset; the first encoder sample is noisy).
    controller : DiscreteTF, optional
        The controller in the loop; default the seed's PD, eq. (2).
    fix : dict, optional
        Parameters known independently (``{"m_t": 1.481}``, weighed); they
        override their bounds.
    bounds : dict, optional
        ``name -> (low, high)`` over the preset's; an empty interval
        (low >= high) is a ValidationError naming the parameter.
    x0 : dict, optional
        Start; default the appendix's ``X0`` clipped into the bounds.
    freq_constraint_hz : float, optional
        Measured damped frequency f_d [Hz] the model must have (the appendix's
        ``nonlcon``, ``ceq = fd - 2.5``).
    constraint_on : {"plant", "closed-loop"}
        ``"plant"`` constrains the open-loop plant's oscillatory pole, as the
        appendix does (``eig(d2c(Gz))``); ``"closed-loop"`` the closed-loop mode
        nearest the target (what a free response with the compensator running
        measures).
    constraint_weight : float
        Penalty weight w (see the module docstring).
    max_nfev : int
        Cap on simulations of the optimiser.
    bounds_preset : {"appendix", "default"}
        ``"appendix"``: :data:`APPENDIX_BOUNDS` (the seed's box, this function's
        default for the appendix's procedure); ``"default"``: physical and wide
        (:func:`default_bounds_flexible`), what ``lsctl analyze sysid`` uses.
    clamp_v : float, optional
        The amplifier clamp [V] the run had (its limits' ``output_limit_v``).
        When given, the closed loop is simulated with it (and the controller's
        own ``controller_limit_v`` with ``anti_windup``); otherwise it is linear.
    controller_limit_v : float, optional
        The controller's output limit [V]; default ``clamp_v``.
    anti_windup : bool
        Whether the controller back-calculates its state at its limit.

    Returns
    -------
    SysIdResult
        ``fit.at_bounds`` names each parameter that ended at a bound and the
        bound (``"b_b at its upper bound 45"``), ``fit.bounds_hit`` maps it to
        ``"lower"``/``"upper"``, ``fit.sources`` says ``"ramps"`` (fitted) or ``"fixed"``.
    """
    rate, s, filled = _check_rate_and_series(t_s, {"ref_m": ref_m, "base_m": base_m})
    ctrl = _controller_at(controller, rate)
    fix = {k: float(v) for k, v in (fix or {}).items()}
    check_keys(FLEXIBLE_KEYS, fix, "fix")
    for k, v in fix.items():
        if not (math.isfinite(v) and (v > 0 or (k in ("b_b", "b_t") and v >= 0))):
            raise ValidationError(f"fix {k}={v} must be finite and > 0", field=k)
    if bounds_preset not in BOUND_PRESETS:
        raise ValidationError(
            f"bounds preset {bounds_preset!r} must be one of {', '.join(BOUND_PRESETS)}",
            field="bounds",
        )
    merged = dict(
        APPENDIX_BOUNDS if bounds_preset == "appendix" else default_bounds_flexible(fix, x0)
    )
    merged.update(check_bounds(FLEXIBLE_KEYS, bounds))
    start = appendix_x0_clipped(merged)
    if x0:
        check_keys(FLEXIBLE_KEYS, x0, "x0")
        start.update({k: float(v) for k, v in x0.items()})
    y0 = s["ref_m"][0]
    ref = s["ref_m"] - y0
    y = s["base_m"] - y0

    penalty = None
    if freq_constraint_hz is not None:
        target = float(freq_constraint_hz)
        if not (math.isfinite(target) and 0 < target < rate / 2):
            raise ValidationError(
                f"freq_constraint_hz {target} must be in (0, {rate / 2:g})",
                field="freq_constraint_hz",
            )
        if constraint_on == "plant":

            def penalty(p: PlantParams) -> float:
                return (_plant_damped_freq_hz(p) - target) / target

        elif constraint_on == "closed-loop":

            def penalty(p: PlantParams) -> float:
                fds = [m.damped_freq_hz for m in _closed_loop_modes(p, ctrl, rate)]
                fd = min(fds, key=lambda f: abs(f - target)) if fds else 0.0
                return (fd - target) / target

        else:
            raise ValidationError(
                f"constraint_on {constraint_on!r} must be 'plant' or 'closed-loop'",
                field="constraint_on",
            )

    if clamp_v is not None:
        from pipelines.sysid.nonlinear import linear_clamped_simulator

        simulate = linear_clamped_simulator(
            ref, rate, ctrl, anti_windup=anti_windup, clamp_v=float(clamp_v),
            controller_limit_v=float(clamp_v if controller_limit_v is None else controller_limit_v),
        )  # fmt: skip
    else:

        def simulate(p: PlantParams) -> np.ndarray:
            return simulate_base_m(p, ref, rate, ctrl)

    prob = FitProblem(
        model="flexible-two-mass",
        keys=FLEXIBLE_KEYS,
        simulate=simulate,
        y_m=y,
        fix=fix,
        bounds=merged,
        x0=start,
        penalty=penalty,
        penalty_weight=float(constraint_weight),
    )
    full, fit, free, J, s2 = solve(prob, max_nfev)
    if freq_constraint_hz is not None:
        p = make_params(prob.model, full)
        if constraint_on == "plant":
            fd = _plant_damped_freq_hz(p)
        else:
            fds = [m.damped_freq_hz for m in _closed_loop_modes(p, ctrl, rate)]
            fd = min(fds, key=lambda f: abs(f - freq_constraint_hz)) if fds else 0.0
        fit["constraint_residual_hz"] = fd - float(freq_constraint_hz)
        fit["constraint_on"] = constraint_on

    def modes_fn(p: PlantParams) -> list[dict]:
        return [m.as_dict() for m in _closed_loop_modes(p, ctrl, rate)]

    fit["sources"] = {k: ("fixed" if k in fix else "ramps") for k in FLEXIBLE_KEYS}
    if clamp_v is not None:
        fit["clamp_v"] = float(clamp_v)
    result = finish_result(prob, full, fit, free, J, s2, modes_fn)
    result.notes.extend(_gap_note(filled))
    return result


def default_bounds_flexible(
    fix: Mapping[str, float] | None = None, x0: Mapping[str, float] | None = None
) -> dict[str, tuple[float, float]]:
    """Physical, wide bounds of eq. (3)'s parameters, on the tip mass's scale.

    With m̄ the tip mass [kg] (fixed, else the start's, else the appendix's
    1.481): m_b ∈ [0.1, 200]·m̄, m_t ∈ [0.05, 20]·m̄, b_b and b_t ∈ [0, 1000·m̄],
    k_t from the tip's frequency with the base held, 0.3–30 Hz at m̄, k_m ∈
    [0.01, 1000]·m̄.
    """
    mt = float((fix or {}).get("m_t") or (x0 or {}).get("m_t") or UNLOADED_TIP_MASS_KG)
    w_lo, w_hi = 2 * math.pi * 0.3, 2 * math.pi * 30.0
    return {
        "m_b": (0.1 * mt, 200.0 * mt),
        "m_t": (0.05 * mt, 20.0 * mt),
        "b_b": (0.0, 1000.0 * mt),
        "b_t": (0.0, 1000.0 * mt),
        "k_t": (mt * w_lo**2, mt * w_hi**2),
        "k_m": (0.01 * mt, 1000.0 * mt),
    }


def identify_mass_damper(
    t_s: np.ndarray,
    u_v: np.ndarray,
    base_m: np.ndarray,
    *,
    fix: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
    x0: Mapping[str, float] | None = None,
    controller: DiscreteTF | None = None,
    max_nfev: int = 200,
) -> SysIdResult:
    """Identify the mass–damper K_m/(M s² + b s) from an open-loop voltage run.

    Parameters
    ----------
    t_s : numpy.ndarray
        Sample times [s], uniform.
    u_v : numpy.ndarray
        Amplifier voltage applied [V] (after saturation), held over each period.
    base_m : numpy.ndarray
        Measured base position [m], taken relative to ``base_m[0]``; the stage
        starts at rest.
    fix : dict, optional
        Known parameters, e.g. ``{"m": 13.0}``.
    bounds : dict, optional
        ``name -> (low, high)`` overriding :data:`MASS_DAMPER_BOUNDS`.
    x0 : dict, optional
        Start; default from the data (terminal velocity and a 0.2 s time constant).
    controller : DiscreteTF, optional
        Only for the reported closed-loop modes; default the seed's PD.
    max_nfev : int
        Cap on simulations of the optimiser.

    Returns
    -------
    SysIdResult
        ``identifiable`` holds ``m/k_m`` [kg·V/N] and ``b/k_m`` [N·s/m·V/N].
    """
    rate, s, filled = _check_rate_and_series(t_s, {"u_v": u_v, "base_m": base_m})
    ctrl = _controller_at(controller, rate)
    fix = {k: float(v) for k, v in (fix or {}).items()}
    check_keys(MASS_DAMPER_KEYS, fix, "fix")
    for k, v in fix.items():
        if not (math.isfinite(v) and (v > 0 or (k == "b" and v >= 0))):
            raise ValidationError(f"fix {k}={v} must be finite and > 0", field=k)
    merged = merge_bounds(MASS_DAMPER_KEYS, MASS_DAMPER_BOUNDS, bounds)
    u = s["u_v"]
    y = s["base_m"] - s["base_m"][0]
    start = _mass_damper_start(u, y, rate, fix)
    if x0:
        check_keys(MASS_DAMPER_KEYS, x0, "x0")
        start.update({k: float(v) for k, v in x0.items()})
    prob = FitProblem(
        model="mass-damper",
        keys=MASS_DAMPER_KEYS,
        simulate=lambda p: simulate_base_m(p, u, rate),
        y_m=y,
        fix=fix,
        bounds=merged,
        x0=start,
    )
    full, fit, free, J, s2 = solve(prob, max_nfev)

    def modes_fn(p: PlantParams) -> list[dict]:
        return [m.as_dict() for m in _closed_loop_modes(p, ctrl, rate)]

    result = finish_result(prob, full, fit, free, J, s2, modes_fn)
    result.notes.extend(_gap_note(filled))
    return result


def _mass_damper_start(u, y, rate, fix) -> dict[str, float]:
    """Start from the run: terminal velocity v = K u/b, time constant M/b ≈ 0.2 s."""
    n = y.size
    tail = slice(int(0.8 * n), n)
    t = np.arange(n) / rate
    v_end = float(np.polyfit(t[tail], y[tail], 1)[0]) if n - int(0.8 * n) > 2 else 0.0
    u_end = float(np.mean(u[tail]))
    b_per_k = abs(u_end / v_end) if v_end != 0 and u_end != 0 else 1.0
    start = {"k_m": 1.0, "b": b_per_k, "m": 0.2 * b_per_k}
    scale = 1.0
    for k, v in fix.items():  # put the start on the fixed parameter's scale
        if start[k] > 0:
            scale = v / start[k]
    return {k: v * scale for k, v in start.items()}
