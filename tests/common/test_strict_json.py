"""Values for strict JSON (common.strict_json): NaN/inf to None, through every container."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from common.strict_json import strict_json


def test_non_finite_floats_become_none_at_any_depth():
    obj = {"a": math.nan, "b": [1.5, math.inf, (-math.inf, 2)], 3: {"c": np.float64("nan")}}
    out = strict_json(obj)
    assert out == {"a": None, "b": [1.5, None, [None, 2]], "3": {"c": None}}
    json.dumps(out, allow_nan=False)  # strict JSON accepts it


def test_numpy_values_become_python_and_the_rest_stays():
    out = strict_json(
        {"i": np.int64(7), "f": np.float32(0.5), "b": np.bool_(True), "x": np.array([1.0, np.nan])}
    )
    assert out == {"i": 7, "f": 0.5, "b": True, "x": [1.0, None]}
    assert type(out["i"]) is int and type(out["b"]) is bool
    assert strict_json([None, True, 0, "s", -0.0]) == [None, True, 0, "s", -0.0]
    assert strict_json({"p": Path("/a/b")}) == {"p": "/a/b"}  # any other object: its str
