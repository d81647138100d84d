"""``POST /deploy``: activate registry objects on a target, all or nothing."""

from __future__ import annotations

from fastapi import APIRouter

from host.api.deps import AuthDep, RegistryDep, SettingsDep, ZenohDep
from host.api.schemas import DeployIn, DeployOut, error_responses
from host.deploy import deploy as deploy_to_target

__all__ = ["router"]

router = APIRouter(tags=["deploy"])
_ERRORS = error_responses(401, 403, 404, 409, 422, 504)


@router.post("/deploy", response_model=DeployOut, responses=_ERRORS)
async def deploy(
    body: DeployIn,
    _auth: AuthDep,
    zenoh: ZenohDep,
    registry: RegistryDep,
    settings: SettingsDep,
) -> DeployOut:
    """Validate controller/shaper/plant/limits (stability against the plant that will be
    active, the base inside the new travel) and send one ``cmd/deploy``; a refusal
    changes nothing."""
    stage = zenoh.resolve(body.target)
    status = await zenoh.status(stage)
    result = await deploy_to_target(
        zenoh,
        registry,
        stage,
        status,
        controller=body.controller,
        shaper=body.shaper,
        plant=body.plant,
        limits=body.limits,
        clear_shaper=body.clear_shaper,
        timeout_s=settings.deploy_timeout_s,
    )
    return DeployOut(target=stage, active=result.get("active", result))
