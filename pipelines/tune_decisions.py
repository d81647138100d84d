"""The pure decisions of ``lsctl tune``: what it concludes from what it measured.

``host.tune`` runs the procedure (moves through the host); everything it
decides from data is here, testable offline:

- :func:`check_not_clipped`: a free response whose accelerometer reached its
  range is refused;
- :func:`rigid_modes`: the step test's mass–damper closed with the controller
  gives the rigid-body closed-loop mode(s);
- :func:`seed_shaper`: the seed's ZV at the first measured mode ⊗ ZVD at the
  last (or the pipeline's choice by insensitivity and duration);
- :func:`cover_rigid_modes`: a ZV for each rigid-body mode the shaper leaves
  above a tolerance;
- :func:`design_mode`: which decay regime of a free response the shaper is
  designed for (:func:`pipelines.free_response.design_regime`) as one record;
- :func:`spring_from_modes`: the spring (k_t, b_t) that puts the step test's
  base, closed with the controller, at the measured closed-loop tip modes; with
  it the step test's model becomes a flexible one for predicting moves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from common.errors import ValidationError
from common.schemas import ModeSpec, ShaperFile

__all__ = [
    "check_model_modes",
    "check_not_clipped",
    "compare_to_truth",
    "cover_rigid_modes",
    "describe_regime",
    "design_mode",
    "rigid_modes",
    "seed_shaper",
    "sim_truth",
    "spring_from_modes",
]


def check_not_clipped(df: Any, meta: dict[str, Any], tip_mass_kg: float, pluck_m: float) -> None:
    """Refuse a free response whose accelerometer reached its A/D range.

    Clipped peaks would bias the log decrement (a flat top reads as less decay).
    The range is the run's plant file's ``sim.accelerometer.range_v`` (the
    simulated stage's defaults when the file has no ``sim`` section and the run
    is the sim driver's; otherwise unknown, and nothing is checked).

    Parameters
    ----------
    df : pandas.DataFrame
        The run's samples (``accel_v`` [V]).
    meta : dict
        The run's metadata (``plant``: the plant YAML text).
    tip_mass_kg, pluck_m : float
        For the message: the tip mass [kg] and the pluck [m] of the response.

    Raises
    ------
    ValidationError
        ``pluck_m``: the reading reached ±range_v.
    """
    from common.schemas import SimParams, load_document

    if "accel_v" not in df.columns or not meta.get("plant"):
        return
    try:
        plant = load_document(meta["plant"], expected_kind="plant")
    except ValidationError:
        return  # a run without a readable plant: nothing to check against
    sim = plant.sim
    if sim is None:
        if meta.get("driver") != "sim":
            return
        sim = SimParams()
    range_v = sim.accelerometer.range_v
    peak_v = float(df["accel_v"].abs().max())
    if peak_v >= 0.999 * range_v:
        raise ValidationError(
            f"the free response at m_t {tip_mass_kg:.3f} kg reached the accelerometer's "
            f"±{range_v:g} V range ({peak_v:.3f} V): the pluck of {pluck_m:g} m is too "
            "large for this stage; give a smaller one (--pluck)",
            field="pluck_m",
        )


def describe_regime(regime: dict[str, Any]) -> str:
    """``"name: f_d X Hz, zeta Y"`` of a decay regime (n/a where unknown)."""
    f_hz, zeta = regime.get("damped_freq_hz"), regime.get("zeta")
    f_txt = f"{f_hz:.3f} Hz" if f_hz is not None else "n/a"
    z_txt = f"{zeta:.4f}" if zeta is not None else "n/a"
    return f"{regime.get('name', '?')}: f_d {f_txt}, zeta {z_txt}"


def design_mode(
    result: dict[str, Any], which: str, tip_mass_kg: float, run_id: str
) -> dict[str, Any]:
    """The mode a free response contributes to the shaper design, as tune reports it.

    Parameters
    ----------
    result : dict
        :func:`pipelines.free_response.analyze_free_response`'s result.
    which : {"first", "primary"}
        The decay regime (:func:`pipelines.free_response.design_regime`).
    tip_mass_kg : float
    run_id : str

    Returns
    -------
    dict
        ``tip_mass_kg``, ``damped_freq_hz`` [Hz], ``zeta``, ``regime``, ``run_id``,
        ``regimes`` (every regime found: name, f_d, ζ, cycles).
    """
    from pipelines.free_response import design_regime

    regime = design_regime(result, which)
    return {
        "tip_mass_kg": tip_mass_kg,
        "damped_freq_hz": regime["damped_freq_hz"],
        "zeta": regime["zeta"],
        "regime": regime["name"],
        "run_id": run_id,
        "regimes": [
            {k: r.get(k) for k in ("name", "damped_freq_hz", "zeta", "n_cycles")}
            for r in result.get("regimes", [])
        ],
    }


def seed_shaper(
    modes: Sequence[dict[str, Any]], name: str, method: str = "seed"
) -> tuple[ShaperFile, str]:
    """The shaper for the measured modes, and why.

    Parameters
    ----------
    modes : sequence of dict
        ``damped_freq_hz`` [Hz], ``zeta``, ``tip_mass_kg`` [kg]; unloaded first.
    name : str
        The shaper's registry name.
    method : {"seed", "insensitivity"}
        ``seed``: ZV at the first mode ⊗ ZVD at the last (the seed's choice);
        ``insensitivity``: :func:`pipelines.design_shaper.design_shaper_from_modes`
        chooses by insensitivity and duration.
    """
    first, last = modes[0], modes[-1]
    if method == "seed":
        specs = [ModeSpec(method="zv", damped_freq_hz=first["damped_freq_hz"], zeta=first["zeta"])]
        why = (
            f"ZV at the unloaded mode ({first['damped_freq_hz']:.3f} Hz, zeta "
            f"{first['zeta']:.4f}): well known and not expected to change"
        )
        if len(modes) > 1:
            specs.append(
                ModeSpec(method="zvd", damped_freq_hz=last["damped_freq_hz"], zeta=last["zeta"])
            )
            why += (
                f"; ZVD at the loaded mode ({last['damped_freq_hz']:.3f} Hz, zeta "
                f"{last['zeta']:.4f}) for robustness to the tip load (the seed's choice)"
            )
        return ShaperFile(name=name, modes=specs, description=why), why
    if method == "insensitivity":
        from pipelines.design_shaper import design_shaper_from_modes

        design = design_shaper_from_modes(
            [[{"damped_freq_hz": m["damped_freq_hz"], "zeta": m["zeta"]}] for m in modes],
            name=name,
            sources=[f"m_t {m['tip_mass_kg']:.3f} kg" for m in modes],
        )
        return design.shaper, design.explanation
    raise ValidationError(f"method {method!r} is not 'seed' or 'insensitivity'", field="method")


def rigid_modes(mass_damper: dict[str, float], controller: dict[str, Any]) -> list[dict]:
    """Oscillatory modes of the mass–damper ``{m, b, k_m}`` closed with ``controller``.

    Parameters
    ----------
    mass_damper : dict
        ``m`` [kg], ``b`` [N·s/m], ``k_m`` [N/V] (eq. (1) of the seed).
    controller : dict
        A controller document (``kind: controller``).

    Returns
    -------
    list of dict
        ``{"freq_hz", "damped_freq_hz", "zeta"}`` per decaying oscillatory mode.
    """
    from common.models import MassDamperParams
    from common.models.closed_loop import closed_loop_modes
    from common.schemas import parse_document

    params = MassDamperParams(m=mass_damper["m"], b=mass_damper["b"], k_m=mass_damper["k_m"])
    ctrl = parse_document(controller, expected_kind="controller")
    return [m.as_dict() for m in closed_loop_modes(params, ctrl).modes if 0.0 < m.zeta < 1.0]


def cover_rigid_modes(
    shaper: ShaperFile, rigid: Sequence[dict], v_tol: float
) -> tuple[ShaperFile, str]:
    """Add a ZV for each rigid-body mode ``shaper`` leaves above ``v_tol``.

    Parameters
    ----------
    shaper : ShaperFile
        The shaper designed for the tip modes.
    rigid : sequence of dict
        :func:`rigid_modes`' modes (``freq_hz`` [Hz], ``damped_freq_hz`` [Hz], ``zeta``).
    v_tol : float
        Tolerable residual vibration [-].

    Returns
    -------
    (ShaperFile, str)
        The shaper (unchanged when every mode is covered) and what was decided, for
        the explanation.
    """
    from common.shapers import design_shaper
    from common.shapers.sensitivity import residual_vibration

    seq = design_shaper(shaper)
    specs, notes = list(shaper.modes), []
    for m in rigid:
        v = float(residual_vibration(seq, m["freq_hz"], m["zeta"]))
        where = f"rigid-body mode ({m['damped_freq_hz']:.3f} Hz, zeta {m['zeta']:.3f})"
        if v > v_tol:
            specs.append(ModeSpec(method="zv", damped_freq_hz=m["damped_freq_hz"], zeta=m["zeta"]))
            notes.append(f"ZV at the closed-loop {where}, where the rest left {100 * v:.0f} %")
        else:
            notes.append(f"the closed-loop {where} is covered ({100 * v:.1f} % left)")
    if len(specs) == len(shaper.modes):
        return shaper, "; ".join(notes)
    why = "; ".join(filter(None, [shaper.description, *notes]))
    return ShaperFile(name=shaper.name, modes=specs, description=why), "; ".join(notes)


def _flexible_modes(
    base_kg: float, b: float, k_m: float, tip_kg: float, k_t: float, b_t: float, controller
) -> list:
    from common.models import FlexibleParams
    from common.models.closed_loop import closed_loop_modes

    params = FlexibleParams(m_b=base_kg, m_t=tip_kg, b_b=b, b_t=b_t, k_t=k_t, k_m=k_m)
    return [m for m in closed_loop_modes(params, controller).modes if 0.0 < m.zeta < 1.0]


def _tip_mode(found: Sequence[Any], k_t: float, m_t: float) -> Any:
    """The tip's closed-loop mode: the one nearest the base-held √(k_t/m_t)."""
    f_held = math.sqrt(k_t / m_t) / (2.0 * math.pi)
    return min(found, key=lambda m: abs(m.freq_hz - f_held))


def spring_from_modes(
    mass_damper: dict[str, float],
    step_tip_mass_kg: float,
    modes: Sequence[dict[str, Any]],
    controller: dict[str, Any],
    iterations: int = 30,
) -> dict[str, float]:
    """The spring that gives the step test's base, closed with ``controller``, the first
    measured closed-loop tip mode.

    The free responses measure the tip's mode with the controller holding the
    base: close to the base-held spring–mass √(k_t/m_t), shifted by the loop.
    Starting there, k_t is corrected by the squared ratio of measured to modelled
    damped frequency of the tip's closed-loop mode (the one nearest the base-held
    √(k_t/m_t); the rigid-body mode may lie nearer the measured one) and b_t by the
    ratio of the damping ratios, until they agree. The first (unloaded) mode is
    used: with the heavier loads the tip's mode approaches the rigid-body one and
    the two mix (on Table 2 with the seed's PD at 2.599 kg both have ζ ≈ 0.17),
    so which one is the tip's is ambiguous.

    Parameters
    ----------
    mass_damper : dict
        The step test's ``m`` [kg], ``b`` [N·s/m], ``k_m`` [N/V].
    step_tip_mass_kg : float
        The tip mass during the step test [kg] (``m`` includes it).
    modes : sequence of dict
        Measured ``tip_mass_kg``, ``damped_freq_hz``, ``zeta``; unloaded first.
    controller : dict
        The controller document the modes were measured with.

    Returns
    -------
    dict
        ``k_t_n_m``, ``b_t_n_s_m`` and ``base_kg``.
    """
    from common.schemas import parse_document

    ctrl = parse_document(controller, expected_kind="controller")
    base = float(mass_damper["m"]) - float(step_tip_mass_kg)
    b, k_m = float(mass_damper["b"]), float(mass_damper["k_m"])
    mode = modes[0]
    m_t, f_d, zeta = float(mode["tip_mass_kg"]), float(mode["damped_freq_hz"]), mode["zeta"]
    zeta = float(zeta) if zeta is not None and math.isfinite(zeta) else 0.01
    w_n = 2.0 * math.pi * f_d / math.sqrt(max(1.0 - zeta * zeta, 1e-6))
    k_t = m_t * w_n * w_n
    b_t = 2.0 * zeta * math.sqrt(k_t * m_t)
    for _ in range(iterations):
        found = _flexible_modes(base, b, k_m, m_t, k_t, b_t, ctrl)
        if not found:
            break
        near = _tip_mode(found, k_t, m_t)
        k_t *= (f_d / near.damped_freq_hz) ** 2
        if near.zeta > 0:
            b_t = max(0.0, b_t * zeta / near.zeta)
    return {"k_t_n_m": float(k_t), "b_t_n_s_m": float(b_t), "base_kg": base}


#: Identified parameter -> where the simulator keeps its true value (``sim`` section).
_TRUTH_KEYS = {
    "coulomb_n": ("friction", "coulomb_n"),
    "viscous_quadratic_n_s2_m2": ("friction", "viscous_quadratic_n_s2_m2"),
    "no_load_speed_m_s": ("amplifier", "no_load_speed_m_s"),
}


def sim_truth(plant_text: str | None, driver: str | None = None) -> dict[str, float] | None:
    """The simulated stage's true parameters from a run's plant file (its ``sim`` section).

    ``m_b, b_b, b_t, k_t, k_m`` (``params`` overridden by ``sim.true_params``),
    ``m_t`` (``sim.tip_mass_kg``, unloaded), and the friction and amplifier terms
    a gray-box fit estimates. None when the run is not a simulated stage's (no
    ``sim`` section and not the sim driver's) or the plant is not flexible.
    """
    from common.schemas import SimParams, load_document

    if not plant_text:
        return None
    try:
        plant = load_document(plant_text, expected_kind="plant")
    except ValidationError:
        return None
    if plant.model != "flexible-two-mass":
        return None
    sim = plant.sim
    if sim is None:
        if driver != "sim":
            return None
        sim = SimParams()
    truth = {k: float(v) for k, v in plant.params.items()}
    truth.update({k: float(v) for k, v in sim.true_params.items()})
    truth["m_t"] = float(sim.tip_mass_kg or plant.params["m_t"])
    for key, (section, name) in _TRUTH_KEYS.items():
        value = getattr(getattr(sim, section), name)
        if value is not None:
            truth[key] = float(value)
    return truth


def compare_to_truth(
    params: dict[str, float], truth: dict[str, float] | None, tip_mass_kg: float | None = None
) -> dict[str, dict[str, float]]:
    """Each estimate beside the simulator's truth, with the error [%].

    Parameters
    ----------
    params : dict
        Estimated parameters (the fit's keys).
    truth : dict or None
        :func:`sim_truth`'s result; None gives an empty comparison.
    tip_mass_kg : float, optional
        The run's tip mass [kg], the truth of an estimated ``m_t``.

    Returns
    -------
    dict
        ``name -> {"estimate", "truth", "error_pct"}`` for every parameter with a truth.
    """
    if not truth:
        return {}
    known = dict(truth)
    if tip_mass_kg is not None:
        known["m_t"] = float(tip_mass_kg)
    out = {}
    for name, value in params.items():
        true = known.get(name)
        if true is None or not math.isfinite(float(value)):
            continue
        err = 100.0 * (float(value) - true) / true if true else math.nan
        out[name] = {"estimate": float(value), "truth": true, "error_pct": err}
    return out


def _held_damped_hz(k_t: float, b_t: float, m_t: float) -> float:
    """Damped frequency of the tip on its spring with the base held [Hz] (0: overdamped)."""
    w_n = math.sqrt(k_t / m_t)
    zeta = b_t / (2.0 * math.sqrt(k_t * m_t))
    return w_n * math.sqrt(max(1.0 - zeta * zeta, 0.0)) / (2.0 * math.pi)


def check_model_modes(
    params: dict[str, float],
    modes: Sequence[dict[str, Any]],
    controller: dict[str, Any],
    rel_tol: float = 0.15,
) -> tuple[bool, list[dict[str, Any]]]:
    """Whether an identified flexible model has the measured tip modes.

    Each free response is checked on what it measures:

    - its first (base-moving) regime lies between the model's closed-loop tip
      mode (``controller`` at the response's tip mass; the base free to swing on
      the controller's stiffness) and the model's base-held mode √(k_t/m_t − …):
      track friction holds the base for part of each cycle, and at a heavy load the
      tip mode mixes with the rigid-body one (on the seed's stage at 2.599 kg the
      model's closed-loop tip mode is 1.58 Hz, the base-held one 1.88 Hz and the
      measured regime 1.877 Hz), so the measured frequency must fall inside
      that interval widened by ``rel_tol``;
    - its base-stopped regime, when it has one (``regimes``), is the base-held
      mode itself, within ``rel_tol``.

    A fit that does not agree (a spring rate far off, traded against the masses:
    before the k_t fix of ``pipelines.sysid.nonlinear_start`` tune's fits landed
    at +274 % to +22554 % or −97 %) is not used to predict moves or to choose a
    shaper.

    Returns
    -------
    (bool, list of dict)
        Whether every mode agrees, and per mode ``tip_mass_kg``, ``measured_hz``,
        ``model_hz`` (the closed-loop tip mode; None when the model has none),
        ``held_hz`` (the base-held mode), ``base_stopped_hz`` (measured, or None),
        ``error_pct`` (of the measured first regime against the nearer end of the
        interval: 0 inside it) and ``held_error_pct`` (base-stopped against
        base-held, or None).
    """
    from common.schemas import parse_document

    ctrl = parse_document(controller, expected_kind="controller")
    k_t, b_t = float(params["k_t"]), float(params.get("b_t", 0.0))
    rows, ok = [], True
    for mode in modes:
        m_t, f_meas = float(mode["tip_mass_kg"]), float(mode["damped_freq_hz"])
        f_held = _held_damped_hz(k_t, b_t, m_t)
        stopped = next(
            (r for r in mode.get("regimes") or [] if r.get("name") == "base_stopped"), None
        )
        f_stop = (
            float(stopped["damped_freq_hz"]) if stopped and stopped.get("damped_freq_hz") else None
        )
        try:
            found = _flexible_modes(
                float(params["m_b"]), float(params["b_b"]), float(params["k_m"]),
                m_t, k_t, b_t, ctrl,
            )  # fmt: skip
        except (ValidationError, ValueError, KeyError):
            found = []
        f_cl = _tip_mode(found, k_t, m_t).damped_freq_hz if found else None
        lo, hi = min(f_held, f_cl or f_held), max(f_held, f_cl or f_held)
        nearest = min(max(f_meas, lo), hi)
        err = 100.0 * (nearest - f_meas) / f_meas
        held_err = 100.0 * (f_held - f_stop) / f_stop if f_stop else None
        agree = (
            f_cl is not None
            and lo * (1.0 - rel_tol) <= f_meas <= hi * (1.0 + rel_tol)
            and (held_err is None or abs(held_err) <= 100.0 * rel_tol)
        )
        ok = ok and agree
        rows.append({"tip_mass_kg": m_t, "measured_hz": f_meas, "model_hz": f_cl,
                     "held_hz": f_held, "base_stopped_hz": f_stop, "error_pct": err,
                     "held_error_pct": held_err, "agrees": agree})  # fmt: skip
    return ok, rows
