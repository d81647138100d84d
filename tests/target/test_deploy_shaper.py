"""The deploy path's shaper: checked at the loop's rate, designed once, run as checked.

In process (``target.deployment.build_active``, no Zenoh: the over-the-wire cases
are in tests/target/test_command_plane.py and tests/host/test_doc_client.py).
Reference: the Nyquist frequency of a 1 kHz loop is 500 Hz; a shaper's taps must
equal those of ``ShaperStepper.from_file`` (what the target ran before) bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ValidationError
from common.schemas import DeployCommand, ShaperFile
from target.deployment import build_active, default_active
from tests.target.conftest import load_example

RATE_HZ = 1000.0


def _zv(freq_hz: float, discretization: str = "exact") -> ShaperFile:
    return ShaperFile(
        name=f"zv{freq_hz:g}",
        modes=[{"method": "zv", "freq_hz": freq_hz}],
        discretization=discretization,
    )


@pytest.mark.parametrize("discretization", ["exact", "floor"])
@pytest.mark.parametrize("freq_hz", [500.0, 600.0])
def test_a_mode_at_or_above_nyquist_is_refused_naming_the_field(freq_hz, discretization):
    current = default_active(RATE_HZ)
    with pytest.raises(ValidationError) as err:
        build_active(current, DeployCommand(shaper=_zv(freq_hz, discretization)), RATE_HZ)
    assert err.value.field == "shaper.modes.0.freq_hz"
    assert "Nyquist frequency 500 Hz" in err.value.message
    assert f"{freq_hz:g} Hz" in err.value.message


def test_a_mode_below_nyquist_is_accepted():
    active = build_active(default_active(RATE_HZ), DeployCommand(shaper=_zv(400.0)), RATE_HZ)
    assert active.shaper is not None and active.shaper_file.name == "zv400"


@pytest.mark.parametrize("discretization", ["exact", "floor"])
def test_the_stepper_runs_the_checked_sequence_designed_once(monkeypatch, discretization):
    from common.shapers import ShaperStepper
    from common.shapers import design as design_mod
    from common.shapers import discrete as discrete_mod

    shaper = load_example("pickplace.yaml").model_copy(update={"discretization": discretization})
    want = ShaperStepper.from_file(shaper, RATE_HZ).taps
    calls = []
    real = design_mod.design_shaper

    def counting(doc):
        calls.append(doc.name)
        return real(doc)

    monkeypatch.setattr(design_mod, "design_shaper", counting)
    monkeypatch.setattr(discrete_mod, "design_shaper", counting)
    active = build_active(default_active(RATE_HZ), DeployCommand(shaper=shaper), RATE_HZ)
    # the convolved sequence is designed once ("floor" also rounds each mode's own
    # sequence, as the seed's appendix does: design_mode per mode, not design_shaper)
    assert calls == ["pickplace"]
    got = active.shaper.taps
    np.testing.assert_array_equal(got.delays, want.delays)
    np.testing.assert_array_equal(got.amplitudes, want.amplitudes)
    assert active.shaper_duration_s == (active.shaper.length - 1) / RATE_HZ
