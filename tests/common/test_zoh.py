"""common.models.linear's zero-order hold against scipy.signal.cont2discrete.

``discretize`` no longer imports ``scipy.signal`` (the loop process checks the
start-up deployment's stability with it and would pay ~1 s of CPU for that import
alone); its A and B must be scipy's ``"zoh"`` bit for bit, as they were when it
called ``cont2discrete``: every model built from them (stability checks, the
plant stepper, the closed-loop simulation) is unchanged. Reference: scipy itself,
on the seed's plants (Table 1 and Table 2) and a random stable model, at the
seed's 1 kHz and at other rates.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import cont2discrete

from common.models.linear import StateSpaceModel, continuous_ss, discretize
from common.models.params import FlexibleParams, MassDamperParams


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def _models() -> list[StateSpaceModel]:
    rng = np.random.default_rng(18)
    a = rng.normal(size=(5, 5)) - 6.0 * np.eye(5)
    b = rng.normal(size=(5, 2))
    random = StateSpaceModel(a, b, rng.normal(size=(3, 5)), np.zeros((3, 2)))
    # the defaults are the seed's Table 1 and Table 2
    return [continuous_ss(MassDamperParams()), continuous_ss(FlexibleParams()), random]


@pytest.mark.parametrize("rate_hz", [1000.0, 2500.0, 123.0])
@pytest.mark.parametrize("k", [0, 1, 2])
def test_discretize_is_cont2discrete_zoh_bit_for_bit(k, rate_hz):
    model = _models()[k]
    got = discretize(model, 1.0 / rate_hz)
    ad, bd, cd, dd, _ = cont2discrete((model.A, model.B, model.C, model.D), 1.0 / rate_hz, "zoh")
    for name, mine, ref in (("A", got.A, ad), ("B", got.B, bd), ("C", got.C, cd), ("D", got.D, dd)):
        assert mine.shape == ref.shape, name
        np.testing.assert_array_equal(_bits(mine), _bits(ref), err_msg=name)
