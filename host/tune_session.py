"""The state of one ``lsctl tune`` procedure: the client, the target, the runs, the guard.

Every move tune makes goes through :meth:`TuneSession.move`, which pulls the
run into the report directory. :class:`MoveGuard` holds what tune knows of the
stage's limits (the deployed limits file from status, the encoder's speed limit)
and the models a move is predicted on; :meth:`MoveGuard.check` refuses a move
predicted to trip, naming the limit, the predicted value and, for a
verification move, the fastest feasible velocity.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from common.errors import LimitError, StateError
from common.schemas import EncoderParams, LimitsFile
from host.http_client import HostClient
from pipelines.move_feasibility import (
    LoopController,
    MoveLimits,
    MoveMargins,
    MovePeaks,
    StageModel,
    Violation,
    check_peaks,
)

__all__ = ["MoveGuard", "TuneSession"]

Progress = Callable[[str], None]

#: Kept from the travel limits by the ends of the verification moves, at least [m].
_TRAVEL_ROOM_M = 0.05


class TuneSession:
    """One client, one target, where the stage is, the runs pulled so far."""

    def __init__(self, client: HostClient, cfg: Any, progress: Progress) -> None:
        self.client = client
        self.cfg = cfg
        self.say = progress
        self.runs_dir = Path(cfg.out_dir) / "runs"
        self.target = client.wait_online(cfg.target, timeout_s=30.0)
        self.runs: list[str] = []
        self.driver: str | None = None
        self.plant_text: str | None = None
        self.truth: dict[str, float] | None = None
        self.free_response_runs: list[str] = []
        self.velocity_m_s = float(cfg.velocity_m_s)
        self.guard_no_load_speed_m_s: float | None = None

    def learn(self, meta: dict[str, Any]) -> None:
        """What a run's metadata tells about the stage: its driver, its plant file and,
        on a simulated stage, the simulator's truth (the plant file's ``sim``)."""
        from pipelines.tune_decisions import sim_truth

        if self.plant_text is not None:
            return
        self.driver = meta.get("driver") or None
        self.plant_text = meta.get("plant") or None
        self.truth = sim_truth(self.plant_text, self.driver)

    def status(self) -> dict[str, Any]:
        """The target's status; a FAULT is an error naming it."""
        status = self.client.status(self.target)
        if status.get("state") == "FAULT":
            raise StateError(f"target {self.target} is in FAULT: {status.get('fault')}")
        return status

    def position_m(self) -> float:
        pos = self.status().get("position_m")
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

    def settle_fields(self) -> dict[str, Any]:
        """Fields that start a move with the tip at rest on the base.

        On the simulated stage the tip is stopped by hand (``tip_offset_m`` 0, as
        the lab steadied the tip between runs); a lightly damped tip would
        otherwise still ring from the previous move (ζ 0.004 keeps 89 % of it
        after 3 s at 1.6 Hz) and the move would measure that too.
        """
        return {"tip_offset_m": 0.0} if self.driver == "sim" else {}

    def ends_m(self, distance_m: float, limits: MoveLimits) -> tuple[float, float]:
        """The two ends of the verification moves [m]: centred in the travel, so that the
        base has the same room to overshoot either end."""
        lo, hi = limits.travel_min_m, limits.travel_max_m
        if distance_m > hi - lo - 2.0 * _TRAVEL_ROOM_M:
            raise LimitError(
                f"a verification move of {distance_m:g} m does not fit the travel "
                f"[{lo:g}, {hi:g}] m with {_TRAVEL_ROOM_M:g} m to spare each side: give a "
                "shorter --move-m",
                field="distance_m",
            )
        centre = 0.5 * (lo + hi)
        return centre - 0.5 * distance_m, centre + 0.5 * distance_m

    def goal_m(self, start_m: float, distance_m: float, limits: MoveLimits) -> float:
        """The other end of the verification moves from ``start_m`` (they alternate)."""
        a, b = self.ends_m(distance_m, limits)
        return a if abs(start_m - b) < abs(start_m - a) else b

    def nearest_end_m(self, position_m: float, distance_m: float, limits: MoveLimits) -> float:
        """The end of the verification moves nearest ``position_m``."""
        a, b = self.ends_m(distance_m, limits)
        return a if abs(position_m - a) <= abs(position_m - b) else b


@dataclass
class MoveGuard:
    """What tune checks a move against, and the models it predicts it on.

    Attributes
    ----------
    limits_file : LimitsFile
        The limits the target has deployed (status ``limits_file``).
    encoder_max_speed_m_s : float
        The encoder card's speed limit [m/s] (trip ``encoder_overspeed``).
    margins : MoveMargins
    controller : LoopController
        The controller deployed now.
    models : list of StageModel
        The models a move is predicted on (the worst counts).
    encoder_source : str
        Where the encoder's speed limit came from.
    checks : list of dict
        Every check made (for the report).
    """

    limits_file: LimitsFile
    encoder_max_speed_m_s: float
    margins: MoveMargins
    controller: LoopController
    models: list[StageModel] = field(default_factory=list)
    encoder_source: str = ""
    no_load_speed_m_s: float | None = None
    amplifier_source: str = "unknown: an ideal amplifier (no back-EMF line) is assumed"
    checks: list[dict[str, Any]] = field(default_factory=list)

    @property
    def limits(self) -> MoveLimits:
        """The deployed limits with the encoder's speed limit."""
        return MoveLimits.from_limits(self.limits_file, self.encoder_max_speed_m_s)

    @classmethod
    def for_status(
        cls,
        status: dict[str, Any],
        controller: dict[str, Any],
        margins: MoveMargins,
        encoder_max_speed_m_s: float | None,
        plant_text: str | None = None,
    ) -> MoveGuard:
        """From the target's status (its deployed limits) and the encoder's speed limit.

        The encoder limit is ``encoder_max_speed_m_s`` when given, else the
        ``sim.encoder.max_speed_m_s`` of the plant file the target runs (from a
        run's metadata, ``plant_text``), else the encoder card's default, 1.25 m/s
        (the PC-QUAD04's).
        """
        from host.deploy import known_limits

        speed, source = _encoder_limit(encoder_max_speed_m_s, plant_text)
        ctrl = LoopController.from_document(controller)
        return cls(known_limits(status), speed, margins, ctrl, [], source)

    def update_ratings(
        self, plant_text: str | None, encoder_m_s: float | None, no_load_m_s: float | None
    ) -> None:
        """Re-read the encoder's and the amplifier's ratings once a run's plant file is known.

        The amplifier's back-EMF line (its no-load speed [m/s]) is ``no_load_m_s`` when
        given, else the plant file's ``sim.amplifier.no_load_speed_m_s``; unknown, the
        prediction assumes an ideal amplifier, which over-predicts the speed of a move
        that saturates it.
        """
        self.encoder_max_speed_m_s, self.encoder_source = _encoder_limit(encoder_m_s, plant_text)
        if no_load_m_s is not None:
            self.no_load_speed_m_s, self.amplifier_source = no_load_m_s, "--no-load-speed"
            return
        plant = _plant(plant_text)
        if plant is not None and plant.sim is not None:
            v_nl = plant.sim.amplifier.no_load_speed_m_s
            self.no_load_speed_m_s = v_nl
            self.amplifier_source = (
                f"the plant file's sim.amplifier.no_load_speed_m_s ({plant.name})"
                if v_nl
                else f"an ideal amplifier (the plant file {plant.name} says so)"
            )

    def with_ratings(self, model: StageModel) -> StageModel:
        """``model`` with the amplifier's back-EMF line, when it is known and the model
        does not have one."""
        if model.no_load_speed_m_s is None and self.no_load_speed_m_s:
            return replace(model, no_load_speed_m_s=self.no_load_speed_m_s)
        return model

    def predict(
        self, what: Callable[[StageModel], MovePeaks], models: Sequence[StageModel] | None = None
    ) -> list[MovePeaks]:
        """``what`` on each model (the guard's by default), with the amplifier's ratings."""
        return [what(self.with_ratings(m)) for m in (self.models if models is None else models)]

    def violations(self, peaks: Sequence[MovePeaks]) -> list[Violation]:
        return check_peaks(peaks, self.limits, self.margins)

    def record(self, label: str, peaks: Sequence[MovePeaks], violations: Sequence[Violation],
               **extra: Any) -> dict[str, Any]:  # fmt: skip
        """Keep one check for the report (the worst of the peaks per quantity)."""
        entry = {
            "move": label,
            "peak_speed_m_s": max(p.peak_speed_m_s for p in peaks),
            "peak_error_m": max(p.peak_error_m for p in peaks),
            "peak_command_v": max(p.peak_command_v for p in peaks),
            "saturated_s": max(p.saturated_s for p in peaks),
            "travel_m": [min(p.min_m for p in peaks), max(p.max_m for p in peaks)],
            "models": sorted({p.model for p in peaks}),
            "violations": [v.message() for v in violations],
            **extra,
        }
        self.checks.append(entry)
        return entry

    def admit(self, label: str, peaks: Sequence[MovePeaks], *, what: str, field: str,
              hint: str = "", **extra: Any) -> None:  # fmt: skip
        """Check a move's predicted ``peaks``, keep the check, refuse it if a limit breaks.

        Parameters
        ----------
        label : str
            The move's name in the report.
        peaks : sequence of MovePeaks
            Its prediction on each model.
        what : str
            How the refusal names the move (``"<what> not started: ..."``).
        field : str
            The option the refusal names.
        hint : str
            Appended to the refusal (what the operator can change).
        **extra
            Kept with the check (the move's velocity, pluck, ...).

        Raises
        ------
        LimitError
            Naming ``field`` and each limit the prediction breaks, with the margin.
        """
        viol = self.violations(peaks)
        self.record(label, peaks, viol, **extra)
        if viol:
            raise LimitError(
                f"{what} not started: " + "; ".join(v.message() for v in viol) + hint,
                field=field,
            )


def _plant(plant_text: str | None) -> Any:
    """The plant file of a run's metadata, or None."""
    from common.errors import ValidationError
    from common.schemas import load_document

    if not plant_text:
        return None
    try:
        return load_document(plant_text, expected_kind="plant")
    except ValidationError:
        return None


def _encoder_limit(given: float | None, plant_text: str | None) -> tuple[float, str]:
    if given is not None:
        return float(given), "--encoder-max-speed"
    if plant_text:
        plant = _plant(plant_text)
        if plant is not None and plant.sim is not None:
            return float(plant.sim.encoder.max_speed_m_s), (
                f"the plant file's sim.encoder.max_speed_m_s ({plant.name})"
            )
    return float(EncoderParams().max_speed_m_s), "the encoder card's default (PC-QUAD04)"
