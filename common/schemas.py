"""Pydantic schemas of the files a user writes (YAML) and of the wire messages.

Every file states its ``kind`` and may state ``schema_version`` (default: the
current one). Unknown keys are errors. A file newer than this parser is refused
with both versions in the message.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic import ValidationError as PydanticValidationError

from common import lab_defaults as _lab
from common.errors import SchemaVersionError, ValidationError
from common.pydantic_errors import validation_error

__all__ = [
    "SCHEMA_VERSION",
    "SIM_TRUE_PARAM_KEYS",
    "AccelerometerParams",
    "AmplifierParams",
    "ControllerFile",
    "DeployCommand",
    "EncoderParams",
    "FileModel",
    "FrictionParams",
    "LimitsFile",
    "ModeSpec",
    "MoveCommand",
    "MoveRequest",
    "PlantFile",
    "ShaperFile",
    "SimParams",
    "StatusMsg",
    "StepParams",
    "SupportModeParams",
    "WatchdogParams",
    "dump_yaml",
    "load_document",
    "load_documents",
    "load_yaml_documents",
    "parse_document",
]

SCHEMA_VERSION = 1

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FileModel(_Strict):
    """Common header of every user file."""

    schema_version: int = Field(SCHEMA_VERSION, ge=1)
    name: Name


# --------------------------------------------------------------------------- shapers

ShaperMethod = Literal[
    "zv", "zvd", "zvdd", "mzv", "ei", "2hump-ei", "3hump-ei", "um-zv", "um-zvd", "si", "custom"
]


class Impulse(_Strict):
    """One impulse of a custom shaper."""

    time_s: NonNegFloat
    amplitude: FiniteFloat


class ModeSpec(_Strict):
    """One mode to suppress and the method that suppresses it.

    Exactly one of ``freq_hz`` (undamped natural frequency) and ``damped_freq_hz``
    (what a period measurement gives) is required, except for ``custom`` which
    takes ``impulses`` and for ``si`` which takes ``band_hz``.
    """

    method: ShaperMethod
    freq_hz: PositiveFloat | None = None
    damped_freq_hz: PositiveFloat | None = None
    zeta: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.0
    v_tol: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] | None = None
    band_hz: tuple[PositiveFloat, PositiveFloat] | None = None
    impulses: list[Impulse] | None = None

    @model_validator(mode="after")
    def _check_mode(self) -> ModeSpec:
        if self.method == "custom":
            if not self.impulses:
                raise ValueError("method 'custom' needs a non-empty 'impulses' list")
            return self
        if self.impulses is not None:
            raise ValueError(f"'impulses' is only for method 'custom', not {self.method!r}")
        if self.method == "si":
            if self.band_hz is None and (self.freq_hz is None) == (self.damped_freq_hz is None):
                raise ValueError("method 'si' needs 'band_hz' [low, high] or one frequency")
            if self.band_hz is not None and not self.band_hz[0] < self.band_hz[1]:
                raise ValueError(
                    f"band_hz {list(self.band_hz)} must be [low, high] with low < high"
                )
            return self
        if (self.freq_hz is None) == (self.damped_freq_hz is None):
            raise ValueError("give exactly one of 'freq_hz' and 'damped_freq_hz'")
        if self.band_hz is not None:
            raise ValueError(f"'band_hz' is only allowed with method 'si', not {self.method!r}")
        return self

    @staticmethod
    def natural_from_damped(damped_freq_hz: float, zeta: float) -> float:
        """Undamped natural frequency [Hz] of a mode: f_n = f_d / sqrt(1 - ζ²).

        The one place lsctl converts between the two (with :meth:`damped_from_natural`).
        """
        return damped_freq_hz / math.sqrt(1.0 - zeta * zeta)

    @staticmethod
    def damped_from_natural(freq_hz: float, zeta: float) -> float:
        """Damped natural frequency [Hz] of a mode: f_d = f_n sqrt(1 - ζ²)."""
        return freq_hz * math.sqrt(1.0 - zeta * zeta)

    @property
    def natural_freq_hz(self) -> float:
        """Undamped natural frequency [Hz] (from ``damped_freq_hz`` when that was given)."""
        if self.freq_hz is not None:
            return self.freq_hz
        if self.damped_freq_hz is not None:
            return self.natural_from_damped(self.damped_freq_hz, self.zeta)
        lo, hi = self.band_hz  # type: ignore[misc]
        return 0.5 * (lo + hi)

    @property
    def damped_hz(self) -> float:
        """Damped natural frequency [Hz] (``damped_freq_hz`` as given when it was)."""
        if self.damped_freq_hz is not None:
            return self.damped_freq_hz
        return self.damped_from_natural(self.natural_freq_hz, self.zeta)


class ShaperFile(FileModel):
    """``kind: shaper`` — modes convolved into one impulse sequence."""

    kind: Literal["shaper"] = "shaper"
    modes: list[ModeSpec] = Field(min_length=1, max_length=8)
    discretization: Literal["exact", "floor"] = "exact"
    description: str = ""


# --------------------------------------------------------------------------- controllers


class ControllerFile(FileModel):
    """``kind: controller`` — a discrete transfer function on base-position error.

    ``num`` and ``den`` are in descending powers of z; u = C(z) e with e = ref - base [m],
    u [V].
    """

    kind: Literal["controller"] = "controller"
    sample_rate_hz: PositiveFloat = _lab.SEED_SAMPLE_RATE_HZ
    form: Literal["tf"] = "tf"
    num: list[FiniteFloat] = Field(min_length=1, max_length=64)
    den: list[FiniteFloat] = Field(min_length=1, max_length=64)
    output_limit_v: PositiveFloat = _lab.OUTPUT_LIMIT_V
    anti_windup: bool = True
    description: str = ""

    @model_validator(mode="after")
    def _check_tf(self) -> ControllerFile:
        if self.den[0] == 0:
            raise ValueError("den[0] (leading coefficient) must be non-zero")
        if len(self.num) > len(self.den):
            raise ValueError(
                f"controller is improper: len(num) {len(self.num)} > len(den) {len(self.den)}"
            )
        return self


# --------------------------------------------------------------------------- plants


class FrictionParams(_Strict):
    """Track friction beyond the linear viscous ``b_b`` (docs/simulated-stage.md).

    F = sign(v)·(coulomb + (stiction − coulomb)·exp(−(v/stribeck)²)) + b_b·v + quad·v·|v|,
    so the effective viscous coefficient is b_b + quad·|v| [N·s/m]; below break-away
    (max(stiction, coulomb)) a base at rest stays stuck.
    """

    coulomb_n: NonNegFloat = 4.0
    stiction_n: NonNegFloat = 6.0
    stribeck_velocity_m_s: PositiveFloat = 0.005
    viscous_quadratic_n_s2_m2: NonNegFloat = 10.0


class AmplifierParams(_Strict):
    """Amplifier and motor: the command saturates at ±``limit_v``.

    ``no_load_speed_m_s``: the amplifier's voltage headroom shrinks with the
    motor's back-EMF, so the force it can drive in the direction of motion falls
    linearly from K_m·limit_v at rest to 0 at this speed (braking is not
    limited). None: an ideal force source.
    """

    limit_v: PositiveFloat = _lab.OUTPUT_LIMIT_V
    no_load_speed_m_s: PositiveFloat | None = 3.5


class EncoderParams(_Strict):
    """Quadrature encoder and counter card: resolution and the card's speed limit."""

    resolution_m: PositiveFloat = 1e-6
    max_speed_m_s: PositiveFloat = _lab.ENCODER_MAX_SPEED_M_S


class AccelerometerParams(_Strict):
    """Piezo accelerometer on the tip: volts = a / calibration + bias + noise.

    ``highpass_hz`` (optional) is the first-order AC-coupling corner of a piezo
    sensor; ``range_v`` is the A/D card's input range (the reading clips there).
    """

    calibration_m_s2_per_v: PositiveFloat = 9.81
    bias_v: FiniteFloat = 0.002
    noise_v_rms: NonNegFloat = 0.01
    highpass_hz: PositiveFloat | None = None
    range_v: PositiveFloat = 10.0


class SupportModeParams(_Strict):
    """The support structure's own mode (the seed saw one near 9–10 Hz).

    The frame is a mass on a spring and damper to ground; the motor force and the
    track friction react on it, and the encoder measures the base relative to it.
    """

    freq_hz: PositiveFloat = 9.5
    zeta: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.03
    mass_kg: PositiveFloat = 60.0


#: Parameters of ``params`` whose true value the simulated stage may override.
SIM_TRUE_PARAM_KEYS = ("m_b", "b_b", "b_t", "k_t", "k_m")


class SimParams(_Strict):
    """What makes the simulated stage behave like the lab's, not like the linear model.

    ``true_params`` are the stage's actual values where the identified model
    (``params``, Table 2) is only approximate; the tip mass is ``tip_mass_kg``
    (None: ``params.m_t``). The defaults are calibrated so that the seed's PD and
    ramp give the seed's results (docs/simulated-stage.md); ``true_params: {}``
    makes the stage follow ``params`` exactly.
    """

    substeps: Annotated[int, Field(ge=1, le=100)] = 1
    friction: FrictionParams = FrictionParams()
    amplifier: AmplifierParams = AmplifierParams()
    encoder: EncoderParams = EncoderParams()
    accelerometer: AccelerometerParams = AccelerometerParams()
    support: SupportModeParams | None = SupportModeParams()
    # true (weighed) tip mass; None: params.m_t
    tip_mass_kg: PositiveFloat | None = _lab.UNLOADED_TIP_MASS_KG
    true_params: dict[str, NonNegFloat] = Field(default_factory=lambda: dict(_lab.SIM_TRUE_PARAMS))
    noise_seed: int = 0

    @model_validator(mode="after")
    def _check_true_params(self) -> SimParams:
        extra = [k for k in self.true_params if k not in SIM_TRUE_PARAM_KEYS]
        if extra:
            raise ValueError(
                f"true_params takes {list(SIM_TRUE_PARAM_KEYS)} (tip mass: tip_mass_kg); "
                f"unknown {extra}"
            )
        for key, value in self.true_params.items():
            if key not in ("b_b", "b_t") and value <= 0:
                raise ValueError(f"true_params.{key} = {value} must be > 0")
        return self


_PLANT_PARAMS = {
    "flexible-two-mass": ("m_b", "m_t", "b_b", "b_t", "k_t", "k_m"),
    "mass-damper": ("m", "b", "k_m"),
}


class PlantFile(FileModel):
    """``kind: plant`` — a linear model (eq. 1 or eq. 3 of the seed) and, optionally,
    the simulated stage's extra physics."""

    kind: Literal["plant"] = "plant"
    model: Literal["flexible-two-mass", "mass-damper"] = "flexible-two-mass"
    params: dict[str, FiniteFloat]
    sim: SimParams | None = None
    description: str = ""

    @model_validator(mode="after")
    def _check_params(self) -> PlantFile:
        want = _PLANT_PARAMS[self.model]
        missing = [k for k in want if k not in self.params]
        extra = [k for k in self.params if k not in want]
        if missing or extra:
            raise ValueError(
                f"model {self.model!r} takes params {list(want)}; "
                + (f"missing {missing}" if missing else "")
                + ("; " if missing and extra else "")
                + (f"unknown {extra}" if extra else "")
            )
        for key, value in self.params.items():
            if key in ("b", "b_b", "b_t"):
                if value < 0:
                    raise ValueError(f"params.{key} = {value} must be >= 0")
            elif value <= 0:
                raise ValueError(f"params.{key} = {value} must be > 0")
        return self


# --------------------------------------------------------------------------- limits


class WatchdogParams(_Strict):
    """What the target does with a move in progress when the host disappears."""

    action: Literal["finish", "stop"] = "stop"
    timeout_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] = 1.0


class LimitsFile(FileModel):
    """``kind: limits`` — what the safety layer enforces every tick."""

    kind: Literal["limits"] = "limits"
    travel_min_m: FiniteFloat = _lab.TRAVEL_MIN_M
    # checked against travel_min_m
    travel_max_m: FiniteFloat = Field(_lab.TRAVEL_MAX_M, validate_default=True)
    velocity_max_m_s: PositiveFloat = _lab.ENCODER_MAX_SPEED_M_S
    accel_max_m_s2: PositiveFloat = _lab.ACCEL_MAX_M_S2
    output_limit_v: PositiveFloat = _lab.OUTPUT_LIMIT_V
    following_error_max_m: PositiveFloat = _lab.FOLLOWING_ERROR_MAX_M
    # A live accelerometer is never bit-identical for long (noise, motion): during a
    # move, this long an unchanged reading trips ``sensor_stuck``; 0 turns the check
    # off (a stage without a tip accelerometer) [s].
    accel_stuck_s: Annotated[float, Field(ge=0, le=60, allow_inf_nan=False)] = 0.2
    watchdog: WatchdogParams = WatchdogParams()

    @field_validator("travel_max_m")
    @classmethod
    def _check_travel(cls, travel_max_m: float, info: ValidationInfo) -> float:
        # a field validator (not a model one), so the error names travel_max_m
        travel_min_m = info.data.get("travel_min_m")
        if travel_min_m is not None and not travel_min_m < travel_max_m:
            raise ValueError(f"travel_min_m {travel_min_m} must be < travel_max_m {travel_max_m}")
        return travel_max_m


# --------------------------------------------------------------------------- wire messages

ProfileName = Literal["ramp", "trapezoid", "scurve", "hold", "chirp", "step"]


class ChirpParams(_Strict):
    """A swept-sine reference about the current position (identification move)."""

    f0_hz: PositiveFloat = 0.5
    f1_hz: PositiveFloat = 10.0
    amplitude_m: PositiveFloat = 0.01
    duration_s: Annotated[float, Field(gt=0, le=600, allow_inf_nan=False)] = 20.0


class StepParams(_Strict):
    """An open-loop voltage step (the seed's preliminary identification).

    The amplifier gets ``voltage_v`` with the controller out of the loop until
    ``duration_s`` has passed or the base has reached the move's ``position_m``,
    whichever comes first; then the loop closes where the base is and holds there.
    """

    voltage_v: FiniteFloat
    duration_s: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 1.0


class MoveRequest(_Strict):
    """A move as a user asks for it (REST ``POST /moves``)."""

    target: Name | None = None
    position_m: FiniteFloat
    profile: ProfileName = "ramp"
    velocity_m_s: PositiveFloat | None = None
    accel_m_s2: PositiveFloat | None = None
    jerk_m_s3: PositiveFloat | None = None
    shaper: Name | None = None
    dwell_s: Annotated[float, Field(ge=0, le=600, allow_inf_nan=False)] = 3.0
    tag: Annotated[str, Field(max_length=200)] = ""
    tip_mass_kg: PositiveFloat | None = None  # simulated stage only
    tip_offset_m: FiniteFloat | None = None  # simulated stage only: initial tip displacement
    chirp: ChirpParams | None = None
    step: StepParams | None = None


class MoveCommand(MoveRequest):
    """A move as the host sends it to the target (``cmd/move``)."""

    move_id: Name
    host_id: Name | None = None  # the host that sent it: its liveliness token is watched


class DeployCommand(_Strict):
    """``cmd/deploy``: any subset, validated together, applied together or not at all."""

    controller: ControllerFile | None = None
    shaper: ShaperFile | None = None
    plant: PlantFile | None = None
    limits: LimitsFile | None = None
    clear_shaper: bool = False


class StatusMsg(BaseModel):
    """Status of one target (published at ~10 Hz, answered on ``cmd/status``)."""

    model_config = ConfigDict(extra="allow")

    stage_id: str
    state: Literal["UNCONFIGURED", "INACTIVE", "ACTIVE", "FINALIZED", "FAULT"]
    t_s: float
    position_m: float | None = None
    fault: dict[str, Any] | None = None
    move: dict[str, Any] | None = None
    last_move: dict[str, Any] | None = None
    active: dict[str, str | None] = Field(default_factory=dict)
    timing: dict[str, Any] = Field(default_factory=dict)
    recorder: dict[str, Any] = Field(default_factory=dict)
    software_version: str = ""


# --------------------------------------------------------------------------- loading

_KINDS: dict[str, type[FileModel]] = {
    "shaper": ShaperFile,
    "controller": ControllerFile,
    "plant": PlantFile,
    "limits": LimitsFile,
}


def parse_document(data: Any, expected_kind: str | None = None) -> FileModel:
    """Validate one already-parsed document (a dict with ``kind``).

    Raises
    ------
    SchemaVersionError
        The document names a schema version newer than :data:`SCHEMA_VERSION`.
    ValidationError
        Anything else: wrong kind, unknown keys, out-of-range values.
    """
    if not isinstance(data, dict):
        raise ValidationError(f"document must be a mapping, got {type(data).__name__}")
    kind = data.get("kind")
    if not isinstance(kind, str) or kind not in _KINDS:
        raise ValidationError(f"kind {kind!r} is not one of {', '.join(_KINDS)}", field="kind")
    if expected_kind is not None and kind != expected_kind:
        raise ValidationError(f"expected kind {expected_kind!r}, got {kind!r}", field="kind")
    version = data.get("schema_version", SCHEMA_VERSION)
    if isinstance(version, int) and not isinstance(version, bool) and version > SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{kind} file has schema_version {version}, newer than this lsctl's "
            f"{SCHEMA_VERSION}; upgrade lsctl",
            field="schema_version",
        )
    try:
        return _KINDS[kind].model_validate(data)
    except PydanticValidationError as err:
        raise validation_error(err, kind) from err


def load_yaml_documents(text: str | bytes) -> list[Any]:
    """The non-empty ``---``-separated documents of a YAML (or JSON) text, as parsed data.

    Raises
    ------
    ValidationError
        The text is not YAML, or holds no document.
    """
    try:
        docs = [d for d in yaml.safe_load_all(text) if d is not None]
    except yaml.YAMLError as err:
        raise ValidationError(f"not valid YAML: {err}") from err
    if not docs:
        raise ValidationError("no document found")
    return docs


def load_documents(text: str | bytes) -> list[FileModel]:
    """Parse a YAML (or JSON) text holding one or more ``---``-separated documents."""
    return [parse_document(d) for d in load_yaml_documents(text)]


def load_document(text: str | bytes, expected_kind: str | None = None) -> FileModel:
    """Parse a YAML text holding exactly one document (of ``expected_kind`` if given)."""
    docs = load_documents(text)
    if len(docs) != 1:
        raise ValidationError(f"expected one document, found {len(docs)}")
    doc = docs[0]
    if expected_kind is not None and doc.kind != expected_kind:  # type: ignore[attr-defined]
        raise ValidationError(
            f"expected kind {expected_kind!r}, got {doc.kind!r}",
            field="kind",  # type: ignore[attr-defined]
        )
    return doc


def dump_yaml(doc: BaseModel) -> str:
    """Serialise a file model to YAML (``kind`` first, defaults left out)."""
    data = doc.model_dump(mode="json", exclude_defaults=True)
    data = {"kind": doc.kind, "schema_version": SCHEMA_VERSION, **data}  # type: ignore[attr-defined]
    return yaml.safe_dump(data, sort_keys=False)
