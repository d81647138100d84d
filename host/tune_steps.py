"""The steps of ``lsctl tune`` (:func:`host.tune.tune` runs them in order).

Each step makes its moves through a :class:`host.tune_session.TuneSession` and
checks every move first with the session's :class:`~host.tune_session.MoveGuard`
(nothing is started that the model predicts will trip); what it concludes from
the data is :mod:`pipelines.tune_decisions`' and :mod:`pipelines.move_feasibility`'.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from common.errors import LimitError, LsctlError, StateError
from common.schemas import ShaperFile
from host.tune_session import MoveGuard, TuneSession
from pipelines.move_feasibility import (
    LoopController,
    StageModel,
    fastest_feasible_velocity,
    move_reference,
    predict_move,
    predict_open_loop_step,
    predict_pluck,
)

__all__ = [
    "add_spring_model",
    "choose_velocity",
    "compare_choice",
    "design_and_deploy",
    "design_shaper",
    "identify",
    "load_results",
    "measure_modes",
    "plant_file_model",
    "step_test",
    "verify",
]

#: Kept between an open-loop step's bound and the travel limits [m] (it coasts past).
_STEP_MARGIN_M = 0.1
#: Shortest open-loop step worth fitting [m].
_STEP_MIN_DISTANCE_M = 0.05
#: Lowest open-loop step voltage tune lowers the step to [V].
_STEP_MIN_VOLTAGE_V = 0.5
#: Before the step test the only model is the plant file's (Table 2 on a new stage);
#: the step is checked with its force per volt multiplied by this, so a stage up to
#: that much stronger than the file says still does not trip.
PRIOR_FORCE_FACTOR = 2.0
#: Speed of a positioning move [m/s].
_POSITIONING_M_S = 0.25
#: A flexible fit is used for predicting moves only when it fits this well (nrmse).
_FIT_NRMSE_MAX = 0.05


def _prior_model(s: TuneSession) -> tuple[StageModel, dict[str, float]]:
    """The plant file's model (the host's Table 2 unless it knows the target's plant)."""
    from host.deploy import SEED_PLANT

    params = dict(SEED_PLANT.params)
    model = StageModel(
        params["m_b"],
        params["b_b"],
        params["k_m"] * PRIOR_FORCE_FACTOR,
        source=f"the plant file's model (Table 2, force per volt x{PRIOR_FORCE_FACTOR:g})",
    )
    return model, params


def plant_file_model() -> StageModel:
    """The plant file's rigid model as it stands (Table 2 on a new stage): what moves are
    predicted on when there is no step test."""
    from host.deploy import SEED_PLANT

    p = SEED_PLANT.params
    return StageModel(p["m_b"], p["b_b"], p["k_m"], source="the plant file's model (Table 2)")


# --------------------------------------------------------------------------- step test


def step_test(s: TuneSession, guard: MoveGuard) -> dict[str, Any]:
    """Open-loop voltage step, then the mass–damper fit of eq. (1) (the seed's Table 1).

    The step goes the way there is more room within the travel limits and is
    predicted first on the plant file's model; a voltage predicted to trip is
    lowered (bisection) and the report says so.
    """
    from pipelines.io import load_run
    from pipelines.sysid.runs import identify_run

    cfg = s.cfg
    here = s.position_m()
    limits = guard.limits
    # the way there is more room; the base coasts past the bound while the controller
    # brakes it (16 mm after 2 V on the seed's stage, 55 mm after 10 V): keep a margin
    room_up = limits.travel_max_m - here - _STEP_MARGIN_M
    room_down = here - limits.travel_min_m - _STEP_MARGIN_M
    sign = 1.0 if room_up >= room_down else -1.0
    distance = min(cfg.step_distance_m, max(room_up, room_down))
    if distance < _STEP_MIN_DISTANCE_M:
        raise StateError(
            f"no room for the open-loop step at {here:.3f} m within travel "
            f"[{limits.travel_min_m:g}, {limits.travel_max_m:g}] m (a margin of "
            f"{_STEP_MARGIN_M:g} m each side): move the stage, or skip the step (--no-step)",
            field="step_distance_m",
        )
    prior, _ = _prior_model(s)
    tip = cfg.mode_loads_kg[0]

    def peaks(volts: float):
        return [
            predict_open_loop_step(
                prior, tip, guard.controller, start_m=here, voltage_v=sign * volts,
                duration_s=cfg.step_s, distance_m=sign * distance,
            )
        ]  # fmt: skip

    volts = fastest_feasible_velocity(
        lambda v: not guard.violations(peaks(v)),
        cfg.step_voltage_v,
        velocity_min_m_s=_STEP_MIN_VOLTAGE_V,
        resolution_m_s=0.05,
    )
    if volts is None:
        viol = guard.violations(peaks(_STEP_MIN_VOLTAGE_V))
        guard.record("open-loop step", peaks(_STEP_MIN_VOLTAGE_V), viol)
        raise LimitError(
            f"open-loop step not started: even {_STEP_MIN_VOLTAGE_V:g} V is "
            + "; ".join(v.message() for v in viol)
            + " (skip the step: --no-step)",
            field="step_voltage_v",
        )
    predicted = peaks(volts)
    note = "" if volts == cfg.step_voltage_v else f" (lowered from {cfg.step_voltage_v:g} V)"
    guard.record("open-loop step", predicted, [], voltage_v=sign * volts)
    bound = here + sign * distance
    s.say(
        f"open-loop step: {sign * volts:+g} V{note} for up to {cfg.step_s:g} s (ends at "
        f"{bound:.3f} m); predicted on {prior.source}: peak speed "
        f"{predicted[0].peak_speed_m_s:.2f} m/s"
    )
    rec = s.move(
        "open-loop step",
        bound,
        profile="step",
        step={"voltage_v": sign * volts, "duration_s": cfg.step_s},
        dwell_s=1.0,
        tip_mass_kg=tip,
        shaper=None,
    )
    df, meta, events = load_run(rec["path"])
    s.learn(meta)
    guard.update_ratings(s.plant_text, cfg.encoder_max_speed_m_s, cfg.no_load_speed_m_s)
    measured_speed = _peak_speed_m_s(df)
    back = s.nearest_end_m(here, cfg.distance_m, guard.limits)
    s.say(f"  measured peak speed {measured_speed:.2f} m/s; back to {back:.3f} m")
    position(s, guard, "return after the step", back, [prior])
    ends = events[events["type"] == "step_end"] if "type" in events else events.iloc[:0]
    step_s = float(ends["step_s"].iloc[0]) if len(ends) else cfg.step_s
    mass_kg, mass_source = _moving_mass_kg(meta)
    try:
        result, info = identify_run(
            rec["path"], "mass-damper", fix={"m": mass_kg}, t_max_s=step_s - 1e-3
        )
    except LsctlError as err:
        s.say(f"  mass-damper fit failed: {err.message}")
        return {"error": err.message, "run_id": rec["run_id"]}
    p = result.params
    out = {
        **result.as_dict(),
        "run_id": rec["run_id"],
        **info,
        "voltage_v": sign * volts,
        "step_s": step_s,
        "tip_mass_kg": tip,
        "mass_source": mass_source,
        "measured_peak_speed_m_s": measured_speed,
        "predicted_peak_speed_m_s": predicted[0].peak_speed_m_s,
        "time_constant_s": p["m"] / p["b"],
        "speed_per_volt_m_s_v": p["k_m"] / p["b"],
    }
    s.say(
        f"  M {p['m']:.2f} kg (fixed: {mass_source}), b {p['b']:.1f} N·s/m, "
        f"K_m {p['k_m']:.2f} N/V: time constant {out['time_constant_s']:.3f} s, "
        f"{out['speed_per_volt_m_s_v']:.3f} m/s per V (nrmse {100 * result.fit['nrmse']:.2f} %)"
    )
    guard.models = [StageModel.from_mass_damper(p, tip, source="the step test's mass-damper")]
    return out


def position(
    s: TuneSession, guard: MoveGuard, label: str, goal_m: float, models=None
) -> dict[str, Any]:
    """A slow positioning ramp (0.25 m/s), checked like every move."""
    here = s.position_m()
    ref = move_reference(here, goal_m, velocity_m_s=_POSITIONING_M_S, settle_s=0.5)
    peaks = _move_peaks(guard, s.cfg.mode_loads_kg[0], ref, models)
    guard.admit(
        label,
        peaks,
        what=f"{label} ({here:.3f} -> {goal_m:.3f} m)",
        field="position_m",
        velocity_m_s=_POSITIONING_M_S,
    )
    return s.move(label, goal_m, profile="ramp", velocity_m_s=_POSITIONING_M_S, dwell_s=0.5)


def _peak_speed_m_s(df: Any) -> float:
    """Largest |Δbase/Δt| of a run [m/s] (what the target's velocity check sees)."""
    import numpy as np

    t, y = df["t_s"].to_numpy(), df["base_m"].to_numpy()
    if t.size < 2:
        return 0.0
    return float(np.nanmax(np.abs(np.diff(y) / np.diff(t))))


def _moving_mass_kg(meta: dict[str, Any]) -> tuple[float, str]:
    """The moving mass [kg] the mass–damper fit is scaled by, and where it came from:
    the run's plant file (m_b + the run's tip mass, or a mass–damper's m)."""
    from common.schemas import load_document

    plant = load_document(meta["plant"], expected_kind="plant")
    params = plant.params
    if "m" in params:
        return float(params["m"]), f"the plant file's m ({plant.name})"
    tip = float(meta.get("tip_mass_kg") or params["m_t"])
    return float(params["m_b"]) + tip, f"the plant file's m_b + the tip's {tip:g} kg"


# --------------------------------------------------------------------------- controller


def design_and_deploy(
    s: TuneSession, guard: MoveGuard, preliminary: dict[str, Any] | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``--controller design``: a controller placed on the step test's model, deployed."""
    from pipelines.controller_choice import design_for_moves

    cfg = s.cfg
    if not preliminary or "m" not in preliminary.get("params", {}):
        raise StateError(
            "controller design needs the step test's mass-damper model, and its fit failed: "
            f"{(preliminary or {}).get('error', 'no step test')}",
            field="controller_mode",
        )
    choice = design_for_moves(
        preliminary["params"],
        preliminary["tip_mass_kg"],
        cfg.verify_loads_kg,
        distance_m=cfg.distance_m,
        velocity_m_s=cfg.velocity_m_s,
        profile=cfg.profile,
        limits=guard.limits,
        margins=guard.margins,
        form=cfg.design_form,
        zeta=cfg.design_zeta,
        output_limit_v=float(cfg.controller.get("output_limit_v", 10.0)),
        name=f"tuned-{cfg.design_form}",
    )
    info = {"mode": "design", **choice.as_dict()}
    cl = choice.summary.get("closed_loop") or {}
    mg = choice.summary.get("margins") or {}
    s.say(f"controller {choice.controller['name']}: {choice.why}")
    s.say(
        f"  closed-loop modes {[round(m['damped_freq_hz'], 3) for m in cl.get('modes', [])]} Hz; "
        f"margins {_margins_text(mg)}; predicted peak command {info['peak_command_v']:.1f} V, "
        f"peak speed {info['peak_speed_m_s']:.2f} m/s"
    )
    s.client.upload("controller", choice.controller)
    s.client.deploy(s.target, controller=choice.controller["name"], clear_shaper=True)
    guard.controller = LoopController.from_document(choice.controller)
    return choice.controller, info


def _margins_text(mg: dict[str, Any]) -> str:
    gm, pm = mg.get("gain_margin_db"), mg.get("phase_margin_deg")
    parts = []
    if gm is not None:
        parts.append(f"gain {gm:.1f} dB")
    if pm is not None:
        parts.append(f"phase {pm:.0f} deg")
    return ", ".join(parts) or "n/a"


# --------------------------------------------------------------------------- modes


def measure_modes(s: TuneSession, guard: MoveGuard) -> list[dict[str, Any]]:
    """Free responses at each ``mode_loads_kg``: f_d, ζ per load (each pluck checked)."""
    from host.deploy import SEED_PLANT
    from pipelines.free_response import analyze_free_response
    from pipelines.io import load_run
    from pipelines.tune_decisions import check_not_clipped, describe_regime, design_mode

    cfg = s.cfg
    prior = SEED_PLANT.params
    rigid = guard.models[0] if guard.models else _prior_model(s)[0]
    spring = rigid.with_spring(
        prior["k_t"], prior["b_t"], source=f"{rigid.source} with the plant file's spring"
    )
    modes = []
    for mass in cfg.mode_loads_kg:
        here = s.position_m()
        label = f"free-response m_t={mass:.3f}"
        peaks = [
            predict_pluck(spring, mass, guard.controller, at_m=here, pluck_m=cfg.pluck_m,
                          duration_s=cfg.free_response_s)
        ]  # fmt: skip
        guard.admit(label, peaks, what=label, field="pluck_m",
                    hint=" (give a smaller --pluck)", pluck_m=cfg.pluck_m)  # fmt: skip
        s.say(f"free response, tip mass {mass:.3f} kg (pluck {cfg.pluck_m * 1e3:.0f} mm)")
        rec = s.move(
            label,
            here,
            profile="hold",
            dwell_s=cfg.free_response_s,
            tip_mass_kg=mass,
            tip_offset_m=cfg.pluck_m,
            shaper=None,
        )
        df, meta, _events = load_run(rec["path"])
        s.learn(meta)
        check_not_clipped(df, meta, mass, cfg.pluck_m)
        result = analyze_free_response(df)
        mode = design_mode(result, cfg.mode_regime, mass, rec["run_id"])
        s.free_response_runs.append(rec["run_id"])
        modes.append(mode)
        described = "; ".join(describe_regime(r) for r in result["regimes"])
        s.say(f"  {described} -> design for {mode['regime']}")
    return modes


def add_spring_model(
    s: TuneSession,
    guard: MoveGuard,
    preliminary: dict[str, Any] | None,
    modes: list[dict[str, Any]],
    controller: dict[str, Any],
) -> None:
    """The step test's base with the spring that matches the measured modes, added to the
    models moves are predicted on."""
    from pipelines.tune_decisions import spring_from_modes

    if not preliminary or "m" not in preliminary.get("params", {}) or not guard.models:
        return
    spring = spring_from_modes(preliminary["params"], preliminary["tip_mass_kg"], modes, controller)
    model = guard.models[0].with_spring(
        spring["k_t_n_m"], spring["b_t_n_s_m"],
        source="the step test's base with the free responses' spring",
    )  # fmt: skip
    guard.models = [guard.models[0], model]
    s.say(
        f"flexible model for prediction: the step test's base with k_t "
        f"{spring['k_t_n_m']:.0f} N/m, b_t {spring['b_t_n_s_m']:.2f} N·s/m (from the modes)"
    )


# --------------------------------------------------------------------------- moves


def _move_peaks(guard: MoveGuard, mass: float, ref, models=None):
    return guard.predict(lambda m: predict_move([m], mass, guard.controller, ref)[0], models)


def choose_velocity(s: TuneSession, guard: MoveGuard) -> dict[str, Any]:
    """The verification moves' velocity: the requested one if every load's unshaped move
    is predicted inside the limits, else the fastest feasible (``velocity_auto``) or a
    refusal naming the limit, the predicted value and the feasible velocity."""
    cfg = s.cfg
    d = cfg.distance_m

    def violations(v: float) -> list:
        out = []
        for mass in cfg.verify_loads_kg:
            ref = move_reference(0.0, d, profile=cfg.profile, velocity_m_s=v)
            # travel is checked move by move (where each goes); here speed and error
            out += [x for x in guard.violations(_move_peaks(guard, mass, ref))
                    if "position" not in x.limit]  # fmt: skip
        return out

    asked = cfg.velocity_m_s
    found = violations(asked)
    info: dict[str, Any] = {
        "distance_m": d, "profile": cfg.profile, "velocity_requested_m_s": asked,
        "velocity_auto": cfg.velocity_auto,
    }  # fmt: skip
    s.velocity_m_s = asked
    if not found:
        s.say(f"verification moves: {d:g} m {cfg.profile} at {asked:g} m/s, predicted feasible")
        return {**info, "velocity_m_s": asked, "replaced": False, "why": "predicted feasible"}
    feasible = fastest_feasible_velocity(lambda v: not violations(v), asked)
    why = "; ".join(v.message() for v in found[:3])
    if feasible is None:
        raise LimitError(
            f"no verification move of {d:g} m ({cfg.profile}) is feasible even at 0.02 m/s: {why}",
            field="velocity_m_s",
        )
    if not cfg.velocity_auto:
        raise LimitError(
            f"the verification move of {d:g} m at {asked:g} m/s ({cfg.profile}) is not "
            f"started: {why}; the fastest feasible velocity is {feasible:.3f} m/s "
            "(give --velocity auto or a lower --velocity)",
            field="velocity_m_s",
        )
    s.velocity_m_s = feasible
    s.say(
        f"verification moves: {asked:g} m/s is predicted to trip ({why}); replaced by the "
        f"fastest feasible, {feasible:.3f} m/s ({d:g} m {cfg.profile})"
    )
    return {
        **info,
        "velocity_m_s": feasible,
        "replaced": True,
        "why": f"{asked:g} m/s predicted to trip: {why}",
    }


def _vibration(metrics: dict[str, Any] | None) -> tuple[float, str]:
    """Residual vibration [m] of a move: ground truth when the run has it."""
    metrics = metrics or {}
    if metrics.get("residual_vibration_m") is not None:
        return float(metrics["residual_vibration_m"]), "ground truth"
    if metrics.get("residual_vibration_accel_m") is not None:
        return float(metrics["residual_vibration_accel_m"]), "accelerometer"
    raise LsctlError("the move's run has no residual-vibration metric (no tip_m nor accel_v)")


def verify(
    s: TuneSession, guard: MoveGuard, moves: dict[str, Any], shaper: ShaperFile | None
) -> list[dict[str, Any]]:
    """One verification move per load (unshaped, or with ``shaper``), each checked first."""
    cfg = s.cfg
    velocity = moves["velocity_m_s"]
    here = s.position_m()
    end = s.nearest_end_m(here, cfg.distance_m, guard.limits)
    if abs(here - end) > 1e-3:
        s.say(f"to the verification moves' start, {end:.3f} m")
        position(s, guard, "to the verification start", end)
    out = []
    for mass in cfg.verify_loads_kg:
        here = s.position_m()
        goal = s.goal_m(here, cfg.distance_m, guard.limits)
        label = f"{'shaped' if shaper else 'unshaped'} m_t={mass:.3f}"
        ref = move_reference(here, goal, profile=cfg.profile, velocity_m_s=velocity, shaper=shaper)
        peaks = _move_peaks(guard, mass, ref)
        guard.admit(
            label,
            peaks,
            what=f"{label} ({here:.3f} -> {goal:.3f} m at {velocity:g} m/s)",
            field="velocity_m_s",
            velocity_m_s=velocity,
        )
        worst = max(p.peak_speed_m_s for p in peaks)
        s.say(f"{label}: {cfg.profile} {here:.3f} -> {goal:.3f} m (predicted peak {worst:.2f} m/s)")
        rec = s.move(
            label,
            goal,
            profile=cfg.profile,
            velocity_m_s=velocity,
            dwell_s=cfg.dwell_s,
            tip_mass_kg=mass,
            shaper=shaper.name if shaper else None,
            **s.settle_fields(),
        )
        value, source = _vibration(rec.get("metrics"))
        s.say(f"  residual vibration {value * 1e3:.2f} mm ({source})")
        out.append({"tip_mass_kg": mass, "vibration_m": value, "source": source,
                    "run_id": rec["run_id"], "path": rec["path"]})  # fmt: skip
    return out


def load_results(unshaped: list[dict[str, Any]], shaped: list[dict[str, Any]]) -> list:
    """Per load: unshaped vs shaped residual vibration."""
    from host.tune import LoadResult

    out = []
    for u, sh in zip(unshaped, shaped, strict=True):
        base = u["vibration_m"]
        reduction = 100.0 * (1.0 - sh["vibration_m"] / base) if base > 0 else math.nan
        out.append(LoadResult(u["tip_mass_kg"], base, sh["vibration_m"], reduction,
                              u["run_id"], sh["run_id"], sh["source"]))  # fmt: skip
    return out


# --------------------------------------------------------------------------- system ID


def identify(
    s: TuneSession,
    guard: MoveGuard,
    unshaped: list[dict[str, Any]],
    modes: list[dict[str, Any]] | None = None,
    controller: dict[str, Any] | None = None,
) -> dict[str, Any] | None:
    """The flexible model from the unshaped verification runs (each run's tip mass known).

    ``flexible-nl`` jointly over the runs when the pipeline has it
    (``pipelines.sysid.runs.identify_runs``), with the free responses for b_t;
    otherwise the linear ``flexible`` fit on the first run with m_t fixed to
    that run's tip mass. On a simulated stage each estimate gets the
    simulator's truth beside it.
    """
    from pipelines.sysid import runs as sysid_runs
    from pipelines.tune_decisions import check_model_modes, compare_to_truth

    cfg = s.cfg
    paths = [Path(u["path"]) for u in unshaped]
    masses = {u["run_id"]: u["tip_mass_kg"] for u in unshaped}
    joint = getattr(sysid_runs, "identify_runs", None)
    try:
        if joint is not None:
            free = sorted(s.runs_dir.glob("*.mcap"))
            free = [p for p in free if p.stem in s.free_response_runs]
            s.say(f"system ID: flexible-nl on {len(paths)} unshaped runs (tip masses known)")
            result, info = joint(paths, "flexible-nl", tip_mass_kg=masses, free=free)
            model = "flexible-nl"
        else:
            first = unshaped[0]
            t_max = cfg.distance_m / s.velocity_m_s + 2.5
            s.say(
                f"system ID: flexible, eq. (3), on {first['run_id']} (m_t fixed to its tip "
                f"mass, {first['tip_mass_kg']:.3f} kg)"
            )
            result, info = sysid_runs.identify_run(
                first["path"], "flexible", fix={"m_t": first["tip_mass_kg"]}, t_max_s=t_max
            )
            model = "flexible"
    except LsctlError as err:
        s.say(f"  system ID failed: {err.message}")
        return {"error": err.message}
    out = {**result.as_dict(), "model": model, "run_ids": list(masses), **info}
    params = out.get("params", {})
    truth = compare_to_truth(params, s.truth, tip_mass_kg=unshaped[0]["tip_mass_kg"])
    if truth:
        out["truth"] = truth
    s.say("  " + ", ".join(_param_text(k, v, truth.get(k)) for k, v in params.items()))
    fit = out.get("fit") or {}
    at_bounds = fit.get("at_bounds") or []
    blocking = _blocking_bounds(fit)
    if at_bounds:
        absent = "" if blocking else " (a friction term the stage does not have: the fit is used)"
        s.say(f"  at a bound: {', '.join(map(str, at_bounds))}{absent}")
    nrmse = fit.get("nrmse")
    usable = (
        not blocking
        and nrmse is not None
        and nrmse < _FIT_NRMSE_MAX
        and all(k in params for k in ("m_b", "b_b", "k_t", "k_m"))
    )
    if usable and modes:
        agree, rows = check_model_modes(params, modes, controller)
        out["mode_check"] = rows
        if not agree:
            usable = False
            s.say("  not used: " + "; ".join(_mode_text(r) for r in rows if not r["agrees"]))
    out["usable"] = bool(usable)
    if usable:
        fitted = StageModel.from_flexible(params, source=f"the identified {model} model")
        guard.models = [*guard.models, fitted]
    return out


#: flexible-nl terms a stage may not have at all: ending at their lower bound 0 is
#: the term absent, not a failed fit (family stage 7: Coulomb 0.03 N, stiction
#: 0.04 N in truth, both fitted at 0, k_t +0.3 %).
_ABSENT_TERMS = ("coulomb_n", "stiction_n", "viscous_quadratic_n_s2_m2")


def _blocking_bounds(fit: dict[str, Any]) -> list[str]:
    """Parameters at a bound that make the fit not credible (fit's ``bounds_hit``):
    every one but a friction term at its lower bound 0."""
    hits = fit.get("bounds_hit")
    if hits is None:  # a result without the map: every listed bound counts
        return list(fit.get("at_bounds") or [])
    bounds = fit.get("bounds") or {}
    return [
        name
        for name, side in hits.items()
        if not (name in _ABSENT_TERMS and side == "lower" and (bounds.get(name) or [None])[0] == 0)
    ]


def _mode_text(row: dict[str, Any]) -> str:
    """Why one measured mode disagrees with the identified model (check_model_modes' row)."""
    cl = f"{row['model_hz']:.2f} Hz" if row["model_hz"] else "none"
    text = (
        f"at {row['tip_mass_kg']:.3f} kg the measured {row['measured_hz']:.2f} Hz is not "
        f"between its closed-loop tip mode ({cl}) and its base-held mode "
        f"({row['held_hz']:.2f} Hz)"
    )
    if row.get("base_stopped_hz"):
        text += f", base stopped {row['base_stopped_hz']:.2f} Hz measured"
    return text


def _param_text(name: str, value: float, truth: dict[str, float] | None) -> str:
    if truth is None:
        return f"{name} {value:.4g}"
    return f"{name} {value:.4g} (truth {truth['truth']:.4g}, {truth['error_pct']:+.1f} %)"


# --------------------------------------------------------------------------- shaper


def design_shaper(
    s: TuneSession,
    cfg: Any,
    modes: list[dict[str, Any]],
    preliminary: dict[str, Any] | None,
    sysid: dict[str, Any] | None,
    controller: dict[str, Any],
) -> tuple[ShaperFile, str, dict[str, Any] | None]:
    """The shaper, why, and (``method="auto"``) the model-based choice's predictions.

    ``seed``: ZV ⊗ ZVD for the measured modes, plus a ZV at each rigid-body mode it
    leaves above ``rigid_v_tol``. ``auto``: :func:`pipelines.shaper_choice.choose_shaper`
    on the identified flexible model with the deployed controller (closed-loop modes
    at every load, candidates predicted at every load, the shortest removing ≥ 96 %);
    without an identified model, the seed's choice, and the reason says so.
    """
    from pipelines.tune_decisions import cover_rigid_modes, seed_shaper

    params = (sysid or {}).get("params") or {}
    usable = (sysid or {}).get("usable") and all(
        k in params for k in ("m_b", "b_b", "b_t", "k_t", "k_m")
    )
    if cfg.method == "auto" and usable:
        from pipelines.shaper_choice import choose_shaper

        # predicted on the gray-box closed loop (choose_shaper's default: the
        # controller's limit, the clamp and the fit's friction terms); a frictionless
        # loop over-predicted the rigid-body ZV with a soft designed PD (family stage
        # 1, PD 1.2 Hz, ζ 0.7, Coulomb 5 N: 99.0 / 99.5 / 99.7 % predicted, 94.4 /
        # 90.1 / 91.6 % measured; with the friction 94.5 / 88.7 / 92.7 %)
        if "no_load_speed_m_s" not in params and s.guard_no_load_speed_m_s:
            params = {**params, "no_load_speed_m_s": s.guard_no_load_speed_m_s}
        choice = choose_shaper(
            params,
            _controller_file(controller),
            cfg.verify_loads_kg,
            move_m=cfg.distance_m,
            velocity_m_s=s.velocity_m_s,
            profile=cfg.profile,
            measured_modes=modes if cfg.measure_modes else None,
            dwell_s=cfg.dwell_s,
            shaper_name=cfg.shaper_name,
        )
        why = f"method auto (model-based, on the identified {sysid.get('model')} model): "
        return choice.shaper_file, why + choice.reason, choice.as_dict()
    shaper, why = seed_shaper(modes, cfg.shaper_name)
    if cfg.method == "auto":
        why = (
            "method auto without a credible identified flexible model (see sysid): "
            f"the seed's choice: {why}"
        )
    if preliminary and preliminary.get("closed_loop_modes"):
        shaper, rigid_why = cover_rigid_modes(
            shaper, preliminary["closed_loop_modes"], cfg.rigid_v_tol
        )
        why = f"{why}; {rigid_why}"
    return shaper, why, None


def _controller_file(controller: dict[str, Any]) -> Any:
    from common.schemas import parse_document

    return parse_document(controller, expected_kind="controller")


def compare_choice(choice: dict[str, Any] | None, loads: list) -> dict[str, Any] | None:
    """Per load: the chosen shaper's and the seed's predicted reductions, and the measured."""
    if not choice:
        return None
    by_name = {c["name"]: c for c in choice.get("candidates", [])}
    chosen = by_name.get(choice["chosen"], {})
    seed = next(
        (c for name, c in by_name.items() if name == "seed zv(unloaded) x zvd(loaded)"), None
    )
    rows = []
    for i, load in enumerate(loads):
        row = {"tip_mass_kg": load.tip_mass_kg, "measured_reduction_pct": load.reduction_pct}
        if chosen.get("predicted"):
            row["predicted_reduction_pct"] = chosen["predicted"][i]["reduction_pct"]
        if seed and seed.get("predicted"):
            row["seed_predicted_reduction_pct"] = seed["predicted"][i]["reduction_pct"]
        rows.append(row)
    return {**choice, "per_load": rows}
