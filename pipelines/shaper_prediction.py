"""Predicted residual vibration of a shaped move on an identified model, at any tip mass.

The move is the target's profile (:func:`common.profiles.make_profile`) sampled at
the loop rate, held at its end, and filtered by the taps the target runs
(:func:`common.shapers.discretize_shaper`). Its residual vibration is the seed's
metric, :func:`pipelines.metrics.move_metrics`: the largest tip deflection past the
final position after the shaped reference has arrived (the appendix's
``max(yt(kc:end) - 1)``).

Two closed-loop simulators, both ``simulate(params, controller, tip_mass_kg, ref_m)
-> (2, n) [base, tip] [m]`` from rest at 0:

* :func:`simulate_linear`: eq. (3) with the controller, unclamped, exact (modal
  ``lsim`` of the closed loop, :func:`pipelines.sysid.sim.modal_lsim`);
* :func:`gray_box_simulator`: the flexible-nl model of ``lsctl analyze sysid`` (eq. 3
  plus Coulomb and break-away friction, the c_q·v|v| term and the back-EMF line, each
  only when ``params`` has it) with the controller's output limit and the amplifier's
  clamp, stepped by :func:`pipelines.sysid.nonlinear_sim.simulate_cl`. That kernel returns the
  base position; the tip is the base filtered by the tip's own dynamics, m_t ÿ_t =
  k_t (y_b − y_t) + b_t (ẏ_b − ẏ_t), discretised with a first-order hold on the base
  (exact for a base piecewise linear within a period; on the seed's ramp it is within
  1.1 µm of the exact linear tip, against residuals of millimetres).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache

import numpy as np
import pandas as pd
from scipy.signal import cont2discrete, lfilter

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.models import FlexibleParams, closed_loop, plant_discrete
from common.profiles import Profile, make_profile
from common.schemas import LimitsFile, MoveRequest, ShaperFile
from common.shapers import discretize_shaper
from pipelines.metrics import move_metrics
from pipelines.sysid.sim import modal_lsim

__all__ = [
    "DEFAULT_DWELL_S",
    "LINEAR_KEYS",
    "METRICS",
    "NONLINEAR_KEYS",
    "Simulator",
    "gray_box_simulator",
    "linear_params",
    "move_reference",
    "predict_residuals",
    "simulate_linear",
]

#: Parameters of eq. (3) (m_t is each load's).
LINEAR_KEYS = ("m_b", "b_b", "b_t", "k_t", "k_m")
#: The flexible-nl model's extra terms (``lsctl analyze sysid --model flexible-nl``).
NONLINEAR_KEYS = (
    "coulomb_n",
    "viscous_quadratic_n_s2_m2",
    "no_load_speed_m_s",
    "stiction_n",
    "stribeck_velocity_m_s",
)
#: Record kept after the shaped reference arrives [s] (the move request's default dwell).
DEFAULT_DWELL_S = 3.0

Simulator = Callable[[Mapping[str, float], DiscreteTF, float, np.ndarray], np.ndarray]


def linear_params(params: Mapping[str, float], tip_mass_kg: float) -> FlexibleParams:
    """Eq. (3)'s parameters at a tip mass [kg] (``m_t`` in ``params`` is ignored).

    Raises
    ------
    ValidationError
        A linear key missing, an unknown key, or a value out of range (``params``).
    """
    missing = [k for k in LINEAR_KEYS if k not in params]
    if missing:
        raise ValidationError(
            f"params needs {list(LINEAR_KEYS)}; missing {missing}", field="params"
        )
    unknown = [k for k in params if k not in (*LINEAR_KEYS, "m_t", *NONLINEAR_KEYS)]
    if unknown:
        raise ValidationError(f"params has unknown keys {unknown}", field="params")
    for key in NONLINEAR_KEYS:
        value = params.get(key, 0.0)
        if not (math.isfinite(value) and value >= 0):
            raise ValidationError(f"params.{key} = {value!r} must be >= 0", field="params")
    return FlexibleParams(m_t=float(tip_mass_kg), **{k: float(params[k]) for k in LINEAR_KEYS})


def move_reference(
    move_m: float,
    velocity_m_s: float,
    profile: str,
    *,
    accel_m_s2: float | None = None,
    jerk_m_s3: float | None = None,
) -> Profile:
    """The move's profile from 0 to ``move_m`` [m] as the target builds it (its defaults
    for acceleration [m/s²] and jerk [m/s³]); limits are not checked here."""
    if not (math.isfinite(move_m) and move_m != 0):
        raise ValidationError(f"move_m = {move_m!r} must be finite and non-zero", field="move_m")
    reach = abs(move_m) + 1.0
    limits = LimitsFile(
        name="prediction",
        travel_min_m=-reach,
        travel_max_m=reach,
        velocity_max_m_s=max(float(velocity_m_s), 1.25),
        accel_max_m_s2=max(float(accel_m_s2 or 0.0), 20.0),
    )
    request = MoveRequest(
        position_m=move_m,
        profile=profile,
        velocity_m_s=velocity_m_s,
        accel_m_s2=accel_m_s2,
        jerk_m_s3=jerk_m_s3,
    )
    return make_profile(request, 0.0, limits)


def simulate_linear(
    params: Mapping[str, float], controller: DiscreteTF, tip_mass_kg: float, ref_m: np.ndarray
) -> np.ndarray:
    """Linear, unclamped closed loop (eq. 3 with ``controller``) from rest at 0.

    Returns
    -------
    numpy.ndarray
        Shape (2, n): base and tip position [m].
    """
    p = linear_params(params, tip_mass_kg)
    cl = closed_loop(plant_discrete(p, controller.sample_rate_hz), controller)
    return modal_lsim(cl.A, cl.B, cl.C[:2], cl.D[:2], np.asarray(ref_m, dtype=float))


@lru_cache(maxsize=256)
def _tip_filter(m_t: float, b_t: float, k_t: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    num, den, _ = cont2discrete(([b_t, k_t], [m_t, b_t, k_t]), dt_s, method="foh")
    return np.ravel(num), np.asarray(den, dtype=float)


def _tip_from_base(base_m: np.ndarray, p: FlexibleParams, dt_s: float) -> np.ndarray:
    return lfilter(*_tip_filter(p.m_t, p.b_t, p.k_t, float(dt_s)), base_m)


def gray_box_simulator(
    *, controller_limit_v: float, clamp_v: float, anti_windup: bool = True
) -> Simulator:
    """The flexible-nl closed loop with the run's limits, as a :data:`Simulator`.

    Parameters
    ----------
    controller_limit_v : float
        The controller's output limit [V] (its anti-windup acts there).
    clamp_v : float
        The amplifier's clamp [V] (the deployed limits' ``output_limit_v``).
    anti_windup : bool
        The controller's anti-windup.
    """
    from pipelines.sysid.nonlinear_sim import discretise, simulate_cl

    for name, value in (("controller_limit_v", controller_limit_v), ("clamp_v", clamp_v)):
        if not (math.isfinite(value) and value > 0):
            raise ValidationError(f"{name} = {value!r} must be finite and > 0 V", field=name)

    def simulate(
        params: Mapping[str, float], controller: DiscreteTF, tip_mass_kg: float, ref_m: np.ndarray
    ) -> np.ndarray:
        p = linear_params(params, tip_mass_kg)
        nl = {k: float(params.get(k, 0.0)) for k in NONLINEAR_KEYS if k != "no_load_speed_m_s"}
        phi, gam = discretise(p.m_b, p.m_t, p.b_b, p.b_t, p.k_t, controller.dt_s)
        a = np.asarray(controller.den, dtype=float)
        b = np.asarray(controller.num, dtype=float)
        b = np.concatenate([np.zeros(a.size - b.size), b]) / a[0]
        a = a / a[0]
        ref = np.ascontiguousarray(ref_m, dtype=float)
        base = np.empty_like(ref)
        v_nl = float(params.get("no_load_speed_m_s", math.inf))
        inv_v_nl = 1.0 / v_nl if math.isfinite(v_nl) and v_nl > 0 else 0.0
        simulate_cl(
            phi, gam, ref, np.zeros(4), b, a, np.zeros(max(a.size - 1, 1)),
            float(controller_limit_v), 1.0 if anti_windup else 0.0, float(clamp_v), p.k_m,
            p.k_t, p.b_t, nl["coulomb_n"], nl["viscous_quadratic_n_s2_m2"], inv_v_nl,
            nl["stiction_n"], nl["stribeck_velocity_m_s"], base,
        )  # fmt: skip
        return np.vstack((base, _tip_from_base(base, p, controller.dt_s)))

    return simulate


#: Residual-vibration metrics: the seed's one-sided one (``move_metrics``) and the
#: largest |tip − final| after arrival (a tip that stays short of the final position,
#: as on a stage whose base stiction stops it early, reads 0 on the seed's).
METRICS = ("seed", "two-sided")


def _residuals_m(t: np.ndarray, raw: np.ndarray, ref: np.ndarray, y: np.ndarray) -> tuple:
    df = pd.DataFrame({"t_s": t, "ref_raw_m": raw, "ref_m": ref, "base_m": y[0], "tip_m": y[1]})
    m = move_metrics(df)
    if m["residual_vibration_m"] is None:
        raise ValidationError("the shaped reference had not arrived in the record", field="dwell_s")
    i0 = int(np.searchsorted(t, m["move_start_s"] + m["ref_arrival_s"] - 1e-9))
    return float(m["residual_vibration_m"]), float(np.max(np.abs(y[1][i0:] - m["final_m"])))


def predict_residuals(
    params: Mapping[str, float],
    controller: DiscreteTF,
    loads_kg: Sequence[float],
    profile: Profile,
    shaper: ShaperFile | None,
    *,
    dwell_s: float = DEFAULT_DWELL_S,
    simulate: Simulator = simulate_linear,
) -> list[tuple[float, float]]:
    """Predicted residual vibration [m] of one move at every load [kg], shaped or not.

    Parameters
    ----------
    params : mapping
        The model (:data:`LINEAR_KEYS`, optionally :data:`NONLINEAR_KEYS`).
    controller : DiscreteTF
        At the loop rate.
    loads_kg : sequence of float
        Tip masses [kg].
    profile : Profile
        The unshaped move (:func:`move_reference`).
    shaper : ShaperFile or None
        None: the unshaped move.
    dwell_s : float
        Record kept after the shaped reference arrives [s].
    simulate : Simulator
        The closed loop.

    Returns
    -------
    list of (float, float)
        Per load, the residual by each of :data:`METRICS` [m]: the seed's (largest
        tip deflection past the final position after the shaped reference has
        arrived) and the two-sided one.
    """
    rate = controller.sample_rate_hz
    raw = profile.sample(rate)
    taps = None if shaper is None else discretize_shaper(shaper, rate)
    extra = math.ceil((dwell_s + (0.0 if taps is None else taps.duration_s)) * rate)
    raw = np.concatenate((raw, np.full(extra, raw[-1])))
    ref = raw if taps is None else lfilter(taps.to_fir(), [1.0], raw)
    t = np.arange(raw.size) / rate
    return [_residuals_m(t, raw, ref, simulate(params, controller, m, ref)) for m in loads_kg]
