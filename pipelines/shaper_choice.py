"""The model-based shaper choice of ``lsctl tune``: candidates, their predicted residual
vibration at every verification load, and the shortest one that removes enough.

Given the identified flexible model (eq. 3 of the seed, optionally with the
flexible-nl extras), the deployed controller and the verification tip masses:

1. The closed loop at every load gives its oscillatory modes (the appendix's
   ``eig(d2c(feedback(Cz*Gz, 1, 1, 1)))``). The mode whose eigenvector deflects the
   tip most against the base is the *tip* mode; the others are *rigid-body* modes
   (the base swinging on the controller's stiffness, the tip following):
   :mod:`pipelines.shaper_candidates`.
2. Candidates: the seed's ZV ⊗ ZVD at the measured free-response modes (when
   given, alone and with a ZV at the model's rigid-body mode); and model-based
   shapers over the spread of the modes across the loads: ZV, ZVD, EI at the tip
   band's centre, one ZV per load's tip mode, specified-insensitivity (SI) shapers
   over the tip band and over the band of every mode, each alone and convolved with
   a ZV or an SI for the rigid-body band.
3. Each candidate's residual vibration is predicted at every load by simulating the
   user's move, shaped (with the taps the target runs) and unshaped, through the
   closed loop, and measuring it with the seed's metric (the largest tip deflection
   past the final position after the shaped reference has arrived):
   :mod:`pipelines.shaper_prediction`.
4. The choice is the shortest candidate predicted to remove at least
   ``target_reduction_pct`` at every load; when none does, the one with the best
   worst-load reduction, and the reason says so.

The default closed loop is the gray-box one (the controller's output limit and the
amplifier's clamp, and the flexible-nl terms ``params`` has: with none, eq. 3
clamped); ``simulate=`` takes another (e.g. ``simulate_linear``, unclamped).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.schemas import ControllerFile, LimitsFile, ShaperFile
from pipelines.shaper_candidates import (
    CHOICE_METRICS,
    Candidate,
    LoadModes,
    candidate_shapers,
    load_modes,
)
from pipelines.shaper_prediction import (
    DEFAULT_DWELL_S,
    NONLINEAR_KEYS,
    Simulator,
    gray_box_simulator,
    move_reference,
    predict_residuals,
)

__all__ = [
    "Candidate",
    "LoadModes",
    "ShaperChoice",
    "candidate_shapers",
    "choose_shaper",
    "load_modes",
]

_DURATION_TIE_S = 1e-3


def _controller(controller: ControllerFile | DiscreteTF, sample_rate_hz: float) -> DiscreteTF:
    tf = DiscreteTF.from_file(controller) if isinstance(controller, ControllerFile) else controller
    if not isinstance(tf, DiscreteTF):
        raise ValidationError(
            f"controller must be a ControllerFile or DiscreteTF, got {type(tf).__name__}",
            field="controller",
        )
    if not math.isclose(tf.sample_rate_hz, float(sample_rate_hz), rel_tol=1e-9):
        raise ValidationError(
            f"controller sample_rate_hz {tf.sample_rate_hz:g} differs from the loop's "
            f"{float(sample_rate_hz):g} Hz",
            field="sample_rate_hz",
        )
    return tf


# --------------------------------------------------------------------------- choice


@dataclass(frozen=True)
class ShaperChoice:
    """Outcome of :func:`choose_shaper`.

    Attributes
    ----------
    shaper_file : ShaperFile
        The chosen shaper, ready to deploy.
    chosen : Candidate
    candidates : list of Candidate
        Every candidate, shortest first, with its predictions.
    loads_kg : tuple of float
    unshaped_residual_m, unshaped_two_sided_m : tuple of float
        Predicted residual of the unshaped move at each load, by the seed's metric
        and two-sided [m].
    modes : tuple of LoadModes
        Closed-loop modes at each load.
    meets_target : bool
    reason : str
    target_reduction_pct : float
    metric : str
        What the target was checked on (:data:`CHOICE_METRICS`).
    model_tol : float
        The model error the choice tolerates (see :func:`choose_shaper`) [-].
    move : dict
        ``move_m``, ``velocity_m_s``, ``profile``, ``sample_rate_hz``.
    notes : list of str
        Dropped candidates, terms not simulated.
    """

    shaper_file: ShaperFile
    chosen: Candidate
    candidates: list[Candidate]
    loads_kg: tuple[float, ...]
    unshaped_residual_m: tuple[float, ...]
    unshaped_two_sided_m: tuple[float, ...]
    modes: tuple[LoadModes, ...]
    meets_target: bool
    reason: str
    target_reduction_pct: float
    metric: str
    model_tol: float
    move: dict
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        """JSON form (``tune.json``'s ``shaper_choice``)."""
        return {
            "chosen": self.chosen.name,
            "shaper": self.shaper_file.model_dump(mode="json", exclude_none=True),
            "duration_s": self.chosen.duration_s,
            "meets_target": self.meets_target,
            "reason": self.reason,
            "target_reduction_pct": self.target_reduction_pct,
            "metric": self.metric,
            "model_tol": self.model_tol,
            "move": dict(self.move),
            "loads": [
                {
                    "tip_mass_kg": m,
                    "unshaped_residual_m": u,
                    "unshaped_two_sided_m": u2,
                    "closed_loop_modes": lm.as_dict(),
                }
                for m, u, u2, lm in zip(
                    self.loads_kg,
                    self.unshaped_residual_m,
                    self.unshaped_two_sided_m,
                    self.modes,
                    strict=True,
                )
            ],
            "candidates": [c.as_dict(self.loads_kg) for c in self.candidates],
            "notes": list(self.notes),
        }


def _perturbed(params: Mapping[str, float], tol: float) -> list[dict[str, float]]:
    """The model with its tip frequency (k_t) and its rigid-body one (k_m) ``tol`` off."""
    out = []
    for key in ("k_t", "k_m"):
        for sign in (-1.0, 1.0):
            out.append({**params, key: float(params[key]) * (1.0 + sign * tol) ** 2})
    return out


def _robust_worst(models, tf, loads, prof, shaper, unshaped, kw, metric) -> float:
    """Worst reduction [%] of ``shaper`` over ``loads`` and ``models`` (their unshaped
    residuals given), by ``metric``."""
    worst = math.inf
    for model, base in zip(models, unshaped, strict=True):
        for (r1, r2), (u1, u2) in zip(
            predict_residuals(model, tf, loads, prof, shaper, **kw), base, strict=True
        ):
            seed, two = _reduction(r1, u1), _reduction(r2, u2)
            value = seed if metric == "seed" else two if metric == "two-sided" else min(seed, two)
            worst = min(worst, value)
    return worst


def _reduction(shaped: float, unshaped: float) -> float:
    return 100.0 * (1.0 - shaped / unshaped) if unshaped > 0 else math.nan


def _pct_list(values: Sequence[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in values) + " %"


def choose_shaper(
    params: Mapping[str, float],
    controller: ControllerFile | DiscreteTF,
    loads_kg: Sequence[float],
    *,
    move_m: float = 1.0,
    velocity_m_s: float = 1.0,
    profile: str = "ramp",
    measured_modes: Sequence[Mapping] | None = None,
    sample_rate_hz: float = 1000.0,
    target_reduction_pct: float = 96.0,
    dwell_s: float = DEFAULT_DWELL_S,
    shaper_name: str = "tuned",
    clamp_v: float | None = None,
    metric: str = "seed",
    model_tol: float = 0.02,
    simulate: Simulator | None = None,
) -> ShaperChoice:
    """The shortest shaper predicted to remove ``target_reduction_pct`` at every load.

    Parameters
    ----------
    params : mapping
        The identified flexible model: ``m_b`` [kg], ``b_b`` [N·s/m], ``b_t`` [N·s/m],
        ``k_t`` [N/m], ``k_m`` [N/V]; optionally ``m_t`` (ignored: each load's is
        used) and the flexible-nl terms (``coulomb_n``, ``viscous_quadratic_n_s2_m2``,
        ``no_load_speed_m_s``, ``stiction_n``, ``stribeck_velocity_m_s``).
    controller : ControllerFile or DiscreteTF
        The deployed controller, at ``sample_rate_hz``.
    loads_kg : sequence of float
        Verification tip masses [kg].
    move_m, velocity_m_s, profile : float, float, str
        The verification move: distance [m], velocity [m/s], ``ramp``/``trapezoid``/
        ``scurve``.
    measured_modes : sequence of mapping, optional
        Free-response modes (``damped_freq_hz`` [Hz], ``zeta``), unloaded first: the
        seed's ZV ⊗ ZVD is a candidate.
    sample_rate_hz : float
        Loop rate [Hz].
    target_reduction_pct : float
        Required reduction at every load [%].
    dwell_s : float
        Record after the shaped reference arrives [s].
    shaper_name : str
        ``name`` of the returned shaper file.
    clamp_v : float, optional
        The amplifier's clamp [V] (the deployed limits' ``output_limit_v``); default
        the controller file's ``output_limit_v``, else 10 V (the limits' default).
    metric : {"seed", "two-sided", "both"}
        The reduction the target applies to: the seed's one-sided metric, the
        largest |tip − final| after arrival, or the smaller of the two.
    model_tol : float
        Relative error of the model's mode frequencies the choice must tolerate [-]:
        a candidate meeting the target on the model is also predicted with k_t and
        k_m scaled by (1 ± model_tol)² (tip and rigid-body frequencies ± model_tol),
        and the shortest that meets it on all of them is chosen (0: the model only).
    simulate : callable, optional
        ``simulate(params, controller, tip_mass_kg, ref_m) -> (2, n) [base, tip]``;
        default the gray-box closed loop
        (:func:`pipelines.shaper_prediction.gray_box_simulator`) with the controller's
        output limit and anti-windup and ``clamp_v``.

    Returns
    -------
    ShaperChoice

    Raises
    ------
    ValidationError
        No load, a bad load or parameter, a controller at another rate, or no
        candidate at all (no oscillatory closed-loop mode and no measured mode).
    """
    if not loads_kg:
        raise ValidationError("loads_kg needs at least one tip mass", field="loads_kg")
    for m in loads_kg:
        if not (math.isfinite(m) and m > 0):
            raise ValidationError(
                f"loads_kg has {m!r}; tip masses must be > 0 kg", field="loads_kg"
            )
    if not (0 < target_reduction_pct < 100):
        raise ValidationError(
            f"target_reduction_pct = {target_reduction_pct!r} must be in (0, 100)",
            field="target_reduction_pct",
        )
    if not (math.isfinite(model_tol) and 0 <= model_tol < 0.5):
        raise ValidationError(f"model_tol = {model_tol!r} must be in [0, 0.5)", field="model_tol")
    if metric not in CHOICE_METRICS:
        raise ValidationError(
            f"metric {metric!r} is not one of {', '.join(CHOICE_METRICS)}", field="metric"
        )
    tf = _controller(controller, sample_rate_hz)
    loads = tuple(float(m) for m in loads_kg)
    notes = []
    if simulate is None:
        is_file = isinstance(controller, ControllerFile)
        limit_v = (
            float(controller.output_limit_v)
            if is_file
            else LimitsFile.model_fields["output_limit_v"].default
        )
        clamp = limit_v if clamp_v is None else float(clamp_v)
        simulate = gray_box_simulator(
            controller_limit_v=limit_v,
            clamp_v=clamp,
            anti_windup=bool(controller.anti_windup) if is_file else True,
        )
        extras = [k for k in NONLINEAR_KEYS if params.get(k)]
        notes.append(
            f"predicted on the closed loop clamped at {min(limit_v, clamp):g} V"
            + (f" with {', '.join(extras)}" if extras else " (eq. 3, no friction terms)")
        )
    modes = tuple(load_modes(params, tf, m) for m in loads)
    cands, dropped = candidate_shapers(
        modes, measured_modes, sample_rate_hz=sample_rate_hz, shaper_name=shaper_name
    )
    notes += [f"dropped {d}" for d in dropped]
    if not cands:
        raise ValidationError(
            "no shaper candidate: the closed loop has no lightly damped mode and no "
            "measured mode was given",
            field="measured_modes",
        )
    prof = move_reference(move_m, velocity_m_s, profile)
    kw = {"dwell_s": dwell_s, "simulate": simulate}
    unshaped = predict_residuals(params, tf, loads, prof, None, **kw)
    done = []
    for c in cands:
        res = predict_residuals(params, tf, loads, prof, c.shaper, **kw)
        seed, two = zip(*res, strict=True)
        done.append(
            Candidate(
                c.name,
                c.source,
                c.shaper,
                c.duration_s,
                seed,
                tuple(_reduction(r, u[0]) for r, u in zip(seed, unshaped, strict=True)),
                two,
                tuple(_reduction(r, u[1]) for r, u in zip(two, unshaped, strict=True)),
            )
        )
    done.sort(key=lambda c: (c.duration_s, -c.worst(metric)))
    good = [c for c in done if c.worst(metric) >= target_reduction_pct]
    on = "" if metric == "seed" else f" ({metric} metric)"
    robust = None
    if good and model_tol > 0:
        models = _perturbed(params, model_tol)
        base = [predict_residuals(m, tf, loads, prof, None, **kw) for m in models]
        for i, c in enumerate(done):
            if c.worst(metric) < target_reduction_pct:
                continue
            worst = _robust_worst(models, tf, loads, prof, c.shaper, base, kw, metric)
            done[i] = c = replace(c, robust_worst_pct=worst)
            if worst >= target_reduction_pct:
                robust = c
                break
    if robust is not None:
        chosen = robust
        reason = (
            f"{chosen.name} ({1000 * chosen.duration_s:.0f} ms) is the shortest of "
            f"{len(done)} candidates predicted to remove >= {target_reduction_pct:g} %{on} "
            f"at every load, and with the mode frequencies {100 * model_tol:g} % off "
            f"(worst {chosen.robust_worst_pct:.1f} %): {_pct_list(chosen.reduction_pct)} at "
            f"{' / '.join(f'{m:.3f}' for m in loads)} kg"
        )
    elif good:
        shortest = good[0].duration_s
        tied = [c for c in good if c.duration_s <= shortest + _DURATION_TIE_S]
        chosen = max(tied, key=lambda c: c.worst(metric))
        chosen = next(c for c in done if c.name == chosen.name)
        reason = (
            f"{chosen.name} ({1000 * chosen.duration_s:.0f} ms) is the shortest of "
            f"{len(done)} candidates predicted to remove >= {target_reduction_pct:g} %{on} "
            f"at every load: {_pct_list(chosen.reduction_pct)} at "
            f"{' / '.join(f'{m:.3f}' for m in loads)} kg"
        )
        if model_tol > 0:
            reason += (
                f"; none does with the mode frequencies {100 * model_tol:g} % off "
                f"(this one: {chosen.robust_worst_pct:.1f} % at its worst)"
            )
    else:
        chosen = max(done, key=lambda c: (c.worst(metric), -c.duration_s))
        reason = (
            f"no candidate is predicted to remove {target_reduction_pct:g} %{on} at every "
            f"load; {chosen.name} ({1000 * chosen.duration_s:.0f} ms) removes the most at "
            f"its worst load: {_pct_list(chosen.reduction_pct)}"
        )
    if metric != "seed" or any(v > 99.99 for v in chosen.reduction_pct):
        reason += f" (two-sided: {_pct_list(chosen.two_sided_reduction_pct)})"
    return ShaperChoice(
        shaper_file=chosen.shaper.model_copy(update={"description": f"{chosen.name}: {reason}"}),
        chosen=chosen,
        candidates=done,
        loads_kg=loads,
        unshaped_residual_m=tuple(u[0] for u in unshaped),
        unshaped_two_sided_m=tuple(u[1] for u in unshaped),
        modes=modes,
        meets_target=bool(good),
        reason=reason,
        target_reduction_pct=float(target_reduction_pct),
        metric=metric,
        model_tol=float(model_tol),
        move={
            "move_m": float(move_m),
            "velocity_m_s": float(velocity_m_s),
            "profile": profile,
            "sample_rate_hz": float(sample_rate_hz),
            "dwell_s": float(dwell_s),
        },
        notes=notes,
    )
