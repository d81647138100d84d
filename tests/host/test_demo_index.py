"""The demo's ``index.html`` shows its figures inline (issue 15, section 2).

``host.demo.write_demo_report`` on recorded runs: real MCAP files written by the
target's recorder from the linear model (tests/pipelines/test_report.py's runs),
and a tune result holding what the index reads (the tune procedure itself is
exercised end to end by tests/host/test_demo.py).
"""

from __future__ import annotations

import re
from types import SimpleNamespace

import pytest

from host.demo import write_demo_report
from tests.pipelines.test_report import EXAMPLES, PICKPLACE, _record, _simulated_run

pytestmark = pytest.mark.slow  # four reports, each with its tip-mass sweep (~40 s)


def test_index_shows_the_tip_deflection_and_figure_15_inline(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    shaper_yaml = (EXAMPLES / "pickplace.yaml").read_text()
    loads = []
    for i, mass in enumerate((1.481, 2.599)):
        shaped = f"stage1-20261213T00000{2 * i}-shaped"
        unshaped = f"stage1-20261213T00000{2 * i + 1}-unshaped"
        _record(runs, shaped, _simulated_run(PICKPLACE, 2 * i, mass), shaper_yaml, mass)
        _record(runs, unshaped, _simulated_run(None, 2 * i + 1, mass), "", mass)
        loads.append(
            SimpleNamespace(
                tip_mass_kg=mass,
                shaped_run_id=shaped,
                unshaped_run_id=unshaped,
                unshaped_vibration_m=0.1,
                shaped_vibration_m=0.004,
                reduction_pct=96.0,
            )
        )
    result = SimpleNamespace(
        loads=loads,
        modes=[{"tip_mass_kg": 1.481, "damped_freq_hz": 2.5, "zeta": 0.0178}],
        modes_source="measured by free response",
        shaper={"name": "pickplace"},
        shaper_explanation="ZV x ZVD",
        preliminary=None,
        sysid=None,
    )
    write_demo_report(result, {"clock": "virtual clock"}, tmp_path, lambda _line: None)
    page = (tmp_path / "index.html").read_text()
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,', page)
    assert images == [
        "tip deflection at 1.481 kg",
        "tip deflection at 2.599 kg",
        "vibration versus tip mass",
    ]
    assert "the seed's Figure 15" in page
    assert 'href="loads/report.html"' in page  # the links stay
