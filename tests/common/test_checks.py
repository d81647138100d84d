"""``common.checks``: one refusal for a scalar input, naming the field, value and bound."""

from __future__ import annotations

import math

import pytest

from common.checks import finite, positive
from common.controllers import DiscreteTF, pd
from common.errors import ValidationError
from common.profiles import Ramp


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf, -math.inf])
def test_positive_refuses_zero_negative_and_non_finite(value):
    with pytest.raises(ValidationError) as err:
        positive("sample_rate_hz", value)
    assert err.value.field == "sample_rate_hz"
    assert err.value.message == f"sample_rate_hz {value} must be finite and > 0"


def test_positive_and_finite_return_a_float():
    assert positive("x", 3) == 3.0 and isinstance(positive("x", 3), float)
    assert finite("x", -2) == -2.0
    with pytest.raises(ValidationError, match="x nan must be finite"):
        finite("x", math.nan)


def test_the_packages_refuse_a_bad_rate_alike():
    # a controller, a PD design and a profile give the same refusal for the same input
    messages = set()
    for make in (
        lambda: DiscreteTF((1.0,), (1.0,), 0.0),
        lambda: pd(2750.0, 0.95, sample_rate_hz=0.0),
        lambda: Ramp(0.0, 1.0, 0.1).times(0.0),
    ):
        with pytest.raises(ValidationError) as err:
            make()
        messages.add((err.value.field, err.value.message))
    assert messages == {("sample_rate_hz", "sample_rate_hz 0.0 must be finite and > 0")}
