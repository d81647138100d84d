"""``POST /sysid``: ``lsctl analyze sysid`` over REST, on runs the host stores.

The body names the runs by id (as ``GET /runs`` lists them) and carries the
CLI's options as JSON: ``model``, ``tip_mass_kg`` (``{run_id: kg}``, over the
runs' metadata), ``free`` (free-response run ids: b_t from their base-stopped
decay), ``fix``, ``bounds`` (``{name: [low, high]}``), ``bounds_preset``
(``default`` | ``appendix``) and ``t_max_s``. The reply is the CLI's ``--json``
object (:func:`pipelines.sysid.runs.identify_runs`): ``params``, ``fit``
(``nrmse``, ``at_bounds`` naming each bound a parameter ended at, ``sources``),
``per_run`` for ``flexible-nl``, ``modes``, ``notes``. An empty interval in
``bounds`` is a 422 naming the parameter.
"""

from __future__ import annotations

import asyncio
from typing import Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel, Field

from host.api.deps import AuthDep, RunsDep
from host.api.schemas import error_responses

__all__ = ["SysIdIn", "router"]

router = APIRouter(prefix="/sysid", tags=["runs"])


class SysIdIn(BaseModel):
    """What to identify, from which stored runs."""

    model_config = {"extra": "forbid"}

    runs: list[str] = Field(min_length=1, max_length=32, description="run ids (ramps)")
    model: Literal["flexible-nl", "flexible", "mass-damper"] = "flexible-nl"
    tip_mass_kg: dict[str, float] = Field(
        default_factory=dict, description="run id -> tip mass [kg], over the run's metadata"
    )
    free: list[str] = Field(
        default_factory=list, max_length=16, description="free-response run ids (b_t)"
    )
    fix: dict[str, float] = Field(default_factory=dict, description="parameters held")
    bounds: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="name -> [low, high] over the preset"
    )
    bounds_preset: Literal["default", "appendix"] = "default"
    t_max_s: float | None = Field(None, gt=0, description="fit only the first T seconds")


@router.post(
    "",
    responses=error_responses(401, 403, 404, 422),
    summary="Identify a plant model from stored runs (lsctl analyze sysid)",
)
async def sysid(body: SysIdIn, _auth: AuthDep, runs: RunsDep) -> dict[str, Any]:
    from pipelines.sysid.runs import identify_runs

    paths = [runs.mcap_path(r) for r in body.runs]
    free = [runs.mcap_path(r) for r in body.free]
    result, info = await asyncio.to_thread(
        identify_runs,
        paths,
        body.model,
        tip_mass_kg=body.tip_mass_kg,
        free=free,
        fix=body.fix,
        bounds=body.bounds,
        bounds_preset=body.bounds_preset,
        t_max_s=body.t_max_s,
    )
    out = result.as_dict()
    out["controller_source"] = info["controller_source"]
    if info.get("free"):
        out["free_responses"] = info["free"]
    return out
