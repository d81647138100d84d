"""The request of a controller design (CLI options and the ``POST /controllers/design`` body).

Its own module, free of scipy, so that the host can declare the route's body
without importing the design code (that is imported on the first request).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.schemas import Name

__all__ = ["DesignRequest", "PoleSpec", "PositiveFloat"]

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
PoleSpec = str | float | tuple[float, float]


class DesignRequest(BaseModel):
    """What to design (CLI options and the ``POST /controllers/design`` body).

    Exactly one of ``poles`` and (``freq_hz`` with ``zeta``). ``poles`` lists
    complex poles (a pair by one member) as strings (``"0.9945+0.0172j"``),
    numbers, or ``[re, im]``, in the ``plane`` given: ``z`` (default) or ``s``
    [1/s].
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    form: Literal["pd", "lead", "pid"] = "pd"
    poles: list[PoleSpec] | None = Field(None, min_length=1, max_length=4)
    plane: Literal["z", "s"] = "z"
    freq_hz: PositiveFloat | None = None
    zeta: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] | None = None
    sample_rate_hz: PositiveFloat = 1000.0
    lead_pole_hz: PositiveFloat | None = None
    real_pole_hz: PositiveFloat | None = None
    move_m: Annotated[float, Field(allow_inf_nan=False)] = 1.0
    velocity_m_s: PositiveFloat = 1.0
    profile: Literal["ramp", "trapezoid", "scurve"] = "ramp"
    output_limit_v: PositiveFloat = 10.0
    name: Name | None = None

    @model_validator(mode="after")
    def _one_spec(self) -> DesignRequest:
        by_wn = self.freq_hz is not None or self.zeta is not None
        if (self.poles is None) == (not by_wn):
            raise ValueError("give exactly one of 'poles' and ('freq_hz' with 'zeta')")
        if by_wn and (self.freq_hz is None or self.zeta is None):
            raise ValueError("'freq_hz' and 'zeta' go together")
        return self
