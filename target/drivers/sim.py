"""The simulated stage as a driver (``sim``, the default): :class:`target.sim_plant.SimPlant`
behind the :class:`~target.drivers.base.Driver` contract.

What it simulates and, as importantly, what it does not (cogging, motor
electrical dynamics, thermal drift, cable drag, current-limit dynamics,
accelerometer cross-axis sensitivity, encoder index/homing, A/D quantisation
and the loop's own timing jitter: the plant advances exactly one period per
``write``) is listed in docs/simulated-stage.md.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import ValidationError
from common.schemas import PlantFile, load_document
from target.drivers.base import Driver, PreparedRun, Sensors
from target.sim_plant import FAULT_KINDS, SimPlant, TipMass, default_plant

__all__ = ["FAULT_KINDS", "SimDriver"]


def _as_plant(plant: PlantFile | str | Path | None) -> PlantFile:
    if plant is None:
        return default_plant()
    if isinstance(plant, PlantFile):
        return plant
    path = Path(plant)
    try:
        text = path.read_text()
    except OSError as err:
        raise ValidationError(f"plant file {path}: {err}", field="plant") from err
    return load_document(text, expected_kind="plant")  # type: ignore[return-value]


class SimDriver(Driver):
    """The simulated stage: the plant advances one loop period per :meth:`write`.

    Parameters
    ----------
    plant : PlantFile or path, optional
        A ``flexible-two-mass`` plant with its ``sim`` section (default:
        :func:`target.sim_plant.default_plant`, as ``examples/sim-stage.yaml``).
    start_m : float
        Base position at :meth:`open` [m].
    """

    name = "sim"

    def __init__(self, plant: PlantFile | str | Path | None = None, *, start_m: float = 0.0):
        super().__init__()
        self.plant_file = _as_plant(plant)
        self.start_m = float(start_m)
        self.plant: SimPlant | None = None
        # validate now so that a bad plant fails at construction, not at open
        SimPlant(self.plant_file, 1000.0)

    # ------------------------------------------------------------------ sim-only knobs

    def prepare_run(
        self, *, tip_mass_kg: float | None = None, tip_offset_m: float | None = None
    ) -> PreparedRun:
        """Validate the knobs and discretise the plant for ``tip_mass_kg`` [kg] (any thread).

        The expensive part of a tip mass change (the matrix exponential) is done
        here, so :meth:`configure_run` on the loop's thread only swaps it in.

        Raises
        ------
        ValidationError
            A non-positive mass; the driver is not open.
        """
        plant = self._require_plant()
        data = plant.prepare_tip_mass(tip_mass_kg) if tip_mass_kg is not None else None
        return PreparedRun(tip_mass_kg=tip_mass_kg, tip_offset_m=tip_offset_m, data=data)

    def _apply_run(self, prepared: PreparedRun) -> None:
        """Set the true tip mass and/or displace the tip with the base at rest (O(1)).

        ``tip_offset_m`` holds the base where it is, stops it and the tip, and
        displaces the tip relative to the base (the seed's free-response tests).
        ``tip_mass_kg`` keeps the state. Call between ticks, not during a move.
        """
        plant = self._require_plant()
        if prepared.tip_mass_kg is not None:
            tip = prepared.data
            if not isinstance(tip, TipMass):
                tip = plant.prepare_tip_mass(prepared.tip_mass_kg)
            plant.apply_tip_mass(tip)
        if prepared.tip_offset_m is not None:
            plant.displace_tip(prepared.tip_offset_m)
        self._copy_out(self.sensors)

    def inject_fault(self, kind: str, *, counts: int = 1000) -> None:
        """Inject a sensor fault: ``encoder-glitch`` (a jump of ``counts`` counts),
        ``accel-stuck``, ``nan`` (encoder reads NaN) or ``clear``.

        Raises
        ------
        ValidationError
            Unknown ``kind`` (the message lists :data:`FAULT_KINDS`); driver not open.
        """
        plant = self._require_plant()
        plant.inject_fault(kind, counts=counts)
        self._copy_out(self.sensors)

    def set_plant(self, plant: PlantFile) -> None:
        """Replace the simulated stage's physics (between moves); position is kept.

        Raises
        ------
        ValidationError
            Not a ``flexible-two-mass`` plant.
        """
        new = SimPlant(plant, self.sample_rate_hz or 1000.0)
        if self.plant is not None:
            new.reset(base_m=self.plant.base_true_m)
            self._use(new)
            self._copy_out(self.sensors)
        self.plant_file = plant

    # ------------------------------------------------------------------ Driver hooks

    def _require_plant(self) -> SimPlant:
        if self.plant is None:
            raise ValidationError(f"driver {self.name!r} is not open", field="driver")
        return self.plant

    def _open(self, sample_rate_hz: float) -> None:
        self._use(SimPlant(self.plant_file, sample_rate_hz))
        self.plant.reset(base_m=self.start_m)
        self._copy_out(self.sensors)

    def _use(self, plant: SimPlant) -> None:
        self.plant = plant
        self._write = plant.step  # the plant's step is the write hook: one call less per tick

    def _copy_out(self, s: Sensors) -> None:
        p = self.plant
        s.base_m = p.base_m
        s.accel_v = p.accel_v
        s.tip_m = p.tip_m
        s.base_true_m = p.base_true_m
        s.ok = p.ok
        s.reason = p.reason

    def _read(self, sensors: Sensors) -> None:
        self._copy_out(sensors)

    def _write(self, u_v: float) -> None:
        self.plant.step(u_v)

    def _set_enabled(self, enabled: bool) -> None:
        pass  # the base class applies 0 V while disabled

    def _close(self) -> None:
        self.plant = None
