"""``lsctl tune``: the seed's whole lab procedure, automatically, on a live target.

1. deploy the feedback controller (the seed's PD by default) with no shaper,
   then the seed's preliminary system ID: an open-loop voltage step and the
   mass–damper fit of eq. (1) (Table 1), the mass fixed from the plant file;
2. with ``controller="design"``, a PD (or lead) placed on that model so that the
   verification moves are predicted inside the limits, deployed;
3. free-response identification moves: for each configured tip load, displace
   the tip and record its free response with the compensator running (the
   seed's "Closed-Loop Natural Frequency and Damping Ratio"); measure f_d and ζ
   by log decrement and a damped-sinusoid fit;
4. the unshaped verification moves (one per verification load), each started
   only if it is predicted not to trip (a move predicted to trip is replaced by
   the fastest feasible one of the same distance and profile, or refused);
5. system ID of the flexible model from those unshaped moves (each run's tip
   mass known);
6. design the shaper: the seed's ZV at the first (unloaded) mode convolved with
   ZVD at the last (loaded) mode, plus a ZV at the rigid-body closed-loop mode
   it leaves; deploy it; the shaped verification moves, checked the same way;
7. write ``tune.json`` (the runs are in ``out_dir/runs``).

All traffic goes through the host's REST API (:class:`host.http_client.HostClient`);
the decisions are the pipeline's (:mod:`pipelines.tune_decisions`,
:mod:`pipelines.move_feasibility`, :mod:`pipelines.controller_choice`); the
steps are in :mod:`host.tune_steps`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from common.checks import positive
from common.errors import ValidationError
from common.lab_defaults import MODE_LOADS_KG, TABLE3_MODES, VERIFY_LOADS_KG, seed_controller_doc
from common.schemas import dump_yaml
from host.http_client import HostClient
from pipelines.move_feasibility import MoveMargins
from pipelines.tune_decisions import check_not_clipped, cover_rigid_modes, rigid_modes

__all__ = [
    "LoadResult",
    "TuneConfig",
    "TuneResult",
    "check_not_clipped",
    "cover_rigid_modes",
    "rigid_modes",
    "tune",
]

_METHODS = ("seed", "auto")
#: ``lsctl tune``'s shaper choice when none is given (TuneConfig, the CLI, POST /tune).
DEFAULT_METHOD = "auto"
_PROFILES = ("ramp", "trapezoid", "scurve")
_CONTROLLER_MODES = ("keep", "design")
#: Largest initial tip displacement [m]: twice the seed's 10.1 cm unshaped baseline.
_MAX_PLUCK_M = 0.2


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
    distance_m : float
        The verification moves' length [m] (the seed: 1 m), alternating directions.
    velocity_m_s : float
        Their velocity [m/s] (the seed: 1 m/s); with ``velocity_auto`` the fastest
        it may be.
    velocity_auto : bool
        True: a verification move predicted to trip is replaced by the fastest
        feasible one of the same distance and profile (the report says so).
        False: it is refused (``LimitError`` naming the limit, the predicted
        value and the feasible velocity).
    profile : {"ramp", "trapezoid", "scurve"}
        The verification moves' profile (accel and jerk at the target's defaults).
    controller_mode : {"keep", "design"}
        ``keep``: run with ``controller``. ``design``: place a PD (or lead,
        ``design_form``) on the step test's model so that the predicted
        verification moves stay within limits with margin, and deploy it
        before the mode measurement (needs ``step_test``).
    design_form : {"pd", "lead"}
    design_zeta : float
        Damping ratio of the designed closed-loop pair.
    encoder_max_speed_m_s : float, optional
        The encoder card's speed limit [m/s]; None: the plant file's
        ``sim.encoder.max_speed_m_s`` (read from the first run), else 1.25.
    no_load_speed_m_s : float, optional
        The amplifier's back-EMF line: the speed at which it has no driving force
        left [m/s] (a data-sheet value); None: the plant file's
        ``sim.amplifier.no_load_speed_m_s``, else an ideal amplifier (which
        over-predicts the speed of a move that saturates it).
    speed_margin, following_margin : float
        A move is started only if its predicted peak base speed is at most
        (1 − speed_margin) × the speed limit, its peak following error at most
        (1 − following_margin) × following_error_max_m.
    pluck_m : float
        Initial tip displacement of the free responses [m]. The default, 5 cm, is of
        the order of a move's residual vibration (the seed's unshaped baseline:
        10.1 cm): with track friction the decay depends on the amplitude, and a
        1 cm pluck barely moves the base.
    mode_regime : {"first", "primary"}
        Which decay regime of each free response the shaper is designed for
        (:func:`pipelines.free_response.design_regime`).
    free_response_s : float
        Recording length of a free response [s].
    dwell_s : float
        Recording after a verification move's reference arrived [s].
    method : {"seed", "auto"}
        ``seed``: ZV at the first measured mode ⊗ ZVD at the last (and a ZV at the
        rigid-body mode it leaves); ``auto``: the model-based choice on the
        identified flexible model (:func:`pipelines.shaper_choice.choose_shaper`:
        the shortest candidate predicted to remove ≥ 96 % at every load), the
        seed's when no model was identified.
    measure_modes : bool
        False: skip the free responses and use the seed's Table 3 values.
    step_test : bool
        Begin with the seed's preliminary identification (open-loop voltage step,
        mass–damper fit of eq. (1)); its model closed with the controller gives the
        rigid-body closed-loop mode, and it is the model moves are predicted on.
    rigid_v_tol : float
        The shaper gets a ZV at the rigid-body mode when it leaves more than this
        residual vibration there [-].
    step_voltage_v, step_s, step_distance_m : float
        The step's largest voltage magnitude [V] (lowered if predicted to trip),
        longest duration [s] and farthest travel [m].
    sysid : bool
        Identify the flexible model from the unshaped verification runs.
    shaper_name : str
        Registry name of the designed shaper.
    """

    out_dir: Path
    target: str | None = None
    mode_loads_kg: Sequence[float] = MODE_LOADS_KG
    verify_loads_kg: Sequence[float] = VERIFY_LOADS_KG
    distance_m: float = 1.0
    velocity_m_s: float = 1.0
    velocity_auto: bool = True
    profile: str = "ramp"
    controller_mode: str = "keep"
    design_form: str = "pd"
    design_zeta: float = 0.7
    encoder_max_speed_m_s: float | None = None
    no_load_speed_m_s: float | None = None
    speed_margin: float = 0.1
    following_margin: float = 0.3
    pluck_m: float = 0.05
    mode_regime: str = "first"
    free_response_s: float = 8.0
    dwell_s: float = 3.0
    method: str = DEFAULT_METHOD
    measure_modes: bool = True
    step_test: bool = True
    step_voltage_v: float = 2.0
    step_s: float = 1.5
    step_distance_m: float = 0.6
    rigid_v_tol: float = 0.05
    sysid: bool = True
    shaper_name: str = "tuned"
    controller: dict[str, Any] = field(default_factory=seed_controller_doc)

    def __post_init__(self) -> None:
        from pipelines.controller_choice import DESIGN_FORMS
        from pipelines.free_response import DESIGN_REGIMES

        for name, value, allowed in (
            ("method", self.method, _METHODS),
            ("mode_regime", self.mode_regime, DESIGN_REGIMES),
            ("profile", self.profile, _PROFILES),
            ("controller_mode", self.controller_mode, _CONTROLLER_MODES),
            ("design_form", self.design_form, DESIGN_FORMS),
        ):
            if value not in allowed:
                raise ValidationError(
                    f"{name} {value!r} is not one of {', '.join(allowed)}", field=name
                )
        for name in ("mode_loads_kg", "verify_loads_kg"):
            loads = tuple(getattr(self, name))
            if not loads or not all(math.isfinite(m) and m > 0.0 for m in loads):
                raise ValidationError(
                    f"{name} {list(loads)} must be one or more finite tip masses > 0 kg",
                    field=name,
                )
        for name in (
            "step_voltage_v", "step_s", "step_distance_m", "rigid_v_tol", "distance_m",
            "velocity_m_s",
        ):  # fmt: skip
            positive(name, getattr(self, name))
        for name in ("encoder_max_speed_m_s", "no_load_speed_m_s"):
            if getattr(self, name) is not None:
                positive(name, getattr(self, name))
        for name in ("speed_margin", "following_margin"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValidationError(f"{name} {value} is outside [0, 1)", field=name)
        if not 0.0 < self.design_zeta < 1.0:
            raise ValidationError(
                f"design_zeta {self.design_zeta} is outside (0, 1)", field="design_zeta"
            )
        if self.controller_mode == "design" and not self.step_test:
            raise ValidationError(
                "controller_mode 'design' needs the step test's model (step_test)",
                field="controller_mode",
            )
        if not 0.0 < self.pluck_m <= _MAX_PLUCK_M:
            raise ValidationError(
                f"pluck_m {self.pluck_m} m is outside (0, {_MAX_PLUCK_M}] m", field="pluck_m"
            )

    def margins(self) -> MoveMargins:
        """The margins moves are checked with."""
        return MoveMargins(speed_frac=self.speed_margin, following_frac=self.following_margin)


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
    controller: dict[str, Any] = field(default_factory=dict)
    moves: dict[str, Any] = field(default_factory=dict)
    truth: dict[str, float] | None = None
    shaper_choice: dict[str, Any] | None = None

    def table(self) -> dict[str, Any]:
        """The demo's ``--json`` shape, docs/cli.md#demo (plus ``modes``, ``sysid``, ``controller``,
        ``moves`` (the verification move and every feasibility check) and ``truth``)."""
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
            "controller": self.controller,
            "moves": self.moves,
            "truth": self.truth,
            "shaper_choice": self.shaper_choice,
        }


Progress = Callable[[str], None]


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
    LimitError
        A move is predicted to trip and cannot be replaced (an explicit velocity,
        or no feasible one): the message names the limit, the predicted value and
        the feasible velocity. Nothing was started for it.
    StateError
        A move failed or the target faulted (the message says which move and why).
    """
    from host import tune_steps as steps
    from host.tune_session import MoveGuard, TuneSession

    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = TuneSession(client, cfg, progress)
    controller = dict(cfg.controller)
    progress(f"target {s.target}: deploying controller {controller['name']}, no shaper")
    client.upload("controller", controller)
    client.deploy(s.target, controller=controller["name"], clear_shaper=True)
    guard = MoveGuard.for_status(s.status(), controller, cfg.margins(), cfg.encoder_max_speed_m_s)
    lim = guard.limits
    progress(
        f"limits: speed {lim.speed_max_m_s:g} m/s ({lim.speed_limit_name}; encoder: "
        f"{guard.encoder_source}), following error {lim.following_error_max_m:g} m, "
        f"travel [{lim.travel_min_m:g}, {lim.travel_max_m:g}] m"
    )

    preliminary = steps.step_test(s, guard) if cfg.step_test else None
    if not guard.models:  # no step test (or its fit failed): the plant file's model
        guard.models = [steps.plant_file_model()]
    controller_info: dict[str, Any] = {"mode": cfg.controller_mode, "name": controller["name"]}
    if cfg.controller_mode == "design":
        controller, controller_info = steps.design_and_deploy(s, guard, preliminary)
    if preliminary and "m" in preliminary.get("params", {}):
        preliminary["closed_loop_modes"] = rigid_modes(preliminary["params"], controller)
        for m in preliminary["closed_loop_modes"]:
            progress(
                f"  closed loop with {controller['name']}: rigid-body mode f_d "
                f"{m['damped_freq_hz']:.3f} Hz, zeta {m['zeta']:.3f}"
            )

    if cfg.measure_modes:
        modes, modes_source = steps.measure_modes(s, guard), "measured by free response"
    else:
        modes = [
            {"tip_mass_kg": m, "damped_freq_hz": fd, "zeta": z}
            for m, (fd, z) in zip(
                (cfg.mode_loads_kg[0], cfg.mode_loads_kg[-1]), TABLE3_MODES, strict=True
            )
        ]
        modes_source = "the seed's Table 3 (not measured)"
        progress(f"modes: {modes_source}")
    steps.add_spring_model(s, guard, preliminary, modes, controller)

    moves = steps.choose_velocity(s, guard)
    unshaped = steps.verify(s, guard, moves, shaper=None)
    sysid = steps.identify(s, guard, unshaped, modes, controller) if cfg.sysid else None

    s.guard_no_load_speed_m_s = guard.no_load_speed_m_s
    shaper, why, choice = steps.design_shaper(s, cfg, modes, preliminary, sysid, controller)
    progress(f"shaper {shaper.name}: {why}")
    client.upload("shaper", dump_yaml(shaper))
    (out_dir / f"{shaper.name}.yaml").write_text(dump_yaml(shaper), encoding="utf-8")
    shaper_info = client.get_item("shaper", shaper.name)
    shaped = steps.verify(s, guard, moves, shaper=shaper)
    loads = steps.load_results(unshaped, shaped)
    shaper_choice = steps.compare_choice(choice, loads)
    moves["checks"] = guard.checks
    moves["limits"] = {
        **asdict(guard.limits),
        "encoder_source": guard.encoder_source,
        "no_load_speed_m_s": guard.no_load_speed_m_s,
        "amplifier_source": guard.amplifier_source,
    }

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
        controller=controller_info,
        moves=moves,
        truth=s.truth,
        shaper_choice=shaper_choice,
    )
    (out_dir / "tune.json").write_text(
        json.dumps({**result.table(), "loads_detail": [asdict(r) for r in loads]}, indent=2),
        encoding="utf-8",
    )
    return result
