"""``POST /controllers/design``: the controller design of ``lsctl design controller`` over REST.

The body is a :class:`common.design.DesignRequest` plus the plant (a registry
name, or a plant document inline) and ``save``; the reply is the same summary
the CLI prints with ``--json`` (:meth:`common.design.DesignReport.summary`), the
controller document and its YAML. With ``"save": true`` the controller is stored
in the registry, ready for ``POST /deploy``.
"""

from __future__ import annotations

import asyncio
from typing import Any

import yaml
from fastapi import APIRouter
from pydantic import BaseModel, Field

from common.design.request import DesignRequest
from common.errors import ValidationError
from common.schemas import Name, PlantFile, dump_yaml, parse_document
from host.api.deps import AuthDep, RegistryDep
from host.api.schemas import error_responses

__all__ = ["DesignIn", "DesignOut", "router"]

router = APIRouter(prefix="/controllers", tags=["controllers"])


class DesignIn(DesignRequest):
    """A design request: the CLI's options as JSON, the plant by name or inline."""

    plant: Name | dict[str, Any] = Field(
        description="registry name of a plant, or a plant document (`kind` may be omitted)"
    )
    save: bool = Field(False, description="store the controller in the registry")


class DesignOut(BaseModel):
    """The design summary, the controller document and whether it was stored."""

    summary: dict[str, Any]
    controller: dict[str, Any]
    yaml: str
    saved: bool
    created: bool | None = None


def _plant(spec: str | dict[str, Any], registry) -> PlantFile:
    if isinstance(spec, str):
        return registry.get("plant", spec)
    data = spec if "kind" in spec else {"kind": "plant", **spec}
    try:
        return parse_document(data, expected_kind="plant")  # type: ignore[return-value]
    except ValidationError as err:
        where = f"plant.{err.field}" if err.field else "plant"
        raise ValidationError(err.message, field=where) from None


@router.post(
    "/design",
    response_model=DesignOut,
    responses=error_responses(401, 403, 404, 422),
    summary="Design a PD / lead / PID controller by pole placement",
)
async def design(body: DesignIn, _auth: AuthDep, registry: RegistryDep) -> DesignOut:
    plant = _plant(body.plant, registry)
    request = DesignRequest(**body.model_dump(exclude={"plant", "save"}, exclude_unset=True))
    from common.design import design_controller  # scipy: loaded at the first design

    report = await asyncio.to_thread(design_controller, request, plant)
    doc = report.controller_file
    created = registry.put(doc) if body.save else None
    text = dump_yaml(doc)
    return DesignOut(
        summary=report.summary(),
        controller=yaml.safe_load(text),
        yaml=text,
        saved=body.save,
        created=created,
    )
