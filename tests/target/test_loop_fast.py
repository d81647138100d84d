"""The virtual clock's compiled batch: its references are the profile's, value for value.

Reference: the profile's own ``position_at``, called once per tick as the Python tick
does (``target.loop.Loop``); the batch's values must be the same doubles, bit for bit,
since the samples of both layouts are compared byte for byte.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.profiles import Hold, Ramp, SCurve, Trapezoid
from target.loop_fast import _references

PERIOD_S = 1e-3

PROFILES = {
    "ramp": Ramp(0.25, 1.0, 1.0 / 56.0),  # the seed move of bench_virtual
    "ramp_down": Ramp(1.0, -0.3, 0.9),
    "trapezoid": Trapezoid(0.0, 0.37, 0.8, 6.0),
    "triangle": Trapezoid(0.1, 0.105, 1.0, 10.0),
    "scurve": SCurve(-0.2, 0.6, 0.7, 8.0, 150.0),
    "hold": Hold(0.3, 0.5),
    "zero_length": Ramp(0.4, 0.4),
}


@pytest.mark.parametrize("name", PROFILES)
def test_a_batch_of_references_is_position_at_of_each_tick(name):
    prof = PROFILES[name]
    n_ticks = int(prof.duration_s / PERIOD_S) + 1200  # past the end too
    for k0 in (-3, 0, 1, 977, n_ticks - 1024):
        got = np.full(1024, np.nan)
        _references(prof.position_at, k0, 1000, PERIOD_S, got)
        want = [prof.position_at((k0 + i) * PERIOD_S) for i in range(1000)]
        assert got[:1000].tobytes() == np.array(want).tobytes(), (name, k0)
        assert np.isnan(got[1000:]).all()  # only n written


def test_other_references_are_called_tick_by_tick():
    calls = []

    def hold(t_s):
        calls.append(t_s)
        return 0.5

    out = np.zeros(4)
    _references(hold, 10, 3, PERIOD_S, out)
    assert calls == [10 * PERIOD_S, 11 * PERIOD_S, 12 * PERIOD_S]
    assert out.tolist() == [0.5, 0.5, 0.5, 0.0]
