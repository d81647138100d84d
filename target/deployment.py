"""What a target runs with, and the full validation of an upload before it is swapped in.

The defaults make a target usable without any upload: the seed's PD
controller ``C(z) = 2750 (z − 0.95)/z`` at 1 kHz (``num [2750, -2612.5]``,
``den [1, 0]``), the Table 2 plant with the default simulated-stage
parameters, the default limits, and no shaper.

:func:`build_active` runs off the loop's thread (in the Zenoh callback): it
checks closed-loop stability against the plant model, designs the shaper once
and checks it at the loop's rate (Nyquist included), and builds fresh steppers
from what was checked. The loop then swaps the
result in whole (:meth:`target.loop.Loop.apply_active`); a refused upload
changes nothing.
"""

from __future__ import annotations

import math

# Imported here, with the module, not at the first deploy: common.shapers brings
# scipy.optimize (~0.6-1 s of CPU), which made the first deploy after start-up answer
# in 0.8 s on a loaded machine (test_command_plane's 0.5 s bound on every reply).
from common.controllers import ControllerStepper
from common.errors import ValidationError
from common.lab_defaults import default_limits_file, seed_controller_file, table2_plant_file
from common.models import check_stability
from common.schemas import DeployCommand, PlantFile, ShaperFile
from common.shapers import ShaperStepper, discretize_shaper, validate_shaper
from target.loop import Active

__all__ = [
    "DEFAULT_CONTROLLER",
    "DEFAULT_LIMITS",
    "DEFAULT_PLANT",
    "build_active",
    "default_active",
]

# The seed lab report's defaults, built from common.lab_defaults.
DEFAULT_CONTROLLER = seed_controller_file()
DEFAULT_PLANT = table2_plant_file()
DEFAULT_LIMITS = default_limits_file()


def _shaper_stepper(shaper: ShaperFile, rate_hz: float):
    """The shaper's stepper and the time [s] its output takes to settle after its input.

    :func:`common.shapers.validate_shaper` designs the shaper once and checks it at
    the loop's rate: amplitudes that do not sum to 1, modes out of range, over-long
    shapers and a mode at or above the loop's Nyquist frequency are refused (field
    ``shaper.modes.<i>...``). The stepper runs the sequence that was checked
    (``exact``); ``floor`` rounds each mode's own sequence as the seed's appendix
    does, so it discretises the file mode by mode.
    """
    try:
        seq = validate_shaper(shaper, rate_hz)
    except ValidationError as err:
        field = f"shaper.{err.field}" if err.field else "shaper"
        raise ValidationError(f"shaper {shaper.name!r}: {err.message}", field=field) from err
    if shaper.discretization == "exact":
        stepper = ShaperStepper.from_sequence(seq, rate_hz, "exact")
    else:
        stepper = ShaperStepper.from_taps(discretize_shaper(shaper, rate_hz))
    return stepper, (stepper.length - 1) / rate_hz


def build_active(
    current: Active | None, cmd: DeployCommand, rate_hz: float, *, check_rate: bool = True
) -> Active:
    """Validate ``cmd`` on top of ``current`` and build a complete new :class:`Active`.

    Parameters
    ----------
    current : Active or None
        What runs now (None: start from the defaults).
    cmd : DeployCommand
        Any subset of controller, shaper, plant, limits (``clear_shaper`` drops the shaper).
    rate_hz : float
        The loop rate [Hz]; the controller must be designed for it.

    Returns
    -------
    Active
        New files and fresh steppers; nothing of ``current`` is modified.

    Raises
    ------
    UnstableError
        The controller's closed loop with the plant model is unstable (poles listed).
    ValidationError
        Sample rate mismatch, shaper amplitudes not summing to 1, a shaper mode at
        or above the loop's Nyquist frequency (``shaper.modes.<i>.freq_hz``), or a
        shaper given together with ``clear_shaper``.
    """
    controller = cmd.controller or (current.controller_file if current else DEFAULT_CONTROLLER)
    plant = cmd.plant or (current.plant_file if current else DEFAULT_PLANT)
    limits = cmd.limits or (current.limits_file if current else DEFAULT_LIMITS)
    if cmd.clear_shaper and cmd.shaper is not None:
        raise ValidationError("give a shaper or clear_shaper, not both", field="clear_shaper")
    shaper = (
        None if cmd.clear_shaper else (cmd.shaper or (current.shaper_file if current else None))
    )
    check_stability(controller, plant, rate_hz if check_rate else None)
    if shaper is not None:
        shaper_stepper, shaper_duration_s = _shaper_stepper(shaper, rate_hz)
    else:
        shaper_stepper, shaper_duration_s = None, 0.0
    return Active(
        controller_file=controller,
        plant_file=plant,
        limits_file=limits,
        shaper_file=shaper,
        controller=ControllerStepper.from_file(controller),
        shaper=shaper_stepper,
        shaper_duration_s=shaper_duration_s,
    )


def default_active(rate_hz: float, plant: PlantFile | None = None) -> Active:
    """The start-up deployment: seed PD, ``plant`` (default Table 2), default limits.

    At a loop rate other than the seed's 1 kHz the default controller is
    re-stated for that rate with the same coefficients (its stability is still
    checked).
    """
    controller = DEFAULT_CONTROLLER
    if not math.isclose(rate_hz, controller.sample_rate_hz):
        controller = controller.model_copy(update={"sample_rate_hz": float(rate_hz)})
    cmd = DeployCommand(controller=controller, plant=plant or DEFAULT_PLANT)
    return build_active(None, cmd, rate_hz)
