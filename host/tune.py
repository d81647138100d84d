"""``lsctl tune``: the seed's whole lab procedure, automatically, on a live target.

1. deploy the feedback controller (the seed's PD by default) with no shaper,
   then the seed's preliminary system ID: an open-loop voltage step and the
   mass–damper fit of eq. (1) (Table 1), the mass fixed from the plant file;
2. free-response identification moves: for each configured tip load, displace
   the tip and record its free response with the compensator running (the
   seed's "Closed-Loop Natural Frequency and Damping Ratio"); measure f_d and ζ
   by log decrement and a damped-sinusoid fit;
3. design the shaper: the seed's ZV at the first (unloaded) mode convolved with
   ZVD at the last (loaded) mode, or, with ``method="auto"``, the pipeline's
   choice by insensitivity and duration;
4. deploy it; verification moves unshaped and shaped for each verification load;
5. system ID of the flexible model from the unshaped unloaded ramp (tip mass
   fixed to the weighed value, as the appendix does);
6. pull every run and write the report directory.

All traffic goes through the host's REST API (:class:`host.client.HostClient`);
the analysis is the pipeline's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from common.errors import LsctlError, StateError, ValidationError
from common.schemas import ModeSpec, ShaperFile, dump_yaml
from host.client import HostClient

__all__ = [
    "SEED_CONTROLLER",
    "SEED_LOADS_KG",
    "SEED_TABLE3_MODES",
    "LoadResult",
    "TuneConfig",
    "TuneResult",
    "check_not_clipped",
    "cover_rigid_modes",
    "rigid_modes",
    "tune",
]

#: The seed's PD compensator, eq. (2): C(z) = 2750 (z - 0.95) / z at 1 kHz.
SEED_CONTROLLER = {
    "kind": "controller",
    "name": "seed-pd",
    "sample_rate_hz": 1000.0,
    "form": "tf",
    "num": [2750.0, -2612.5],
    "den": [1.0, 0.0],
    "output_limit_v": 10.0,
}

#: Tip masses of the seed's "Vibration Sensitivity Routine" [kg]: unloaded 1.481
#: (weighed), plus loads of 0.289, 0.291 and 0.538 kg.
SEED_LOADS_KG = {
    "unloaded": 1.481,
    "+0.289": 1.481 + 0.289,
    "+0.538": 1.481 + 0.538,
    "+0.289+0.538": 1.481 + 0.289 + 0.538,
    "fully loaded": 1.481 + 0.289 + 0.291 + 0.538,
}

_METHODS = ("seed", "auto")
#: Kept between an open-loop step's bound and the travel limits [m] (it coasts past).
_STEP_MARGIN_M = 0.1
#: Shortest open-loop step worth fitting [m].
_STEP_MIN_DISTANCE_M = 0.05
#: Largest initial tip displacement [m]: twice the seed's 10.1 cm unshaped baseline.
_MAX_PLUCK_M = 0.2

#: Table 3 of the seed: measured (f_d [Hz], ζ) of the unloaded and fully loaded tip.
SEED_TABLE3_MODES = ((2.500, 0.0178), (1.829, 0.0582))


@dataclass
class TuneConfig:
    """What the procedure does.

    Parameters
    ----------
    out_dir : Path
        Report directory (runs are pulled into ``out_dir/runs``).
    target : str, optional
        Target id (None: the only online one).
    mode_loads_kg : sequence of float
        Tip masses [kg] whose modes are measured by free response (first: unloaded).
    verify_loads_kg : sequence of float
        Tip masses [kg] of the shaped vs unshaped verification moves.
    distance_m, velocity_m_s : float
        The verification ramp: from the start position by ``distance_m`` at
        ``velocity_m_s`` (the seed: 1 m in 1 s).
    pluck_m : float
        Initial tip displacement of the free responses [m]. The default, 5 cm, is of
        the order of a move's residual vibration (the seed's unshaped baseline:
        10.1 cm): with track friction the decay depends on the amplitude, and a
        1 cm pluck barely moves the base.
    mode_regime : {"first", "primary"}
        Which decay regime of each free response the shaper is designed for.
        ``first``: the one the response starts in (while the base still moves,
        where two were found; the seed's Figure 8), which is the regime a move's
        residual vibration starts in and where its largest deflection, the
        vibration metric, falls. ``primary``: the one with the most cycles
        (usually the base held by stiction, only the spring's own damping).
        One regime found: both are it.
    free_response_s : float
        Recording length of a free response [s].
    dwell_s : float
        Recording after a verification move's reference arrived [s].
    method : {"seed", "auto"}
        ``seed``: ZV at the first measured mode ⊗ ZVD at the last; ``auto``: the
        pipeline chooses by insensitivity and duration.
    measure_modes : bool
        False: skip the free responses and use the seed's Table 3 values.
    step_test : bool
        Begin with the seed's preliminary identification: an open-loop voltage step
        and the mass–damper fit of eq. (1) (Table 1). Its model closed with the
        controller gives the rigid-body closed-loop mode, in which the base lags
        the reference and swings about its end under the controller; a move
        excites it as much as the tip's mode.
    rigid_v_tol : float
        The shaper designed for the tip modes gets a ZV of its own at that
        rigid-body mode when it leaves more than this residual vibration there
        [-] (0.05: 5 %). On the seed's stage the mode sits close below the loaded
        tip's and its ZVD covers it; on a stiffer tip it does not.
    step_voltage_v, step_s, step_distance_m : float
        Its voltage magnitude [V], longest duration [s] and farthest travel [m]
        (the step ends at whichever comes first; it goes the way there is room).
    sysid : bool
        Identify the flexible model from the unshaped unloaded run.
    shaper_name : str
        Registry name of the designed shaper.
    """

    out_dir: Path
    target: str | None = None
    mode_loads_kg: Sequence[float] = (SEED_LOADS_KG["unloaded"], SEED_LOADS_KG["fully loaded"])
    verify_loads_kg: Sequence[float] = (
        SEED_LOADS_KG["unloaded"],
        SEED_LOADS_KG["+0.538"],
        SEED_LOADS_KG["fully loaded"],
    )
    distance_m: float = 1.0
    velocity_m_s: float = 1.0
    pluck_m: float = 0.05
    mode_regime: str = "first"
    free_response_s: float = 8.0
    dwell_s: float = 3.0
    method: str = "seed"
    measure_modes: bool = True
    step_test: bool = True
    step_voltage_v: float = 2.0
    step_s: float = 1.5
    step_distance_m: float = 0.6
    rigid_v_tol: float = 0.05
    sysid: bool = True
    shaper_name: str = "tuned"
    controller: dict[str, Any] = field(default_factory=lambda: dict(SEED_CONTROLLER))

    def __post_init__(self) -> None:
        if self.method not in _METHODS:
            raise ValidationError(
                f"method {self.method!r} is not one of {', '.join(_METHODS)}", field="method"
            )
        from pipelines.free_response import DESIGN_REGIMES

        if self.mode_regime not in DESIGN_REGIMES:
            raise ValidationError(
                f"mode_regime {self.mode_regime!r} is not one of {', '.join(DESIGN_REGIMES)}",
                field="mode_regime",
            )
        for name in ("mode_loads_kg", "verify_loads_kg"):
            loads = tuple(getattr(self, name))
            if not loads or not all(math.isfinite(m) and m > 0.0 for m in loads):
                raise ValidationError(
                    f"{name} {list(loads)} must be one or more finite tip masses > 0 kg",
                    field=name,
                )
        for name in ("step_voltage_v", "step_s", "step_distance_m", "rigid_v_tol"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValidationError(f"{name} {value} must be finite and > 0", field=name)
        if not 0.0 < self.pluck_m <= _MAX_PLUCK_M:
            raise ValidationError(
                f"pluck_m {self.pluck_m} m is outside (0, {_MAX_PLUCK_M}] m", field="pluck_m"
            )


@dataclass
class LoadResult:
    """Unshaped vs shaped residual vibration at one tip mass."""

    tip_mass_kg: float
    unshaped_vibration_m: float
    shaped_vibration_m: float
    reduction_pct: float
    unshaped_run_id: str
    shaped_run_id: str
    source: str  # "ground truth" (tip_m) or "accelerometer"


@dataclass
class TuneResult:
    """Everything the procedure measured and designed."""

    modes: list[dict[str, Any]]
    modes_source: str
    preliminary: dict[str, Any] | None
    shaper: dict[str, Any]
    shaper_explanation: str
    loads: list[LoadResult]
    sysid: dict[str, Any] | None
    runs: list[str]
    report_dir: str

    def table(self) -> dict[str, Any]:
        """DESIGN.md's demo ``--json`` shape (plus ``modes`` and ``sysid``)."""
        return {
            "loads": [
                {
                    "tip_mass_kg": r.tip_mass_kg,
                    "unshaped_vibration_m": r.unshaped_vibration_m,
                    "shaped_vibration_m": r.shaped_vibration_m,
                    "reduction_pct": r.reduction_pct,
                }
                for r in self.loads
            ],
            "shaper": self.shaper,
            "report_dir": self.report_dir,
            "modes": self.modes,
            "modes_source": self.modes_source,
            "preliminary_sysid": self.preliminary,
            "sysid": self.sysid,
        }


Progress = Callable[[str], None]


def _vibration(metrics: dict[str, Any] | None) -> tuple[float, str]:
    """Residual vibration [m] of a move: ground truth when the run has it."""
    metrics = metrics or {}
    if metrics.get("residual_vibration_m") is not None:
        return float(metrics["residual_vibration_m"]), "ground truth"
    if metrics.get("residual_vibration_accel_m") is not None:
        return float(metrics["residual_vibration_accel_m"]), "accelerometer"
    raise LsctlError("the move's run has no residual-vibration metric (no tip_m nor accel_v)")


class _Session:
    """The procedure's state: one client, one target, where the stage is."""

    def __init__(self, client: HostClient, cfg: TuneConfig, progress: Progress) -> None:
        self.client = client
        self.cfg = cfg
        self.say = progress
        self.runs_dir = Path(cfg.out_dir) / "runs"
        self.target = client.wait_online(cfg.target, timeout_s=30.0)
        self.runs: list[str] = []

    def position_m(self) -> float:
        status = self.client.status(self.target)
        if status.get("state") == "FAULT":
            raise StateError(f"target {self.target} is in FAULT: {status.get('fault')}")
        pos = status.get("position_m")
        return float(pos) if pos is not None else 0.0

    def move(self, label: str, position_m: float, **fields: Any) -> dict[str, Any]:
        """One move to its end; its run pulled into ``runs_dir``. Raises if it did not finish."""
        started = self.client.start_move(position_m, target=self.target, tag=label, **fields)
        rec = self.client.wait_move(started["id"], timeout_s=300.0)
        if rec["state"] != "done":
            raise StateError(f"move {label!r} ended {rec['state']}: {rec.get('reason', '')}")
        if not rec.get("run_id") or not rec.get("run_stored", True):
            why = rec.get("run_error") or "no run"
            raise StateError(f"move {label!r} ended but its run is not in the host's store: {why}")
        path = self.client.runs_pull(rec["run_id"], self.runs_dir)
        self.runs.append(rec["run_id"])
        rec["path"] = str(path)
        return rec


def _measure_modes(s: _Session) -> list[dict[str, Any]]:
    """Free responses at each ``mode_loads_kg``: f_d, ζ per load."""
    from pipelines.free_response import analyze_free_response, design_regime
    from pipelines.io import load_run

    modes = []
    for mass in s.cfg.mode_loads_kg:
        here = s.position_m()
        s.say(f"free response, tip mass {mass:.3f} kg (pluck {s.cfg.pluck_m * 1e3:.0f} mm)")
        rec = s.move(
            f"free-response m_t={mass:.3f}",
            here,
            profile="hold",
            dwell_s=s.cfg.free_response_s,
            tip_mass_kg=mass,
            tip_offset_m=s.cfg.pluck_m,
            shaper=None,
        )
        df, meta, _events = load_run(rec["path"])
        check_not_clipped(df, meta, mass, s.cfg.pluck_m)
        result = analyze_free_response(df)
        regime = design_regime(result, s.cfg.mode_regime)
        modes.append(
            {
                "tip_mass_kg": mass,
                "damped_freq_hz": regime["damped_freq_hz"],
                "zeta": regime["zeta"],
                "regime": regime["name"],
                "run_id": rec["run_id"],
                "regimes": [
                    {k: r.get(k) for k in ("name", "damped_freq_hz", "zeta", "n_cycles")}
                    for r in result.get("regimes", [])
                ],
            }
        )
        described = "; ".join(_describe_regime(r) for r in result["regimes"])
        s.say(f"  {described} -> design for {regime['name']}")
    return modes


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


def _describe_regime(regime: dict[str, Any]) -> str:
    f_hz, zeta = regime.get("damped_freq_hz"), regime.get("zeta")
    f_txt = f"{f_hz:.3f} Hz" if f_hz is not None else "n/a"
    z_txt = f"{zeta:.4f}" if zeta is not None else "n/a"
    return f"{regime.get('name', '?')}: f_d {f_txt}, zeta {z_txt}"


def _design(cfg: TuneConfig, modes: list[dict[str, Any]]) -> tuple[ShaperFile, str]:
    """The shaper for the measured modes and why."""
    first, last = modes[0], modes[-1]
    if cfg.method == "seed":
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
        return ShaperFile(name=cfg.shaper_name, modes=specs, description=why), why
    if cfg.method == "auto":
        from pipelines.design_shaper import design_shaper_from_modes

        design = design_shaper_from_modes(
            [[{"damped_freq_hz": m["damped_freq_hz"], "zeta": m["zeta"]}] for m in modes],
            name=cfg.shaper_name,
            sources=[f"m_t {m['tip_mass_kg']:.3f} kg" for m in modes],
        )
        return design.shaper, design.explanation
    raise ValidationError(f"method {cfg.method!r} is not 'seed' or 'auto'", field="method")


def _verify(s: _Session, shaper_name: str) -> list[LoadResult]:
    """Unshaped, then shaped moves per load; direction alternates (no return moves)."""
    results = []
    for mass in s.cfg.verify_loads_kg:
        vib: dict[bool, tuple[float, str, str]] = {}
        for shaped in (False, True):
            here = s.position_m()
            goal = (
                here - s.cfg.distance_m
                if here > 0.5 * s.cfg.distance_m
                else here + s.cfg.distance_m
            )
            label = f"{'shaped' if shaped else 'unshaped'} m_t={mass:.3f}"
            s.say(f"{label}: ramp {here:.3f} -> {goal:.3f} m")
            rec = s.move(
                label,
                goal,
                profile="ramp",
                velocity_m_s=s.cfg.velocity_m_s,
                dwell_s=s.cfg.dwell_s,
                tip_mass_kg=mass,
                shaper=shaper_name if shaped else None,
            )
            value, source = _vibration(rec.get("metrics"))
            vib[shaped] = (value, source, rec["run_id"])
            s.say(f"  residual vibration {value * 1e3:.2f} mm ({source})")
        unshaped, shaped_v = vib[False][0], vib[True][0]
        reduction = 100.0 * (1.0 - shaped_v / unshaped) if unshaped > 0 else math.nan
        results.append(
            LoadResult(
                mass, unshaped, shaped_v, reduction, vib[False][2], vib[True][2], vib[True][1]
            )
        )
    return results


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


def _step_test(s: _Session) -> dict[str, Any]:
    """Open-loop voltage step, then the mass–damper fit of eq. (1) (the seed's Table 1)."""
    from host.deploy import known_limits
    from pipelines.io import load_run
    from pipelines.sysid_run import identify_run

    cfg = s.cfg
    here = s.position_m()
    limits = known_limits(s.client.status(s.target))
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
    volts, bound = sign * cfg.step_voltage_v, here + sign * distance
    s.say(f"open-loop step: {volts:+g} V for up to {cfg.step_s:g} s (ends at {bound:.3f} m)")
    rec = s.move(
        "open-loop step",
        bound,
        profile="step",
        step={"voltage_v": volts, "duration_s": cfg.step_s},
        dwell_s=1.0,
        tip_mass_kg=cfg.mode_loads_kg[0],
        shaper=None,
    )
    s.say(f"  back to {here:.3f} m")
    s.move("return after the step", here, profile="ramp", velocity_m_s=0.25, dwell_s=0.5)
    _df, meta, events = load_run(rec["path"])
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
        "voltage_v": volts,
        "step_s": step_s,
        "mass_source": mass_source,
        "time_constant_s": p["m"] / p["b"],
        "speed_per_volt_m_s_v": p["k_m"] / p["b"],
        "closed_loop_modes": rigid_modes(p, cfg.controller),
    }
    s.say(
        f"  M {p['m']:.2f} kg (fixed: {mass_source}), b {p['b']:.1f} N·s/m, "
        f"K_m {p['k_m']:.2f} N/V: time constant {out['time_constant_s']:.3f} s, "
        f"{out['speed_per_volt_m_s_v']:.3f} m/s per V (nrmse {100 * result.fit['nrmse']:.2f} %)"
    )
    for m in out["closed_loop_modes"]:
        s.say(
            f"  closed loop with {cfg.controller.get('name', 'the controller')}: rigid-body "
            f"mode f_d {m['damped_freq_hz']:.3f} Hz, zeta {m['zeta']:.3f}"
        )
    return out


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


def _identify(s: _Session, run_id: str) -> dict[str, Any] | None:
    """Flexible-model system ID on one unshaped ramp run, tip mass fixed (appendix)."""
    from pipelines.sysid_run import identify_run

    s.say("system ID of the flexible model (m_t fixed to 1.481 kg, as the appendix)")
    try:
        result, info = identify_run(
            s.runs_dir / f"{run_id}.mcap", "flexible", fix={"m_t": 1.481}, t_max_s=3.5
        )
    except LsctlError as err:
        s.say(f"  system ID failed: {err.message}")
        return {"error": err.message}
    out = {**result.as_dict(), "run_id": run_id, **info}
    params = out.get("params", {})
    s.say("  " + ", ".join(f"{k} {v:.4g}" for k, v in params.items()))
    return out


def tune(client: HostClient, cfg: TuneConfig, progress: Progress = print) -> TuneResult:
    """Run the whole procedure on a live target through the host.

    Parameters
    ----------
    client : HostClient
        Client of the host (token set for mutating calls).
    cfg : TuneConfig
        What to do.
    progress : callable
        Receives one line of progress text per step.

    Returns
    -------
    TuneResult
        Measured modes, the deployed shaper, per-load vibration, system ID, run ids.

    Raises
    ------
    StateError
        A move failed or the target faulted (the message says which move and why).
    """
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = _Session(client, cfg, progress)
    progress(f"target {s.target}: deploying controller {cfg.controller['name']}, no shaper")
    client.upload("controller", cfg.controller)
    client.deploy(s.target, controller=cfg.controller["name"], clear_shaper=True)

    preliminary = _step_test(s) if cfg.step_test else None
    if cfg.measure_modes:
        modes, modes_source = _measure_modes(s), "measured by free response"
    else:
        modes = [
            {"tip_mass_kg": m, "damped_freq_hz": fd, "zeta": z}
            for m, (fd, z) in zip(
                (cfg.mode_loads_kg[0], cfg.mode_loads_kg[-1]), SEED_TABLE3_MODES, strict=True
            )
        ]
        modes_source = "the seed's Table 3 (not measured)"
        progress(f"modes: {modes_source}")

    shaper, why = _design(cfg, modes)
    if preliminary and preliminary.get("closed_loop_modes"):
        shaper, rigid_why = cover_rigid_modes(
            shaper, preliminary["closed_loop_modes"], cfg.rigid_v_tol
        )
        why = f"{why}; {rigid_why}"
    progress(f"shaper {shaper.name}: {why}")
    client.upload("shaper", dump_yaml(shaper))
    (out_dir / f"{shaper.name}.yaml").write_text(dump_yaml(shaper), encoding="utf-8")
    shaper_info = client.get_item("shaper", shaper.name)

    loads = _verify(s, shaper.name)
    sysid = _identify(s, loads[0].unshaped_run_id) if cfg.sysid else None
    result = TuneResult(
        modes=modes,
        modes_source=modes_source,
        preliminary=preliminary,
        shaper={
            "name": shaper.name,
            "modes": [m.model_dump(mode="json", exclude_none=True) for m in shaper.modes],
            "impulses": shaper_info.get("impulses"),
            "duration_s": shaper_info.get("duration_s"),
        },
        shaper_explanation=why,
        loads=loads,
        sysid=sysid,
        runs=list(s.runs),
        report_dir=str(out_dir),
    )
    (out_dir / "tune.json").write_text(
        json.dumps({**result.table(), "loads_detail": [asdict(r) for r in loads]}, indent=2),
        encoding="utf-8",
    )
    return result
