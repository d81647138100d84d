"""One error base for lsctl; each subclass also inherits the builtin it resembles.

A message names the field, the value and the bound, so a user can fix the input
without reading code.
"""

from __future__ import annotations

__all__ = [
    "LimitError",
    "LsctlError",
    "LsctlTimeoutError",
    "NotFoundError",
    "SchemaVersionError",
    "StateError",
    "UnstableError",
    "ValidationError",
    "error_from_dict",
]


class LsctlError(Exception):
    """Base of every error lsctl raises on purpose.

    Parameters
    ----------
    message : str
        Human-readable text naming the field, the value and the bound.
    field : str, optional
        Dotted path of the offending input field (``"modes.0.zeta"``).
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field

    def to_dict(self) -> dict:
        """Wire / JSON form: ``{"type", "message", "field"}``."""
        return {"type": type(self).__name__, "message": self.message, "field": self.field}


class ValidationError(LsctlError, ValueError):
    """An input (file, request, parameter) is malformed or out of range."""


class SchemaVersionError(ValidationError):
    """A file names a schema version newer than this parser understands."""


class LimitError(ValidationError):
    """A move or command would break a configured limit (travel, velocity, ...)."""


class UnstableError(ValidationError):
    """A controller's closed loop with the plant model is unstable.

    Parameters
    ----------
    poles : list of complex
        The closed-loop poles (z-plane), listed in the message.
    """

    def __init__(self, message: str, *, poles=(), field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.poles = [complex(p) for p in poles]

    def to_dict(self) -> dict:
        out = super().to_dict()
        out["poles"] = [[p.real, p.imag] for p in self.poles]
        return out


class StateError(LsctlError, RuntimeError):
    """The command is not allowed in the current lifecycle state."""


class NotFoundError(LsctlError, KeyError):
    """A named object (controller, shaper, plant, run, target) does not exist."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return self.message


class LsctlTimeoutError(LsctlError, TimeoutError):
    """A remote party did not answer in time."""


_BY_NAME = {
    cls.__name__: cls
    for cls in (
        LsctlError,
        ValidationError,
        SchemaVersionError,
        LimitError,
        UnstableError,
        StateError,
        NotFoundError,
        LsctlTimeoutError,
    )
}


def error_from_dict(data: dict) -> LsctlError:
    """Rebuild an error received over the wire (inverse of :meth:`LsctlError.to_dict`)."""
    cls = _BY_NAME.get(str(data.get("type")), LsctlError)
    message = str(data.get("message", "unknown error"))
    field = data.get("field")
    if cls is UnstableError:
        poles = [complex(re, im) for re, im in data.get("poles", [])]
        return UnstableError(message, poles=poles, field=field)
    return cls(message, field=field)
