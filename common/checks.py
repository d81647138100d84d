"""Checks of one scalar input: a ``ValidationError`` naming the field, the value and the bound.

Every package checks its numeric inputs with these, so a refusal reads the same
wherever it comes from (``"sample_rate_hz 0.0 must be finite and > 0"``).
"""

from __future__ import annotations

import math

from common.errors import ValidationError

__all__ = ["finite", "positive"]


def finite(name: str, value: float) -> float:
    """``value`` as a float, refused if NaN or infinite.

    Parameters
    ----------
    name : str
        The input's field name (in the message and as ``field``).
    value : float
        The value given.

    Raises
    ------
    ValidationError
        ``value`` is not finite.
    """
    value = float(value)
    if not math.isfinite(value):
        raise ValidationError(f"{name} {value} must be finite", field=name)
    return value


def positive(name: str, value: float) -> float:
    """As :func:`finite` (a rate [Hz], a duration [s], a mass [kg], ...), and refused
    unless > 0 too: ``ValidationError`` for NaN, infinite, zero or negative."""
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValidationError(f"{name} {value} must be finite and > 0", field=name)
    return value
