"""Deploying registry objects to a target: validate everything, then one ``cmd/deploy``.

The host resolves every name in the registry, checks the controller's closed
loop against the plant that will be active (the requested one, else the one
the target runs now) before it sends anything, and sends a single
``DeployCommand``; the target applies it all or nothing. A refusal by the
target (its own validation) comes back as the matching lsctl error, and
nothing has changed.
"""

from __future__ import annotations

from typing import Any

from common.errors import ValidationError
from common.lab_defaults import default_limits_file, table2_plant_file
from common.schemas import (
    ControllerFile,
    DeployCommand,
    LimitsFile,
    PlantFile,
    ShaperFile,
)
from host.registry import Registry
from host.zenoh_client import ZenohClient

__all__ = ["SEED_PLANT", "active_plant", "deploy", "known_limits"]

#: The plant a target runs before any upload: Table 2 of the seed (the target's default,
#: the same file, its ``sim`` section included).
SEED_PLANT = table2_plant_file()

#: Limits a target runs with before any upload (``LimitsFile`` defaults, name "default").
DEFAULT_LIMITS = default_limits_file()


def active_plant(registry: Registry, status: dict[str, Any]) -> PlantFile | None:
    """The plant model the target runs now, as a file, if the host knows it.

    Found in the registry by the name in ``status["active"]["plant"]``; the
    target's built-in ``table2`` is the seed's Table 2. None for a plant the
    target was started with and this host never saw (``lsctl target --plant F``):
    then only the target's own check (the same ``check_stability``) applies.
    """
    name = (status.get("active") or {}).get("plant")
    if name and name in registry.names("plant"):
        return registry.get("plant", name)  # type: ignore[return-value]
    if name in (None, SEED_PLANT.name):
        return SEED_PLANT
    return None


def known_limits(status: dict[str, Any]) -> LimitsFile:
    """The target's limits as far as the host knows them (status, else the defaults).

    The target checks every move against its own limits as well; this copy only
    lets the host refuse early with the same message.
    """
    data = status.get("limits_file") or status.get("limits")
    if isinstance(data, dict):
        try:
            return LimitsFile.model_validate({"name": "target", **data, "kind": "limits"})
        except ValueError:
            pass
    return DEFAULT_LIMITS


async def deploy(
    zenoh: ZenohClient,
    registry: Registry,
    stage: str,
    status: dict[str, Any],
    *,
    controller: str | None = None,
    shaper: str | None = None,
    plant: str | None = None,
    limits: str | None = None,
    clear_shaper: bool = False,
    timeout_s: float = 30.0,
) -> dict[str, Any]:
    """Validate the named objects together and activate them on ``stage``.

    Parameters
    ----------
    zenoh : ZenohClient
    registry : Registry
    stage : str
        Target stage id (online).
    status : dict
        The target's current status (its active plant and loop rate).
    controller, shaper, plant, limits : str, optional
        Registry names; at least one of them or ``clear_shaper``.
    clear_shaper : bool
        Run without a shaper from now on.
    timeout_s : float
        How long the target may take to validate and swap [s].

    Returns
    -------
    dict
        The target's reply: ``{"active": {...}}``.

    Raises
    ------
    NotFoundError
        A name is not in the registry.
    UnstableError
        The controller's closed loop with the active plant is unstable (poles listed).
    ValidationError
        Nothing to deploy, ``shaper`` with ``clear_shaper``, a sample-rate mismatch,
        limits whose travel leaves out where the base is now.
    """
    if not (controller or shaper or plant or limits or clear_shaper):
        raise ValidationError(
            "deploy needs at least one of 'controller', 'shaper', 'plant', 'limits' or "
            "'clear_shaper'",
            field="controller",
        )
    if shaper and clear_shaper:
        raise ValidationError("give 'shaper' or 'clear_shaper', not both", field="clear_shaper")
    ctrl: ControllerFile | None = registry.get("controller", controller) if controller else None  # type: ignore[assignment]
    shp: ShaperFile | None = registry.get("shaper", shaper) if shaper else None  # type: ignore[assignment]
    plt: PlantFile | None = registry.get("plant", plant) if plant else None  # type: ignore[assignment]
    lim: LimitsFile | None = registry.get("limits", limits) if limits else None  # type: ignore[assignment]
    if shp is not None:
        _check_shaper(shp)
    if lim is not None:
        _check_limits(lim, status.get("position_m"))
    if ctrl is not None or plt is not None:
        from common.models import check_stability

        loop_ctrl = ctrl
        if loop_ctrl is None:
            loop_ctrl = _active_controller(registry, status)
        loop_plant = plt or active_plant(registry, status)
        if loop_ctrl is not None and loop_plant is not None:
            check_stability(loop_ctrl, loop_plant, status.get("rate_hz"))
    cmd = DeployCommand(
        controller=ctrl, shaper=shp, plant=plt, limits=lim, clear_shaper=clear_shaper
    )
    payload = cmd.model_dump(mode="json", exclude_none=True)
    return await zenoh.command(stage, "deploy", payload, timeout_s)


def _active_controller(registry: Registry, status: dict[str, Any]) -> ControllerFile | None:
    """The target's current controller if the host knows it (else the target checks)."""
    name = (status.get("active") or {}).get("controller")
    if name and name in registry.names("controller"):
        return registry.get("controller", name)  # type: ignore[return-value]
    return None


def _check_limits(limits: LimitsFile, position_m: float | None) -> None:
    """Refuse limits whose travel leaves out the base's position now [m]."""
    if position_m is None:
        return
    if position_m < limits.travel_min_m:
        raise ValidationError(
            f"limits {limits.name!r}: travel_min_m {limits.travel_min_m:g} m is above the "
            f"base's position {position_m:.4f} m",
            field="limits.travel_min_m",
        )
    if position_m > limits.travel_max_m:
        raise ValidationError(
            f"limits {limits.name!r}: travel_max_m {limits.travel_max_m:g} m is below the "
            f"base's position {position_m:.4f} m",
            field="limits.travel_max_m",
        )


def _check_shaper(shaper: ShaperFile) -> None:
    """Build the impulse sequence once, so a bad design is refused by the host."""
    from common.shapers import validate_shaper

    validate_shaper(shaper)
