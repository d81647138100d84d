"""The registry resources share one router factory (upload, list, get)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import yaml
from fastapi import APIRouter, Request, status

from common.schemas import FileModel, dump_yaml
from host.api.deps import AuthDep, RegistryDep
from host.api.schemas import RegistryDocOut, RegistryListOut, UploadOut, error_responses
from host.registry import Registry, parse_upload, plural, validate_name

__all__ = ["registry_router"]

_BODY_DOC = {
    "requestBody": {
        "required": True,
        "description": "One document as YAML (application/yaml) or JSON; `kind` may be "
        "omitted. Unknown keys are errors.",
        "content": {
            "application/yaml": {"schema": {"type": "string"}},
            "application/json": {"schema": {"type": "object"}},
        },
    }
}
_ERRORS = error_responses(401, 403, 404, 413, 422)


def _doc_out(doc: FileModel) -> dict[str, Any]:
    text = dump_yaml(doc)
    return {"kind": doc.kind, "name": doc.name, "document": yaml.safe_load(text), "yaml": text}  # type: ignore[attr-defined]


def registry_router(
    kind: str,
    *,
    validate: Callable[[FileModel], None] | None = None,
    detail: Callable[[FileModel], dict[str, Any]] | None = None,
    detail_model: type = RegistryDocOut,
) -> APIRouter:
    """Router for ``POST /<kinds>``, ``GET /<kinds>``, ``GET /<kinds>/{name}``.

    Parameters
    ----------
    kind : str
        ``controller``, ``shaper``, ``plant`` or ``limits`` (path: ``host.registry.plural``).
    validate : callable, optional
        Extra check of an upload beyond its schema (raises ValidationError).
    detail : callable, optional
        Extra fields of ``GET /<kind>s/{name}``.
    """
    kinds = plural(kind)
    router = APIRouter(prefix=f"/{kinds}", tags=[kinds])

    @router.post(
        "",
        response_model=UploadOut,
        status_code=status.HTTP_201_CREATED,
        openapi_extra=_BODY_DOC,
        responses=_ERRORS,
        summary=f"Upload a {kind} (YAML or JSON)",
    )
    async def upload(request: Request, _auth: AuthDep, registry: RegistryDep) -> UploadOut:
        doc = parse_upload(await request.body(), kind)
        if validate is not None:
            validate(doc)
        created = registry.put(doc)
        return UploadOut(kind=kind, name=doc.name, created=created)

    @router.get("", response_model=RegistryListOut, summary=f"List the {kinds}")
    async def list_items(registry: RegistryDep) -> RegistryListOut:
        return RegistryListOut(items=registry.list(kind))  # type: ignore[arg-type]

    @router.get("/{name}", response_model=detail_model, responses=_ERRORS, summary=f"One {kind}")
    async def get_item(name: str, registry: RegistryDep) -> Any:
        doc = _get(registry, kind, name)
        out = _doc_out(doc)
        if detail is not None:
            out.update(detail(doc))
        return detail_model(**out)

    return router


def _get(registry: Registry, kind: str, name: str) -> FileModel:
    validate_name(name)
    return registry.get(kind, name)
