"""Gain, phase and stability margins of the discrete loop L(z) = C(z) G(z).

The crossings are found on a dense logarithmic grid of ω in (0, π/T] and refined
with Brent's method; the Nyquist frequency itself is checked too (L is real
there). When there are several crossings the reported margins are chosen as
python-control's ``stability_margins`` does: the gain margin closest to 1 (in
log) and the phase margin smallest in magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from common.controllers import DiscreteTF
from common.design.loop import loop_response
from common.models import StateSpaceModel

__all__ = ["Margins", "margins"]

_GRID_POINTS = 20000


@dataclass(frozen=True)
class Margins:
    """Stability margins of a loop.

    Attributes
    ----------
    gain_margin : float
        1/|L| at the phase crossover (``inf`` when the phase never crosses −180°).
    phase_margin_deg : float
        180° + ∠L at the gain crossover [deg] (``inf`` when |L| never crosses 1).
    phase_crossover_rad_s, gain_crossover_rad_s : float
        Where they are measured [rad/s] (``nan`` when absent).
    stability_margin : float
        min |1 + L| over frequency (1 / peak sensitivity).
    stability_margin_rad_s : float
        Where that minimum is [rad/s].
    """

    gain_margin: float
    phase_margin_deg: float
    phase_crossover_rad_s: float
    gain_crossover_rad_s: float
    stability_margin: float
    stability_margin_rad_s: float

    @property
    def gain_margin_db(self) -> float:
        """20 log10 of the gain margin [dB]."""
        return 20.0 * math.log10(self.gain_margin) if self.gain_margin > 0 else -math.inf

    def as_dict(self) -> dict[str, float | None]:
        """JSON form, frequencies in rad/s and Hz; ``None`` for an absent crossing."""

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "gain_margin": num(self.gain_margin),
            "gain_margin_db": num(self.gain_margin_db),
            "phase_crossover_rad_s": num(self.phase_crossover_rad_s),
            "phase_crossover_hz": num(self.phase_crossover_rad_s / (2 * math.pi)),
            "phase_margin_deg": num(self.phase_margin_deg),
            "gain_crossover_rad_s": num(self.gain_crossover_rad_s),
            "gain_crossover_hz": num(self.gain_crossover_rad_s / (2 * math.pi)),
            "stability_margin": num(self.stability_margin),
            "stability_margin_rad_s": num(self.stability_margin_rad_s),
        }


def _roots_of(fun, w: np.ndarray, vals: np.ndarray) -> list[float]:
    out = []
    idx = np.nonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0)[0]
    for i in idx:
        out.append(brentq(fun, w[i], w[i + 1], xtol=1e-12, rtol=1e-13))
    out.extend(float(w[i]) for i in np.nonzero(vals == 0.0)[0])
    return out


def margins(
    plant_d: StateSpaceModel, controller: DiscreteTF, *, low_rad_s: float = 1e-3
) -> Margins:
    """Gain, phase and stability margins of C(z) G(z) on the unit circle.

    Parameters
    ----------
    plant_d : StateSpaceModel
        ZOH-discrete plant (first output: base position) at the controller's rate.
    controller : DiscreteTF
    low_rad_s : float
        Lowest frequency searched [rad/s] (below it L is treated as static).

    Returns
    -------
    Margins
        Agree with ``control.margin`` / ``control.stability_margins`` on the same loop.
    """
    nyquist = math.pi / plant_d.dt_s  # type: ignore[operator]
    w = np.geomspace(low_rad_s, nyquist, _GRID_POINTS)
    w[-1] = nyquist

    def loop(x: float) -> complex:
        return complex(loop_response(plant_d, controller, np.array([x]))[0])

    resp = loop_response(plant_d, controller, w)
    # phase crossover: L on the negative real axis (Im L = 0 with Re L < 0)
    w180 = [x for x in _roots_of(lambda x: loop(x).imag, w, resp.imag) if loop(x).real < 0]
    if resp[-1].real < 0 and nyquist not in w180:
        w180.append(nyquist)  # L(−1) is real: the phase is −180° at Nyquist
    mag = np.abs(resp) - 1.0
    wc = _roots_of(lambda x: abs(loop(x)) - 1.0, w, mag)

    gm, w_gm = math.inf, math.nan
    if w180:
        gms = np.array([1.0 / abs(loop(x)) for x in w180])
        i = int(np.argmin(np.abs(np.log(gms))))
        gm, w_gm = float(gms[i]), float(w180[i])
    pm, w_pm = math.inf, math.nan
    if wc:
        pms = np.array([np.remainder(np.degrees(np.angle(loop(x))), 360.0) - 180.0 for x in wc])
        i = int(np.argmin(np.abs(pms)))
        pm, w_pm = float(pms[i]), float(wc[i])
    dist = np.abs(resp + 1.0)
    k = int(np.argmin(dist))
    lo, hi = w[max(k - 1, 0)], w[min(k + 1, w.size - 1)]
    if hi > lo:
        best = minimize_scalar(
            lambda x: abs(loop(x) + 1.0),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-10 * hi},
        )
        sm, w_sm = float(best.fun), float(best.x)
        if dist[k] < sm:
            sm, w_sm = float(dist[k]), float(w[k])
    else:
        sm, w_sm = float(dist[k]), float(w[k])
    return Margins(gm, pm, w_gm, w_pm, sm, w_sm)
