"""Bounds of the flexible-model fits: defaults, the user's ``NAME=LO:HI``, hits.

Shared by the linear ``flexible`` fit (:mod:`pipelines.sysid.linear`) and the gray-box
``flexible-nl`` fit (:mod:`pipelines.sysid.nonlinear`): the same parsing, the same
ValidationError for an empty interval, and the same report of a parameter that
ends at a bound (``fit.at_bounds``: one string per parameter naming the bound,
``fit.bounds_hit``: ``{name: "lower" | "upper"}``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from common.errors import ValidationError

__all__ = [
    "BOUND_PRESETS",
    "bounds_hit",
    "check_bounds",
    "describe_hits",
    "parse_bounds",
]

#: ``--bounds`` presets: ``appendix`` (the seed's LB/UB) or ``default`` (physical, wide).
BOUND_PRESETS = ("default", "appendix")


def check_bounds(
    keys: Sequence[str], bounds: Mapping[str, Sequence[float]] | None
) -> dict[str, tuple[float, float]]:
    """``bounds`` as ``{name: (lo, hi)}`` floats, every name in ``keys`` and lo < hi.

    Raises
    ------
    ValidationError
        An unknown name, a malformed pair, a NaN, or an empty interval (lo >= hi),
        naming the parameter (``field``) and both ends.
    """
    out: dict[str, tuple[float, float]] = {}
    for name, pair in (bounds or {}).items():
        if name not in keys:
            raise ValidationError(
                f"unknown bounds parameter {name!r}; the model takes {list(keys)}",
                field=f"bounds.{name}",
            )
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise ValidationError(
                f"bounds.{name} = {pair!r} must be a pair [low, high]", field=f"bounds.{name}"
            ) from None
        if math.isnan(lo) or math.isnan(hi):
            raise ValidationError(f"bounds.{name} has a NaN end", field=f"bounds.{name}")
        if not lo < hi:
            raise ValidationError(
                f"bounds.{name} = [{lo:g}, {hi:g}] is empty: low must be < high "
                f"(to hold {name} at a value use --fix {name}=VALUE)",
                field=f"bounds.{name}",
            )
        out[name] = (lo, hi)
    return out


def parse_bounds(items: Sequence[str] | None) -> dict[str, tuple[float, float]]:
    """``["b_b=0:200", "k_t=100:2000"]`` → ``{"b_b": (0, 200), ...}`` (CLI ``--bound``).

    Each end may be ``inf``/``-inf``. The intervals are checked by
    :func:`check_bounds` (with the model's keys) where they are used.
    """
    out: dict[str, tuple[float, float]] = {}
    for item in items or []:
        name, sep, rest = item.partition("=")
        lo_s, colon, hi_s = rest.partition(":")
        try:
            if not (sep and colon):
                raise ValueError
            out[name.strip()] = (float(lo_s), float(hi_s))
        except ValueError:
            raise ValidationError(
                f"--bound {item!r} must be NAME=LO:HI, e.g. b_b=0:200", field="bounds"
            ) from None
    return out


def bounds_hit(
    values: Mapping[str, float],
    bounds: Mapping[str, tuple[float, float]],
    free: Sequence[str],
    rel_tol: float = 1e-6,
) -> dict[str, str]:
    """``{name: "lower" | "upper"}`` for the free parameters that ended at a bound.

    At a bound means within ``rel_tol`` of the interval's width (or of the value,
    for an unbounded interval) of that end.
    """
    hit: dict[str, str] = {}
    for k in free:
        lo, hi = bounds[k]
        v = float(values[k])
        span = hi - lo if math.isfinite(hi - lo) else max(abs(v), 1.0)
        tol = rel_tol * span
        if v == lo or (math.isfinite(lo) and v <= lo + tol):
            hit[k] = "lower"
        elif v == hi or (math.isfinite(hi) and v >= hi - tol):
            hit[k] = "upper"
    return hit


def describe_hits(hit: Mapping[str, str], bounds: Mapping[str, tuple[float, float]]) -> list[str]:
    """One string per hit naming the bound: ``"b_b at its upper bound 45"``."""
    out = []
    for k, side in hit.items():
        lo, hi = bounds[k]
        out.append(f"{k} at its {side} bound {lo if side == 'lower' else hi:g}")
    return out
