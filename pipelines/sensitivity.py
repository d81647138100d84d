"""Sensitivity of residual vibration to tip mass (the seed's Figure 15) and to mode frequency.

Tip mass: the appendix's "Vibration Sensitivity Routine" on the linear model —
the unshaped move on the nominal plant gives the baseline vibration V_0; the
shaped move is simulated for tip masses from 0.1× to 2.5× nominal, and the
vibration of each (largest tip deflection past the final position after the
shaped reference has arrived, :func:`pipelines.metrics.move_metrics`) is
reported as a percentage of V_0. Simulation: ``common.models.simulate_closed_loop``
(plant ZOH-discretised at the loop rate, controller in the loop); the reference is
shaped by the shaper's discrete taps (``common.shapers.discretize_shaper``), as
the target runs it.

Frequency: the shaper's V(ω, ζ) over frequency (``common.shapers.sensitivity_curve``)
for the damping of each of its modes.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.lab_defaults import seed_pd_tf
from common.models import FlexibleParams, simulate_closed_loop
from common.schemas import ShaperFile
from common.shapers import design_shaper, discretize_shaper, sensitivity_curve
from pipelines.metrics import move_metrics

__all__ = [
    "SEED_PD",
    "frequency_sensitivity",
    "shape_reference",
    "simulated_vibration_m",
    "tip_mass_sensitivity",
]

#: The seed's controller, eq. (2): C(z) = 2750 (z - 0.95) / z at 1 kHz.
SEED_PD = seed_pd_tf()


def shape_reference(ref_raw_m: np.ndarray, shaper: ShaperFile | None, sample_rate_hz: float):
    """The shaped reference [m] the target would produce from a profile [m].

    Taps from ``common.shapers.discretize_shaper`` (the file's discretization),
    applied to the change from the first sample (the delay line starts full of
    the initial position). ``shaper`` None: the profile itself.
    """
    ref = np.asarray(ref_raw_m, dtype=float)
    if shaper is None:
        return ref.copy()
    fir = discretize_shaper(shaper, sample_rate_hz).to_fir()
    return ref[0] + lfilter(fir, [1.0], ref - ref[0])


def simulated_vibration_m(
    params: FlexibleParams,
    controller: DiscreteTF,
    ref_raw_m: np.ndarray,
    shaper: ShaperFile | None = None,
) -> float:
    """Residual vibration [m] of one simulated move on the linear closed loop.

    Parameters
    ----------
    params : FlexibleParams
        Plant (eq. 3).
    controller : DiscreteTF
        Controller at the loop rate (its ``sample_rate_hz`` is the simulation's).
    ref_raw_m : array_like
        Profile [m], one sample per tick, long enough for the vibration to show.
    shaper : ShaperFile, optional
        Shaper applied to the profile.
    """
    fs = controller.sample_rate_hz
    ref = shape_reference(ref_raw_m, shaper, fs)
    sim = simulate_closed_loop(params, controller, ref - ref[0])
    df = pd.DataFrame(
        {
            "t_s": sim.t_s,
            "ref_raw_m": np.asarray(ref_raw_m, dtype=float),
            "ref_m": ref,
            "base_m": sim.base_m + ref[0],
            "tip_m": sim.tip_m + ref[0],
        }
    )
    return float(move_metrics(df)["residual_vibration_m"])


def tip_mass_sensitivity(
    params: FlexibleParams,
    controller: DiscreteTF,
    ref_raw_m: np.ndarray,
    shaper: ShaperFile | None,
    *,
    tip_masses_kg: np.ndarray | None = None,
    n_points: int = 50,
) -> dict:
    """Shaped vibration versus tip mass, as % of the unshaped nominal (seed Figure 15).

    Parameters
    ----------
    params : FlexibleParams
        Nominal plant; its ``m_t`` [kg] is the nominal tip mass.
    controller : DiscreteTF
    ref_raw_m : array_like
        Profile [m] at the controller's rate (e.g. 0 → 1 m in 1 s, then hold).
    shaper : ShaperFile or None
    tip_masses_kg : array_like, optional
        Masses to simulate [kg]; default ``n_points`` from 0.1× to 2.5× nominal
        (the appendix's ``linspace(0.1*mt0, 2.5*mt0, n)``).

    Returns
    -------
    dict
        ``{"nominal_tip_mass_kg", "baseline_vibration_m", "tip_mass_kg": [...],
        "vibration_m": [...], "vibration_pct": [...]}``.
    """
    if not isinstance(params, FlexibleParams):
        raise ValidationError(
            "tip-mass sensitivity needs the flexible two-mass model", field="plant"
        )
    m0 = params.m_t
    masses = (
        np.linspace(0.1 * m0, 2.5 * m0, n_points)
        if tip_masses_kg is None
        else np.asarray(tip_masses_kg, dtype=float)
    )
    v0 = simulated_vibration_m(params, controller, ref_raw_m, None)
    if not v0 > 0:
        raise ValidationError("the unshaped move leaves no vibration to compare with", field="ref")
    vib = [
        simulated_vibration_m(params.with_tip_mass(float(m)), controller, ref_raw_m, shaper)
        for m in masses
    ]
    return {
        "nominal_tip_mass_kg": m0,
        "baseline_vibration_m": v0,
        "tip_mass_kg": masses.tolist(),
        "vibration_m": vib,
        "vibration_pct": [100.0 * v / v0 for v in vib],
    }


def frequency_sensitivity(shaper: ShaperFile, n_points: int = 301) -> dict:
    """V(f, ζ) of a shaper from 0 to 2.5× its highest mode frequency.

    Returns
    -------
    dict
        ``{"freq_hz": [...], "curves": [{"zeta", "v_pct": [...]}], "modes": [{"freq_hz",
        "zeta"}], "duration_s"}`` (V in % of the unshaped vibration).
    """
    seq = design_shaper(shaper)
    f_modes = [m.natural_freq_hz for m in shaper.modes]
    freq = np.linspace(0.0, 2.5 * max(f_modes), n_points)
    zetas = sorted({m.zeta for m in shaper.modes})
    return {
        "freq_hz": freq.tolist(),
        "curves": [
            {"zeta": z, "v_pct": (100.0 * sensitivity_curve(seq, freq, z)).tolist()} for z in zetas
        ],
        "modes": [
            {"freq_hz": f, "zeta": m.zeta} for f, m in zip(f_modes, shaper.modes, strict=True)
        ],
        "duration_s": seq.duration_s,
    }
