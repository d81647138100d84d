"""``/limits``: what a target's safety layer enforces every tick (``kind: limits``)."""

from __future__ import annotations

from host.api.routes._registry import registry_router

__all__ = ["router"]

router = registry_router("limits")
