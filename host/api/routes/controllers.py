"""``/controllers``: discrete transfer functions (``kind: controller``)."""

from __future__ import annotations

from host.api.routes._registry import registry_router

__all__ = ["router"]

router = registry_router("controller")
