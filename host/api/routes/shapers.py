"""``/shapers``: input shapers; ``GET /shapers/{name}`` adds impulses and V(f, ζ)."""

from __future__ import annotations

from typing import Any

from common.schemas import FileModel
from host.api.routes._registry import registry_router
from host.api.schemas import ShaperDocOut

__all__ = ["router"]


def _check_shaper(doc: FileModel) -> None:
    from common.shapers import validate_shaper

    validate_shaper(doc)  # type: ignore[arg-type]


def _detail(doc: FileModel) -> dict[str, Any]:
    from common.shapers import shaper_summary

    return shaper_summary(doc)  # type: ignore[arg-type]


router = registry_router(
    "shaper", validate=_check_shaper, detail=_detail, detail_model=ShaperDocOut
)
