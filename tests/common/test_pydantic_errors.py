"""A pydantic error as one lsctl ValidationError (common.pydantic_errors), on real models."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic import ValidationError as PydanticValidationError

from common.errors import ValidationError
from common.pydantic_errors import describe_errors, validation_error


class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")
    zeta: float = Field(ge=0.0, lt=1.0)


class _Doc(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    modes: list[_Inner] = []
    lo_m: float = 0.0
    hi_m: float = 1.0

    @model_validator(mode="after")
    def _ordered(self):
        if self.lo_m >= self.hi_m:
            raise ValueError("lo_m must be less than hi_m")
        return self


def _err(data: dict) -> PydanticValidationError:
    with pytest.raises(PydanticValidationError) as info:
        _Doc.model_validate(data)
    return info.value


def test_every_field_is_named_with_its_reason_and_the_first_is_the_field():
    err = validation_error(_err({"modes": [{"zeta": 1.5}], "colour": 1}), "plant")
    assert isinstance(err, ValidationError)
    assert err.message == (
        "plant: name: field required; modes.0.zeta: Input should be less than 1; "
        "colour: unknown key"
    )
    assert err.field == "name"


def test_a_model_level_check_stands_alone_without_a_field():
    err = validation_error(_err({"name": "x", "lo_m": 2.0}), "limits")
    assert err.message == "limits: lo_m must be less than hi_m"  # "Value error, " dropped
    assert err.field is None
    # ... or takes a path of the caller's choosing
    assert validation_error(_err({"name": "x", "lo_m": 2.0}), no_loc="request").field == "request"


def test_prefix_names_the_section_and_a_model_check_names_its_field():
    msg, first = describe_errors(_err({"name": "x", "lo_m": 2.0}).errors(), prefix="opts.")
    assert (msg, first) == ("opts.lo_m must be less than hi_m", "opts.lo_m")


def test_request_locations_and_the_value_given():
    # FastAPI's RequestValidationError.errors() locations start with "body" / "query"
    errors = [
        {"type": "greater_than", "loc": ("body", "velocity_m_s"), "msg": "bad", "input": -1},
        {"type": "missing", "loc": ("body", "position_m"), "msg": "Field required"},
        {"type": "model_type", "loc": ("body",), "msg": "not an object", "input": [1]},
    ]
    msg, first = describe_errors(errors, drop_loc=("body", "query"), no_loc="body", with_input=True)
    assert msg == "velocity_m_s: bad, got -1; position_m: field required; body: not an object"
    assert first == "velocity_m_s"
    long = [{"type": "x", "loc": ("q",), "msg": "bad", "input": "v" * 500}]
    assert len(describe_errors(long, with_input=True)[0]) == len("q: bad") + 120
