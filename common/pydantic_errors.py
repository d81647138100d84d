"""A pydantic validation error as lsctl's :class:`~common.errors.ValidationError`.

One wording everywhere (files, the target's commands, configs, the REST API): each
offending field as ``<dotted.path>: <reason>``, joined with ``; ``, pydantic's
``Value error,`` prefix dropped, an unknown key called so; ``field`` is the first path.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from common.errors import ValidationError

__all__ = ["describe_errors", "validation_error"]


def describe_errors(
    errors: Iterable[Mapping[str, Any]],
    *,
    prefix: str = "",
    drop_loc: tuple[str, ...] = (),
    no_loc: str = "",
    with_input: bool = False,
) -> tuple[str, str | None]:
    """The message and first field of pydantic's ``err.errors()``.

    Parameters
    ----------
    errors : iterable of mapping
        ``pydantic.ValidationError.errors()`` (or FastAPI's ``RequestValidationError``).
    prefix : str
        Put before every path (``"driver_options."``).
    drop_loc : tuple of str
        Location parts left out of the path (FastAPI's ``"body"``, ``"query"``).
    no_loc : str
        Path of an error with no location (a model-level check). Empty: the check's
        own message stands alone, and when it starts with a field name (``"a must be
        less than b"``) and ``prefix`` is given, that name is the field.
    with_input : bool
        Append ``, got <value>`` (up to 120 characters) for a scalar value that failed.

    Returns
    -------
    (str, str or None)
        ``"a.b: reason; c: reason"`` and the first path (None when there is none).
    """
    parts: list[str] = []
    first: str | None = None
    for e in errors:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p not in drop_loc) or no_loc
        kind = e.get("type")
        if kind == "extra_forbidden":
            text = "unknown key"
        elif kind == "missing":
            text = "field required"
        else:
            text = str(e.get("msg", "invalid")).removeprefix("Value error, ")
            if with_input and not isinstance(e.get("input"), dict | list | type(None)):
                text += f", got {e['input']!r}"[:120]
        if loc:
            parts.append(f"{prefix}{loc}: {text}")
            first = first or f"{prefix}{loc}"
        else:
            parts.append(f"{prefix}{text}" if prefix else text)
            if prefix and first is None:
                first = f"{prefix}{text.split(' ', 1)[0]}"
    return "; ".join(parts), first


def validation_error(err: Any, what: str | None = None, **options: Any) -> ValidationError:
    """``err`` (a pydantic or FastAPI validation error) as one :class:`ValidationError`.

    Parameters
    ----------
    err : pydantic.ValidationError or fastapi.exceptions.RequestValidationError
    what : str, optional
        What was being read (``"deploy"``, ``"target config"``): the message's head.
    **options
        As :func:`describe_errors`.
    """
    message, first = describe_errors(err.errors(), **options)
    return ValidationError(f"{what}: {message}" if what else message, field=first)
