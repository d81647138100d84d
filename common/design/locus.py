"""z-plane root locus: closed-loop poles of K·C₀(z)·G(z) over a sweep of the gain K.

The poles at each gain are the eigenvalues of the closed loop's state matrix
(:func:`common.models.closed_loop`), not roots of an expanded polynomial, so they
stay accurate near z = 1. Branches are ordered by nearest-neighbour matching
between successive gains (an assignment problem), so each column of
:attr:`RootLocus.poles_z` traces one branch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.controllers import DiscreteTF
from common.design.loop import plant_zeros
from common.errors import ValidationError
from common.models import StateSpaceModel, closed_loop

__all__ = ["RootLocus", "default_gains", "root_locus"]


@dataclass(frozen=True, eq=False)
class RootLocus:
    """Closed-loop poles over a gain sweep.

    Attributes
    ----------
    gains : numpy.ndarray
        The gains K [same unit as the controller's gain], ascending, from 0.
    poles_z : numpy.ndarray of complex, shape (len(gains), n)
        Closed-loop z-plane poles at each gain, one branch per column.
    open_loop_poles_z, open_loop_zeros_z : numpy.ndarray of complex
        Poles ('x') and finite zeros ('o') of C₀ G.
    shape : DiscreteTF
        C₀, the controller at unit gain.
    """

    gains: np.ndarray
    poles_z: np.ndarray
    open_loop_poles_z: np.ndarray
    open_loop_zeros_z: np.ndarray
    shape: DiscreteTF

    def poles_at(self, gain: float) -> np.ndarray:
        """The poles at a gain of the sweep (exactly one of :attr:`gains`)."""
        idx = np.nonzero(np.isclose(self.gains, gain, rtol=1e-12, atol=0.0))[0]
        if idx.size == 0:
            raise ValidationError(f"gain {gain:g} is not in the sweep", field="gain")
        return self.poles_z[int(idx[0])]

    def stable_gain_range(self) -> tuple[float, float]:
        """(lowest, highest) swept gain with every pole inside the unit circle (nan if none)."""
        ok = np.all(np.abs(self.poles_z) < 1.0, axis=1)
        if not ok.any():
            return (math.nan, math.nan)
        g = self.gains[ok]
        return (float(g.min()), float(g.max()))

    def as_dict(self) -> dict:
        """JSON form: gains and per-gain poles as ``[re, im]`` pairs."""

        def pairs(arr: np.ndarray) -> list[list[float]]:
            return [[float(p.real), float(p.imag)] for p in arr]

        return {
            "gains": [float(g) for g in self.gains],
            "poles_z": [pairs(row) for row in self.poles_z],
            "open_loop_poles_z": pairs(self.open_loop_poles_z),
            "open_loop_zeros_z": pairs(self.open_loop_zeros_z),
        }


def default_gains(gain: float, count: int = 400, decades_below: float = 3, decades_above=2):
    """0, then ``count`` log-spaced gains around ``gain`` [same unit], with ``gain`` itself."""
    g = abs(float(gain))
    if not (math.isfinite(g) and g > 0):
        raise ValidationError(f"gain {gain} must be finite and non-zero", field="gain")
    sweep = np.geomspace(g * 10.0**-decades_below, g * 10.0**decades_above, count)
    return np.unique(np.concatenate([[0.0], sweep, [g]])) * math.copysign(1.0, float(gain))


def _order_branches(rows: list[np.ndarray]) -> np.ndarray:
    out = [rows[0]]
    for row in rows[1:]:
        prev = out[-1]
        cost = np.abs(prev[:, None] - row[None, :])
        _, cols = linear_sum_assignment(cost)
        out.append(row[cols])
    return np.array(out)


def root_locus(
    plant_d: StateSpaceModel, controller: DiscreteTF, gains: Sequence[float] | None = None
) -> RootLocus:
    """Root locus of ``controller``'s shape over ``gains`` (the seed's Figure 5).

    Parameters
    ----------
    plant_d : StateSpaceModel
        ZOH-discrete plant at the controller's rate (first output: base position).
    controller : DiscreteTF
        Defines the shape C₀ = C / K, with K the leading numerator coefficient
        (2750 for the seed's 2750 (z − 0.95)/z, whose C₀ is (z − 0.95)/z).
    gains : sequence of float, optional
        Gains K to evaluate; default :func:`default_gains` around the controller's
        own K (which is always included).

    Returns
    -------
    RootLocus
    """
    num = np.trim_zeros(np.array(controller.num, dtype=float), "f")
    k0 = float(num[0])
    if k0 == 0.0:
        raise ValidationError("controller has a zero numerator", field="num")
    shape = DiscreteTF(tuple(num / k0), controller.den, controller.sample_rate_hz)
    k = default_gains(k0) if gains is None else np.sort(np.asarray(gains, dtype=float))
    if k.size == 0 or not np.all(np.isfinite(k)):
        raise ValidationError("gains must be a non-empty list of finite numbers", field="gains")
    rows = []
    for gain in k:
        tf = DiscreteTF(tuple(gain * np.array(shape.num)), shape.den, shape.sample_rate_hz)
        if gain == 0.0:
            poles = np.concatenate([plant_d.poles(), shape.poles()])
        else:
            poles = closed_loop(plant_d, tf).poles()
        rows.append(np.asarray(poles, dtype=complex))
    ol_zeros = np.concatenate([plant_zeros(plant_d), shape.zeros()])
    ol_poles = np.concatenate([plant_d.poles(), shape.poles()])
    return RootLocus(k, _order_branches(rows), ol_poles, ol_zeros, shape)
