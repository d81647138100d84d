"""Physical parameter sets of the seed's two linear plant models.

The flexible two-mass model is eq. (3) of the seed (Table 2 gives the defaults);
the mass–damper is eq. (1) (Table 1 gives the defaults). All values SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from common.errors import ValidationError
from common.lab_defaults import TABLE1_PARAMS, TABLE2_PARAMS
from common.schemas import PlantFile

__all__ = ["FlexibleParams", "MassDamperParams", "PlantParams", "params_from_plant"]


def _check_positive(obj: object, nonneg: tuple[str, ...]) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if not math.isfinite(value):
            raise ValidationError(f"params.{f.name} = {value} must be finite", field=f.name)
        if f.name in nonneg:
            if value < 0:
                raise ValidationError(f"params.{f.name} = {value} must be >= 0", field=f.name)
        elif value <= 0:
            raise ValidationError(f"params.{f.name} = {value} must be > 0", field=f.name)


@dataclass(frozen=True)
class FlexibleParams:
    """Flexible two-mass model, eq. (3) of the seed; defaults are its Table 2.

    Parameters
    ----------
    m_b : float
        Base mass [kg].
    m_t : float
        Tip mass [kg] (1.5 unloaded in Table 2; 1.481 weighed in the appendix).
    b_b : float
        Base–track viscous damping [N·s/m].
    b_t : float
        Base–tip (spring) damping [N·s/m].
    k_t : float
        Base–tip spring rate [N/m].
    k_m : float
        Amplifier/motor gain K_m = K_a K_t [N/V].
    """

    m_b: float = TABLE2_PARAMS["m_b"]
    m_t: float = TABLE2_PARAMS["m_t"]
    b_b: float = TABLE2_PARAMS["b_b"]
    b_t: float = TABLE2_PARAMS["b_t"]
    k_t: float = TABLE2_PARAMS["k_t"]
    k_m: float = TABLE2_PARAMS["k_m"]

    model = "flexible-two-mass"

    def __post_init__(self) -> None:
        _check_positive(self, nonneg=("b_b", "b_t"))

    def with_tip_mass(self, m_t: float) -> FlexibleParams:
        """The same plant with another tip mass [kg] (the seed's loads)."""
        return replace(self, m_t=float(m_t))

    def as_dict(self) -> dict[str, float]:
        """Parameters keyed as in a plant file (``m_b``, ``m_t``, ...)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class MassDamperParams:
    """Mass–damper model, eq. (1) of the seed; defaults are its Table 1.

    Parameters
    ----------
    m : float
        Total moving mass [kg].
    b : float
        Viscous damping [N·s/m].
    k_m : float
        Amplifier/motor gain [N/V].
    """

    m: float = TABLE1_PARAMS["m"]
    b: float = TABLE1_PARAMS["b"]
    k_m: float = TABLE1_PARAMS["k_m"]

    model = "mass-damper"

    def __post_init__(self) -> None:
        _check_positive(self, nonneg=("b",))

    def as_dict(self) -> dict[str, float]:
        """Parameters keyed as in a plant file (``m``, ``b``, ``k_m``)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


PlantParams = FlexibleParams | MassDamperParams


def params_from_plant(plant: PlantFile) -> PlantParams:
    """The parameter set of a validated plant file.

    Parameters
    ----------
    plant : PlantFile
        ``kind: plant`` document; ``model`` selects the parameter class.

    Returns
    -------
    FlexibleParams or MassDamperParams
    """
    if plant.model == "flexible-two-mass":
        return FlexibleParams(**plant.params)
    if plant.model == "mass-damper":
        return MassDamperParams(**plant.params)
    raise ValidationError(f"plant model {plant.model!r} is not supported", field="model")
