"""The model-based shaper choice of ``lsctl tune``: candidates, their predicted residual
vibration at every verification load, and the shortest one that removes enough.

Given the identified flexible model (eq. 3 of the seed, optionally with the
flexible-nl extras), the deployed controller and the verification tip masses:

1. The closed loop at every load gives its oscillatory modes (the appendix's
   ``eig(d2c(feedback(Cz*Gz, 1, 1, 1)))``). The mode whose eigenvector deflects the
   tip most against the base is the *tip* mode; the others are *rigid-body* modes
   (the base swinging on the controller's stiffness, the tip following).
2. Candidates: the seed's ZV ⊗ ZVD at the measured free-response modes (when
   given, alone and with a ZV at the model's rigid-body mode); and model-based
   shapers over the spread of the modes across the loads: ZV, ZVD, EI at the tip
   band's centre, one ZV per load's tip mode, specified-insensitivity (SI) shapers
   over the tip band and over the band of every mode, each alone and convolved with
   a ZV or an SI for the rigid-body band.
3. Each candidate's residual vibration is predicted at every load by simulating the
   user's move, shaped (with the taps the target runs: :func:`discretize_shaper`)
   and unshaped, through the closed loop, and measuring it with the seed's metric
   (:func:`pipelines.metrics.move_metrics`: the largest tip deflection past the
   final position after the shaped reference has arrived).
4. The choice is the shortest candidate predicted to remove at least
   ``target_reduction_pct`` at every load; when none does, the one with the best
   worst-load reduction, and the reason says so.

The default simulation is the linear model (the nonlinear extras are reported as
not simulated); ``simulate=`` takes another one with the same signature as
:func:`simulate_linear` (e.g. a gray-box simulator with friction and back-EMF).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from common.controllers import DiscreteTF
from common.errors import LsctlError, ValidationError
from common.models import FlexibleParams, Mode, closed_loop, modes_from_poles, plant_discrete
from common.profiles import Profile, make_profile
from common.schemas import ControllerFile, LimitsFile, ModeSpec, MoveRequest, ShaperFile
from common.shapers import METHODS, discretize_shaper, validate_shaper
from pipelines.metrics import move_metrics
from pipelines.sysid_sim import modal_lsim

__all__ = [
    "Candidate",
    "LoadModes",
    "ShaperChoice",
    "candidate_shapers",
    "choose_shaper",
    "load_modes",
    "move_reference",
    "predict_residuals",
    "simulate_linear",
]

#: Parameters of the linear model (eq. 3); m_t is each load's.
LINEAR_KEYS = ("m_b", "b_b", "b_t", "k_t", "k_m")
#: The flexible-nl model's extra terms (only a nonlinear ``simulate`` uses them).
NONLINEAR_KEYS = ("coulomb_n", "viscous_quadratic_n_s2_m2", "no_load_speed_m_s")
#: Record kept after the shaped reference arrives [s] (the move request's default dwell).
DEFAULT_DWELL_S = 3.0
#: Oscillatory closed-loop modes damped more than this are not shaped for [-].
MAX_SHAPED_ZETA = 0.9
#: Tolerance of the SI candidates [-] (a 96 % target leaves 4 %). Tighter ones were
#: never the shortest to meet it on the stages tried, and cost up to 20 s of SLSQP.
SI_V_TOL = 0.04
#: An SI over every mode (tip and rigid-body together) only when they lie this close
#: (high/low); farther apart, a convolution of one shaper per mode is shorter.
MAX_JOINT_BAND_RATIO = 1.8
#: Relative widening of a mode band on each side (the model's own uncertainty) [-].
BAND_MARGIN = 0.03
_DURATION_TIE_S = 1e-3

Simulator = Callable[[Mapping[str, float], DiscreteTF, float, np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- modes


@dataclass(frozen=True)
class LoadModes:
    """Closed-loop modes at one tip mass.

    Attributes
    ----------
    tip_mass_kg : float
    tip : Mode or None
        The mode with the largest tip-against-base participation [Hz, -].
    rigid : tuple of Mode
        The other oscillatory modes (rigid-body: base and tip together).
    tip_participation : tuple of float
        Per oscillatory mode (ascending frequency): |tip − base| / |base| of its
        eigenvector [-].
    """

    tip_mass_kg: float
    tip: Mode | None
    rigid: tuple[Mode, ...]
    tip_participation: tuple[float, ...]

    def as_dict(self) -> dict:
        """JSON form."""
        return {
            "tip_mass_kg": self.tip_mass_kg,
            "tip": None if self.tip is None else self.tip.as_dict(),
            "rigid": [m.as_dict() for m in self.rigid],
            "tip_participation": list(self.tip_participation),
        }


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


def _linear_params(params: Mapping[str, float], tip_mass_kg: float) -> FlexibleParams:
    missing = [k for k in LINEAR_KEYS if k not in params]
    if missing:
        raise ValidationError(
            f"params needs {list(LINEAR_KEYS)}; missing {missing}", field="params"
        )
    known = (*LINEAR_KEYS, "m_t", *NONLINEAR_KEYS)
    unknown = [k for k in params if k not in known]
    if unknown:
        raise ValidationError(f"params has unknown keys {unknown}", field="params")
    return FlexibleParams(m_t=float(tip_mass_kg), **{k: float(params[k]) for k in LINEAR_KEYS})


def load_modes(
    params: Mapping[str, float], controller: DiscreteTF, tip_mass_kg: float
) -> LoadModes:
    """Closed-loop modes at one tip mass, split into the tip mode and rigid-body modes.

    Parameters
    ----------
    params : mapping
        ``m_b`` [kg], ``b_b`` [N·s/m], ``b_t`` [N·s/m], ``k_t`` [N/m], ``k_m`` [N/V].
    controller : DiscreteTF
        The deployed controller (its rate is the loop's) [V/m].
    tip_mass_kg : float
        Tip mass [kg].

    Returns
    -------
    LoadModes
    """
    p = _linear_params(params, tip_mass_kg)
    cl = closed_loop(plant_discrete(p, controller.sample_rate_hz), controller)
    lam, vec = np.linalg.eig(cl.A)
    found = []
    for i, z in enumerate(lam):
        if z.imag <= 1e-9 * max(1.0, abs(z)):
            continue
        (mode,) = modes_from_poles(np.array([z, z.conjugate()]), cl.dt_s).modes
        base, tip = cl.C[0] @ vec[:, i], cl.C[1] @ vec[:, i]
        found.append((mode, float(abs(tip - base) / max(abs(base), 1e-300))))
    found.sort(key=lambda pair: pair[0].freq_hz)
    shaped = [(m, r) for m, r in found if 0.0 < m.zeta < MAX_SHAPED_ZETA]
    tip = max(shaped, key=lambda pair: pair[1])[0] if shaped else None
    rigid = tuple(m for m, _ in shaped if m is not tip)
    return LoadModes(float(tip_mass_kg), tip, rigid, tuple(r for _, r in found))


# --------------------------------------------------------------------------- candidates


@dataclass(frozen=True)
class Candidate:
    """One shaper considered, and its prediction at every load.

    Attributes
    ----------
    name : str
        What it is (``"si(tip, 4 %) x zv(rigid)"``).
    source : str
        ``"measured"`` (free responses) or ``"model"`` (closed-loop modes).
    shaper : ShaperFile
    duration_s : float
        Its duration [s] (the delay it adds to every move).
    residual_m : tuple of float
        Predicted residual vibration at each load [m].
    reduction_pct : tuple of float
        Predicted reduction against the unshaped move at each load [%].
    """

    name: str
    source: str
    shaper: ShaperFile
    duration_s: float
    residual_m: tuple[float, ...] = ()
    reduction_pct: tuple[float, ...] = ()

    @property
    def worst_reduction_pct(self) -> float:
        """The smallest reduction over the loads [%]."""
        return min(self.reduction_pct) if self.reduction_pct else math.nan

    def as_dict(self, loads_kg: Sequence[float]) -> dict:
        """JSON form with per-load predictions."""
        return {
            "name": self.name,
            "source": self.source,
            "duration_s": self.duration_s,
            "modes": [m.model_dump(mode="json", exclude_none=True) for m in self.shaper.modes],
            "predicted": [
                {"tip_mass_kg": float(m), "residual_m": r, "reduction_pct": p}
                for m, r, p in zip(loads_kg, self.residual_m, self.reduction_pct, strict=True)
            ],
            "worst_reduction_pct": self.worst_reduction_pct,
        }


def _band(modes: Sequence[Mode]) -> tuple[float, float, float]:
    """(low, high) undamped frequencies widened by BAND_MARGIN [Hz], and the mean ζ."""
    lo = min(m.freq_hz for m in modes) * (1 - BAND_MARGIN)
    hi = max(m.freq_hz for m in modes) * (1 + BAND_MARGIN)
    return lo, hi, float(np.mean([m.zeta for m in modes]))


def _spec(method: str, freq_hz: float, zeta: float, **kw) -> ModeSpec:
    return ModeSpec(method=method, freq_hz=freq_hz, zeta=zeta, **kw)


def _si(lo: float, hi: float, zeta: float, v_tol: float) -> ModeSpec | None:
    if hi / lo > 3.0 or zeta > METHODS["si"].zeta_max:
        return None
    return ModeSpec(method="si", band_hz=(lo, hi), zeta=zeta, v_tol=v_tol)


def _tip_parts(tips: Sequence[Mode]) -> list[tuple[str, list[ModeSpec]]]:
    lo, hi, zeta = _band(tips)
    centre = math.sqrt(lo * hi)
    parts = [
        ("zv(tip centre)", [_spec("zv", centre, zeta)]),
        ("zvd(tip centre)", [_spec("zvd", centre, zeta)]),
        ("ei(tip centre, 4 %)", [_spec("ei", centre, zeta, v_tol=0.04)]),
    ]
    if len(tips) > 1:
        parts.append(("zv per load's tip mode", [_spec("zv", m.freq_hz, m.zeta) for m in tips]))
    spec = _si(lo, hi, zeta, SI_V_TOL)
    if spec is not None:
        parts.append((f"si(tip band, {100 * SI_V_TOL:.0f} %)", [spec]))
    return parts


def candidate_shapers(
    modes: Sequence[LoadModes],
    measured_modes: Sequence[Mapping] | None = None,
    *,
    sample_rate_hz: float = 1000.0,
    shaper_name: str = "tuned",
) -> tuple[list[Candidate], list[str]]:
    """The shapers to compare (not yet predicted), and why any was dropped.

    Parameters
    ----------
    modes : sequence of LoadModes
        Closed-loop modes at every verification load.
    measured_modes : sequence of mapping, optional
        Free-response modes (``damped_freq_hz`` [Hz], ``zeta``), unloaded first and
        most loaded last, as ``lsctl tune`` measures them.
    sample_rate_hz : float
        Loop rate [Hz] (a candidate at or above Nyquist is dropped).
    shaper_name : str
        ``name`` of every candidate's file.

    Returns
    -------
    (list of Candidate, list of str)
        Candidates with their durations; one note per candidate refused by
        :func:`validate_shaper`.
    """
    tips = [m.tip for m in modes if m.tip is not None]
    rigid = [r for m in modes for r in m.rigid]
    every = [*tips, *rigid]
    raw: list[tuple[str, str, list[ModeSpec]]] = []
    rigid_parts: list[tuple[str, list[ModeSpec]]] = [("", [])]
    if rigid:
        lo, hi, zeta = _band(rigid)
        centre = math.sqrt(lo * hi)
        rigid_parts.append((" x zv(rigid)", [_spec("zv", centre, zeta)]))
        spec = _si(lo, hi, zeta, SI_V_TOL)
        if spec is not None:
            rigid_parts.append((f" x si(rigid band, {100 * SI_V_TOL:.0f} %)", [spec]))
    if measured_modes:
        first, last = measured_modes[0], measured_modes[-1]
        seed = [ModeSpec(method="zv", damped_freq_hz=first["damped_freq_hz"], zeta=first["zeta"])]
        name = "seed zv(unloaded)"
        if len(measured_modes) > 1:
            seed.append(
                ModeSpec(method="zvd", damped_freq_hz=last["damped_freq_hz"], zeta=last["zeta"])
            )
            name += " x zvd(loaded)"
        for suffix, extra in rigid_parts[:2]:
            raw.append(("measured", name + suffix, seed + extra))
    if tips:
        for tip_name, tip_specs in _tip_parts(tips):
            for suffix, extra in rigid_parts:
                raw.append(("model", tip_name + suffix, tip_specs + extra))
    if len(every) > len(tips):
        lo, hi, zeta = _band(every)
        spec = _si(lo, hi, zeta, SI_V_TOL) if hi / lo <= MAX_JOINT_BAND_RATIO else None
        if spec is not None:
            raw.append(("model", f"si(every mode, {100 * SI_V_TOL:.0f} %)", [spec]))
    out, dropped = [], []
    for source, name, specs in raw:
        try:
            shaper = ShaperFile(name=shaper_name, modes=specs, description=name)
            seq = validate_shaper(shaper, sample_rate_hz)
        except (LsctlError, ValueError) as err:
            dropped.append(f"{name}: {err}")
            continue
        out.append(Candidate(name, source, shaper, seq.duration_s))
    return out, dropped


# --------------------------------------------------------------------------- prediction


def move_reference(
    move_m: float,
    velocity_m_s: float,
    profile: str,
    sample_rate_hz: float,
    *,
    accel_m_s2: float | None = None,
    jerk_m_s3: float | None = None,
) -> Profile:
    """The move's profile from 0 to ``move_m`` [m] as the target builds it (its defaults
    for acceleration and jerk); limits are not checked here (the tune's job)."""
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
    """Linear closed-loop response (eq. 3 with ``controller``) from rest at 0.

    Parameters
    ----------
    params : mapping
        The linear keys (see :data:`LINEAR_KEYS`); others are ignored.
    controller : DiscreteTF
    tip_mass_kg : float
        Tip mass [kg].
    ref_m : numpy.ndarray
        Reference [m], one sample per tick.

    Returns
    -------
    numpy.ndarray
        Shape (2, n): base and tip position [m].
    """
    p = _linear_params(params, tip_mass_kg)
    cl = closed_loop(plant_discrete(p, controller.sample_rate_hz), controller)
    return modal_lsim(cl.A, cl.B, cl.C[:2], cl.D[:2], ref_m)


def _residual_m(t: np.ndarray, raw: np.ndarray, ref: np.ndarray, y: np.ndarray) -> float:
    df = pd.DataFrame({"t_s": t, "ref_raw_m": raw, "ref_m": ref, "base_m": y[0], "tip_m": y[1]})
    value = move_metrics(df)["residual_vibration_m"]
    if value is None:
        raise ValidationError("the shaped reference had not arrived in the record", field="dwell_s")
    return float(value)


def predict_residuals(
    params: Mapping[str, float],
    controller: DiscreteTF,
    loads_kg: Sequence[float],
    profile: Profile,
    shaper: ShaperFile | None,
    *,
    dwell_s: float = DEFAULT_DWELL_S,
    simulate: Simulator = simulate_linear,
) -> list[float]:
    """Predicted residual vibration [m] of one move at every load, shaped or not.

    The reference is the profile sampled at the loop rate, held at its end for the
    shaper's duration plus ``dwell_s``, and filtered by the taps the target runs.
    """
    rate = controller.sample_rate_hz
    raw = profile.sample(rate)
    taps = None if shaper is None else discretize_shaper(shaper, rate)
    extra = math.ceil((dwell_s + (0.0 if taps is None else taps.duration_s)) * rate)
    raw = np.concatenate((raw, np.full(extra, raw[-1])))
    ref = raw if taps is None else lfilter(taps.to_fir(), [1.0], raw)
    t = np.arange(raw.size) / rate
    return [_residual_m(t, raw, ref, simulate(params, controller, m, ref)) for m in loads_kg]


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
    unshaped_residual_m : tuple of float
        Predicted residual of the unshaped move at each load [m].
    modes : tuple of LoadModes
        Closed-loop modes at each load.
    meets_target : bool
    reason : str
    target_reduction_pct : float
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
    modes: tuple[LoadModes, ...]
    meets_target: bool
    reason: str
    target_reduction_pct: float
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
            "move": dict(self.move),
            "loads": [
                {"tip_mass_kg": m, "unshaped_residual_m": u, "closed_loop_modes": lm.as_dict()}
                for m, u, lm in zip(
                    self.loads_kg, self.unshaped_residual_m, self.modes, strict=True
                )
            ],
            "candidates": [c.as_dict(self.loads_kg) for c in self.candidates],
            "notes": list(self.notes),
        }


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
    simulate: Simulator | None = None,
) -> ShaperChoice:
    """The shortest shaper predicted to remove ``target_reduction_pct`` at every load.

    Parameters
    ----------
    params : mapping
        The identified flexible model: ``m_b`` [kg], ``b_b`` [N·s/m], ``b_t`` [N·s/m],
        ``k_t`` [N/m], ``k_m`` [N/V]; optionally ``m_t`` (ignored: each load's is
        used) and the flexible-nl extras (used only by a nonlinear ``simulate``).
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
    simulate : callable, optional
        ``simulate(params, controller, tip_mass_kg, ref_m) -> (2, n) [base, tip]``;
        default :func:`simulate_linear`.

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
    tf = _controller(controller, sample_rate_hz)
    loads = tuple(float(m) for m in loads_kg)
    sim = simulate_linear if simulate is None else simulate
    notes = []
    extras = [k for k in NONLINEAR_KEYS if k in params]
    if extras and simulate is None:
        notes.append(f"linear prediction: {', '.join(extras)} not simulated")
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
    prof = move_reference(move_m, velocity_m_s, profile, sample_rate_hz)
    kw = {"dwell_s": dwell_s, "simulate": sim}
    unshaped = predict_residuals(params, tf, loads, prof, None, **kw)
    done = []
    for c in cands:
        res = predict_residuals(params, tf, loads, prof, c.shaper, **kw)
        red = tuple(_reduction(r, u) for r, u in zip(res, unshaped, strict=True))
        done.append(Candidate(c.name, c.source, c.shaper, c.duration_s, tuple(res), red))
    done.sort(key=lambda c: (c.duration_s, -c.worst_reduction_pct))
    good = [c for c in done if c.worst_reduction_pct >= target_reduction_pct]
    if good:
        shortest = good[0].duration_s
        tied = [c for c in good if c.duration_s <= shortest + _DURATION_TIE_S]
        chosen = max(tied, key=lambda c: c.worst_reduction_pct)
        reason = (
            f"{chosen.name} ({1000 * chosen.duration_s:.0f} ms) is the shortest of "
            f"{len(done)} candidates predicted to remove >= {target_reduction_pct:g} % at "
            f"every load: {_pct_list(chosen.reduction_pct)} at "
            f"{' / '.join(f'{m:.3f}' for m in loads)} kg"
        )
    else:
        chosen = max(done, key=lambda c: (c.worst_reduction_pct, -c.duration_s))
        reason = (
            f"no candidate is predicted to remove {target_reduction_pct:g} % at every "
            f"load; {chosen.name} ({1000 * chosen.duration_s:.0f} ms) removes the most at "
            f"its worst load: {_pct_list(chosen.reduction_pct)}"
        )
    return ShaperChoice(
        shaper_file=chosen.shaper.model_copy(update={"description": f"{chosen.name}: {reason}"}),
        chosen=chosen,
        candidates=done,
        loads_kg=loads,
        unshaped_residual_m=tuple(unshaped),
        modes=modes,
        meets_target=bool(good),
        reason=reason,
        target_reduction_pct=float(target_reduction_pct),
        move={
            "move_m": float(move_m),
            "velocity_m_s": float(velocity_m_s),
            "profile": profile,
            "sample_rate_hz": float(sample_rate_hz),
            "dwell_s": float(dwell_s),
        },
        notes=notes,
    )
