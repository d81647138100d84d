"""The lab's defaults: every number lsctl takes from the seed lab report, stated once.

The seed lab report (docs/lab-defaults.md says what it is and explains each
value) identified the stage, designed its controller and measured its modes.
lsctl starts from those numbers wherever nothing better is known: the
target's built-in controller, plant and limits, the simulated stage, the
host's tune procedure, the pipelines' analyses, the benchmarks and the tests.
They live here and nowhere else; ``examples/*.yaml`` carry the same values for
users, and ``tests/common/test_lab_defaults.py`` keeps those files equal to
this module.

Every value is immutable (floats, tuples, :class:`types.MappingProxyType`), and
the functions return fresh objects, so no caller can change the shared copy.
All values SI.

This module imports nothing from lsctl at import time: :mod:`common.schemas`
takes its field defaults (limits, the simulated stage's truth) from here, so
the functions that build schema objects import :mod:`common.schemas` and
:mod:`common.controllers` when they are called.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from common.controllers import DiscreteTF
    from common.schemas import ControllerFile, LimitsFile, PlantFile

__all__ = [
    "ACCEL_MAX_M_S2",
    "ENCODER_MAX_SPEED_M_S",
    "FOLLOWING_ERROR_MAX_M",
    "MODE_LOADS_KG",
    "OUTPUT_LIMIT_V",
    "SEED_CONTROLLER_NAME",
    "SEED_LOADS_KG",
    "SEED_PD_DEN",
    "SEED_PD_GAIN_V_PER_M",
    "SEED_PD_NUM",
    "SEED_PD_ZERO",
    "SEED_SAMPLE_RATE_HZ",
    "SIM_TRUE_PARAMS",
    "TABLE1_PARAMS",
    "TABLE2_PARAMS",
    "TABLE3_MODES",
    "TIP_LOADS_KG",
    "TRAVEL_MAX_M",
    "TRAVEL_MIN_M",
    "UNLOADED_TIP_MASS_KG",
    "VERIFY_LOADS_KG",
    "default_limits_file",
    "seed_controller_doc",
    "seed_controller_file",
    "seed_pd_tf",
    "table2_plant_file",
]

# --------------------------------------------------------------------------- the controller

#: Gain K [V/m] of the seed's PD, eq. (2) of the seed lab report: C(z) = K (z − a)/z.
SEED_PD_GAIN_V_PER_M = 2750.0
#: Zero a of the seed's PD, eq. (2) of the seed lab report.
SEED_PD_ZERO = 0.95
#: Loop rate the seed's controller was designed and run at [Hz] (the report's 1000 Hz).
SEED_SAMPLE_RATE_HZ = 1000.0
#: Numerator of eq. (2) in descending powers of z: (K, −K a) = (2750, −2612.5) [V/m].
SEED_PD_NUM = (SEED_PD_GAIN_V_PER_M, -SEED_PD_GAIN_V_PER_M * SEED_PD_ZERO)
#: Denominator of eq. (2): z.
SEED_PD_DEN = (1.0, 0.0)
#: Registry and file name of the seed's controller.
SEED_CONTROLLER_NAME = "seed-pd"
#: Command saturation [V]: the amplifier's input range, the controller's output limit.
OUTPUT_LIMIT_V = 10.0

_SEED_PD_DESCRIPTION = "The seed's phase-lead PD: C(z) = 2750 (z - 0.95) / z at 1 kHz"


def seed_pd_tf() -> DiscreteTF:
    """The seed's PD, eq. (2): C(z) = 2750 (z − 0.95)/z at 1 kHz.

    Returns
    -------
    DiscreteTF
        ``num`` (2750, −2612.5) [V/m], ``den`` (1, 0), 1000 Hz (frozen).
    """
    from common.controllers import DiscreteTF

    return DiscreteTF(SEED_PD_NUM, SEED_PD_DEN, SEED_SAMPLE_RATE_HZ)


def seed_controller_doc() -> dict[str, Any]:
    """The seed's PD as a controller document (``kind: controller``), a fresh dict.

    Returns
    -------
    dict
        ``kind``, ``name`` ("seed-pd"), ``sample_rate_hz`` [Hz], ``form`` ("tf"),
        ``num`` and ``den`` (lists, descending powers of z) and ``output_limit_v``
        [V]: what ``examples/seed-pd.yaml`` holds. The caller may change it.
    """
    return {
        "kind": "controller",
        "name": SEED_CONTROLLER_NAME,
        "sample_rate_hz": SEED_SAMPLE_RATE_HZ,
        "form": "tf",
        "num": list(SEED_PD_NUM),
        "den": list(SEED_PD_DEN),
        "output_limit_v": OUTPUT_LIMIT_V,
    }


def seed_controller_file() -> ControllerFile:
    """The seed's PD as a :class:`~common.schemas.ControllerFile` (the target's default).

    Returns
    -------
    ControllerFile
        :func:`seed_controller_doc` validated, with a description.
    """
    from common.schemas import ControllerFile

    return ControllerFile.model_validate(
        {**seed_controller_doc(), "description": _SEED_PD_DESCRIPTION}
    )


# --------------------------------------------------------------------------- the plant models

#: Table 1 of the seed lab report, the preliminary mass–damper model of eq. (1):
#: total mass ``m`` [kg], damping ``b`` [N·s/m], amplifier/force gain ``k_m`` [N/V].
TABLE1_PARAMS = MappingProxyType({"m": 13.0, "b": 61.0, "k_m": 31.0})

#: Table 2 of the seed lab report, the flexible two-mass model of eq. (3): base
#: mass ``m_b`` [kg], unloaded tip mass ``m_t`` [kg] (1.5 as fitted; the weighed
#: tip is :data:`UNLOADED_TIP_MASS_KG`), base damping ``b_b`` [N·s/m] ("approximate:
#: depends on base velocity"), spring rate ``k_t`` [N/m], spring damping ``b_t``
#: [N·s/m], amplifier/motor gain ``k_m`` = K_a K_t [N/V].
TABLE2_PARAMS = MappingProxyType(
    {"m_b": 12.8, "m_t": 1.5, "b_b": 45.0, "k_t": 333.0, "b_t": 3.2, "k_m": 13.0}
)

_TABLE2_DESCRIPTION = "Table 2 of the seed, with the default simulated-stage physics"


def table2_plant_file(name: str = "table2", description: str = _TABLE2_DESCRIPTION) -> PlantFile:
    """Table 2 as a plant file, with the default simulated stage in ``sim``.

    The target's built-in plant (``name`` "table2"), the ``sim`` driver's
    stage (``name`` "sim-stage", as ``examples/sim-stage.yaml``) and the host's
    copy of the target's built-in plant are all this one file.

    Parameters
    ----------
    name : str
        The plant's name.
    description : str
        Its description.

    Returns
    -------
    PlantFile
        ``model`` "flexible-two-mass", ``params`` :data:`TABLE2_PARAMS` (a fresh
        dict), ``sim`` the defaults of :class:`~common.schemas.SimParams`.
    """
    from common.schemas import PlantFile, SimParams

    return PlantFile(
        name=name,
        model="flexible-two-mass",
        params=dict(TABLE2_PARAMS),
        sim=SimParams(),
        description=description,
    )


# --------------------------------------------------------------------------- tip masses

#: The weighed unloaded tip mass [kg]: the report's vibration-sensitivity routine
#: (``m0``), inside the [1.48, 1.49] kg its identification pinned m_t to.
UNLOADED_TIP_MASS_KG = 1.481

#: The three loads weighed for the report's tip-load tests [kg] (``mL``).
TIP_LOADS_KG = (0.289, 0.291, 0.538)

_M0 = UNLOADED_TIP_MASS_KG
_ML = TIP_LOADS_KG

#: The report's five tested tip masses [kg] (``mtL``), by the loads added:
#: 1.481, 1.770, 2.019, 2.308 and 2.599 ("fully loaded", all three loads).
SEED_LOADS_KG = MappingProxyType(
    {
        "unloaded": _M0,
        "+0.289": _M0 + _ML[0],
        "+0.538": _M0 + _ML[2],
        "+0.289+0.538": _M0 + _ML[0] + _ML[2],
        "fully loaded": _M0 + _ML[0] + _ML[1] + _ML[2],
    }
)

#: Tip masses [kg] at which the tune procedure verifies the shaper (and the demo
#: reports): unloaded, +0.538 kg and fully loaded (1.481, 2.019, 2.599).
VERIFY_LOADS_KG = (
    SEED_LOADS_KG["unloaded"],
    SEED_LOADS_KG["+0.538"],
    SEED_LOADS_KG["fully loaded"],
)

#: Tip masses [kg] of the free responses that measure the modes: Table 3's two
#: loadings, unloaded and fully loaded (1.481, 2.599).
MODE_LOADS_KG = (SEED_LOADS_KG["unloaded"], SEED_LOADS_KG["fully loaded"])

# --------------------------------------------------------------------------- modes

#: Table 3 of the seed lab report: the measured damped frequency f_d [Hz] and
#: damping ratio ζ, unloaded then fully loaded (the tip masses of :data:`MODE_LOADS_KG`).
TABLE3_MODES = ((2.500, 0.0178), (1.829, 0.0582))

# --------------------------------------------------------------------------- limits

#: Lowest base position the safety layer allows [m] (the travel's lower end stop, with margin).
TRAVEL_MIN_M = -0.05
#: Highest base position the safety layer allows [m] (room for the report's 1 m move).
TRAVEL_MAX_M = 1.45
#: Fastest base speed the encoder card can count [m/s]: the seed lab report's
#: PC-QUAD04 at 1.25 MHz with 1 µm counts (the stage itself: 1.5 m/s).
ENCODER_MAX_SPEED_M_S = 1.25
#: Largest reference acceleration a move may ask for [m/s²].
ACCEL_MAX_M_S2 = 20.0
#: Largest |reference − base| before the safety layer trips [m].
FOLLOWING_ERROR_MAX_M = 0.25


def default_limits_file() -> LimitsFile:
    """The limits a target runs with before any upload (name "default").

    Returns
    -------
    LimitsFile
        Every field at its default (the constants above), as ``examples/limits.yaml``.
    """
    from common.schemas import LimitsFile

    return LimitsFile(name="default")


# --------------------------------------------------------------------------- simulated stage

#: The simulated stage's true values where Table 2 is approximate (its ``sim:
#: true_params``): track damping ``b_b`` 70 N·s/m, spring damping ``b_t`` 0.83
#: N·s/m and spring rate ``k_t`` 365 N/m, which put the base-held tip mode at
#: Table 3's unloaded 2.50 Hz, ζ 0.0178 with :data:`UNLOADED_TIP_MASS_KG`
#: (docs/simulated-stage.md, "Calibration").
SIM_TRUE_PARAMS = MappingProxyType({"b_b": 70.0, "b_t": 0.83, "k_t": 365.0})
