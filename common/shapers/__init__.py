"""Input shapers: methods, residual vibration, multi-mode design, discretisation, stepper.

The public API, re-exported from the modules that own each job:

* :mod:`~common.shapers.impulses` — :class:`ImpulseSequence`, :func:`convolve`
* :mod:`~common.shapers.methods` — one function per method, :data:`METHODS` (registry + limits)
* :mod:`~common.shapers.si` — :func:`si`, specified insensitivity over a band
* :mod:`~common.shapers.sensitivity` — V(ω, ζ), insensitivity width
* :mod:`~common.shapers.design` — a :class:`~common.schemas.ShaperFile` to impulses,
  :func:`validate_shaper`
* :mod:`~common.shapers.discrete` — :class:`Taps`, :func:`discretize`, :class:`ShaperStepper`
"""

from common.shapers.design import (
    MAX_DURATION_S,
    design_mode,
    design_shaper,
    mode_band_hz,
    mode_freq_hz,
    shaper_summary,
    validate_shaper,
)
from common.shapers.discrete import (
    DISCRETIZATIONS,
    ShaperStepper,
    Taps,
    discretize,
    discretize_shaper,
    mode_damped_period_s,
)
from common.shapers.impulses import ImpulseSequence, convolve
from common.shapers.methods import (
    CUSTOM_SUM_TOL,
    DEFAULT_V_TOL,
    METHODS,
    MethodInfo,
    check_mode_inputs,
    custom,
    ei,
    mzv,
    three_hump_ei,
    two_hump_ei,
    um_zv,
    um_zvd,
    zv,
    zvd,
    zvdd,
)
from common.shapers.sensitivity import (
    insensitive_band,
    insensitivity,
    residual_vibration,
    sensitivity_curve,
)
from common.shapers.si import SI_DEFAULT_HALF_WIDTH, si

__all__ = [
    "CUSTOM_SUM_TOL",
    "DEFAULT_V_TOL",
    "DISCRETIZATIONS",
    "MAX_DURATION_S",
    "METHODS",
    "SI_DEFAULT_HALF_WIDTH",
    "ImpulseSequence",
    "MethodInfo",
    "ShaperStepper",
    "Taps",
    "check_mode_inputs",
    "convolve",
    "custom",
    "design_mode",
    "design_shaper",
    "discretize",
    "discretize_shaper",
    "ei",
    "insensitive_band",
    "insensitivity",
    "mode_band_hz",
    "mode_damped_period_s",
    "mode_freq_hz",
    "mzv",
    "residual_vibration",
    "sensitivity_curve",
    "shaper_summary",
    "si",
    "three_hump_ei",
    "two_hump_ei",
    "um_zv",
    "um_zvd",
    "validate_shaper",
    "zv",
    "zvd",
    "zvdd",
]
