"""``lsctl tune`` on a stage that is not the seed's: a tip twice as stiff.

The seed's procedure must "work just as well on any other stage". On this one the
tip modes (≈3.7 Hz unloaded, ≈2.8 Hz loaded) lie far above the rigid-body mode of
the seed's PD (≈1.55 Hz), which the seed's ZV ⊗ ZVD left at 17 % and only 74-81 %
of the vibration removed; the step test's mass–damper finds that mode and the shaper
gets a ZV for it. Real processes: a simulated target on its virtual clock with this
plant file, a uvicorn host, the tune procedure over HTTP. The bar is the seed's
(at least 94 % removed for every load), measured here two ways from ground truth:
the run metric (the seed's ``max(yt(kc:end) - 1)``, one-sided) and the largest
|tip - final| after the reference arrived (two-sided, so a tip that creeps in from
below is not counted as 0).
"""

from __future__ import annotations

import numpy as np
import pytest

from host.http_client import HostClient
from host.stack import LocalStack, StackConfig
from host.tune import TuneConfig, tune
from pipelines.io import load_run

pytestmark = pytest.mark.slow

STIFF_PLANT = """\
kind: plant
name: stiff-tip
model: flexible-two-mass
params: {m_b: 12.8, m_t: 1.5, b_b: 45, k_t: 800, b_t: 3.2, k_m: 13}
sim:
  true_params: {b_b: 70.0, b_t: 1.2, k_t: 800.0}
"""


def _two_sided_m(path) -> float:
    df, _, _ = load_run(path)
    ref, tip = df["ref_m"].to_numpy(), df["tip_m"].to_numpy()
    arrived = np.flatnonzero(np.abs(np.diff(ref)) > 1e-12)[-1] + 1
    return float(np.max(np.abs(tip[arrived:] - ref[-1])))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stiff")
    (tmp / "stiff.yaml").write_text(STIFF_PLANT)
    (tmp / "target.yaml").write_text(f"plant: {tmp / 'stiff.yaml'}\n")
    cfg = StackConfig(
        data_dir=tmp / "stack",
        virtual_clock=True,
        token="stiff-token-1",
        target_args=["--config", str(tmp / "target.yaml")],
    )
    with LocalStack(cfg) as stack, HostClient(stack.base_url, "stiff-token-1") as client:
        # the seed's choice (no identified model): ZV ⊗ ZVD and a ZV at the rigid-body mode
        cfg_t = TuneConfig(out_dir=tmp / "out", sysid=False, method="seed")
        result = tune(client, cfg_t, lambda _line: None)
    return result, tmp / "out" / "runs"


def test_the_shaper_covers_the_rigid_body_mode(tuned):
    result, _ = tuned
    (rigid,) = result.preliminary["closed_loop_modes"]
    assert 1.3 < rigid["damped_freq_hz"] < 1.8
    methods = [m["method"] for m in result.shaper["modes"]]
    assert methods == ["zv", "zvd", "zv"]
    assert result.shaper["modes"][2]["damped_freq_hz"] == pytest.approx(rigid["damped_freq_hz"])
    # the tip modes measured are this stage's, not the seed's
    assert result.modes[0]["damped_freq_hz"] > 3.4 and result.modes[-1]["damped_freq_hz"] > 2.6


def test_every_load_loses_at_least_94_percent(tuned):
    result, runs = tuned
    for load in result.loads:
        assert load.reduction_pct >= 94.0, load
        unshaped = _two_sided_m(runs / f"{load.unshaped_run_id}.mcap")
        shaped = _two_sided_m(runs / f"{load.shaped_run_id}.mcap")
        assert unshaped > 0.05, load
        assert shaped <= 0.06 * unshaped, (load, shaped, unshaped)
