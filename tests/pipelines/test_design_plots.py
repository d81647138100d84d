"""pipelines.design_plots: what the seed's Figure 5 shows is what is drawn.

Reference: Table 1's mass–damper with eq. (2) at 1 kHz; poles and zeros from
python-control (``control.feedback``, ``control.poles``, ``control.zeros``).
"""

from __future__ import annotations

import control
import numpy as np

from common.controllers import pd_z
from common.design import DesignRequest, design_controller, root_locus
from common.lab_defaults import SEED_PD_GAIN_V_PER_M, SEED_PD_ZERO, SEED_SAMPLE_RATE_HZ
from common.models import MassDamperParams, plant_discrete
from common.schemas import PlantFile
from pipelines.design_plots import _root_locus_figure, plot_controller_locus, write_design_plots

T = 1e-3
SEED = pd_z(SEED_PD_GAIN_V_PER_M, SEED_PD_ZERO, SEED_SAMPLE_RATE_HZ)  # eq. (2)


def _markers(ax, marker: str) -> np.ndarray:
    pts = [
        complex(x, y)
        for line in ax.get_lines()
        if line.get_marker() == marker
        for x, y in zip(line.get_xdata(), line.get_ydata(), strict=True)
    ]
    return np.array(pts)


def _near(a: np.ndarray, b: np.ndarray) -> float:
    return float(max(np.min(np.abs(b - x)) for x in a))


def test_figure_5_markers_are_the_poles_and_zeros():
    from matplotlib import pyplot as plt

    plant_d = plant_discrete(MassDamperParams(), 1000.0)
    g = control.ss(plant_d.A, plant_d.B, plant_d.C, plant_d.D, T)
    loop = control.tf([1.0, -0.95], [1.0, 0.0], T) * control.tf(g)
    closed = np.asarray(
        control.poles(control.feedback(control.ss(control.tf(list(SEED.num), [1, 0], T)) * g, 1))
    )
    locus = root_locus(plant_d, SEED)
    fig = _root_locus_figure(locus, locus.poles_at(2750.0), 2750.0)
    try:
        full, zoom = fig.axes
        assert _near(_markers(full, "+"), closed) < 1e-9 and _markers(full, "+").size == 3
        assert _near(_markers(full, "x"), np.asarray(control.poles(loop))) < 1e-9
        assert _near(_markers(full, "o"), np.asarray(control.zeros(loop))) < 1e-9
        # the zoom panel shows the slow pair near z = 1
        x0, x1 = zoom.get_xlim()
        pair = closed[np.abs(closed.imag) > 0]
        assert x0 < pair[0].real < x1 and x1 - x0 < 0.1
    finally:
        plt.close(fig)


def test_plot_files(tmp_path):
    path, _locus, chosen = plot_controller_locus(MassDamperParams(), SEED, tmp_path / "rl.png")
    assert path.read_bytes()[:4] == b"\x89PNG" and chosen.size == 3
    plant = PlantFile(name="t2", params={"m_b": 12.8, "m_t": 1.5, "b_b": 45, "k_t": 333,
                                         "b_t": 3.2, "k_m": 13})  # fmt: skip
    rep = design_controller(DesignRequest(freq_hz=1.5, zeta=0.6, form="pid"), plant)
    paths = write_design_plots(rep, tmp_path / "d")
    assert sorted(paths) == ["bode", "responses", "root_locus"]
    for p in paths.values():
        assert (tmp_path / "d" / p.split("/")[-1]).stat().st_size > 20_000
