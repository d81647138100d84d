"""``/plants``: linear plant models and simulated-stage physics (``kind: plant``)."""

from __future__ import annotations

from common.schemas import FileModel
from host.api.routes._registry import registry_router

__all__ = ["router"]


def _check_plant(doc: FileModel) -> None:
    from common.models import params_from_plant

    params_from_plant(doc)  # type: ignore[arg-type]


router = registry_router("plant", validate=_check_plant)
