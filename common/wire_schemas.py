"""The JSON payloads of the wire as pydantic models: what docs/schemas/*.json are made of.

The command payloads that have a model elsewhere (``DeployCommand``,
``MoveCommand``, ``StatusMsg`` in :mod:`common.schemas`) are used as they are; the
others are defined here. The target validates the small requests (``ack``, a
run-file chunk, a simulated fault) with these same models, so the checked-in
schemas describe what it accepts. :func:`json_schemas` returns every schema by
name; ``docs/schemas/generate.py`` writes them and a test fails when a checked-in
file differs.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, create_model

from common.schemas import DeployCommand, MoveCommand, StatusMsg

__all__ = [
    "MAX_CHUNK_BYTES",
    "AckCommand",
    "EmptyCommand",
    "ErrorInfo",
    "ErrorReply",
    "RunChunkRequest",
    "SimFaultCommand",
    "json_schemas",
]

#: Largest run-file chunk served per query [bytes].
MAX_CHUNK_BYTES = 1 << 20

_RUN_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,126}$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EmptyCommand(BaseModel):
    """Payload of ``status``, ``stop``, ``estop``, ``reset``, ``runs``: an object
    whose keys are ignored (send ``{}``; an empty payload counts as ``{}``)."""

    model_config = ConfigDict(extra="allow", title="EmptyCommand")


class AckCommand(_Strict):
    """Payload of ``ack``: the host holds this run, verified; the target may delete it."""

    run_id: Annotated[str, Field(pattern=_RUN_ID_PATTERN)]


class RunChunkRequest(_Strict):
    """Payload of a query on ``lsctl/<id>/runs/<run_id>``: the byte range wanted."""

    offset: Annotated[StrictInt, Field(ge=0)] = 0
    length: Annotated[StrictInt, Field(ge=1, le=MAX_CHUNK_BYTES)] = MAX_CHUNK_BYTES


class SimFaultCommand(_Strict):
    """Payload of ``lsctl/<id>/sim/fault`` (simulated stage, ``LSCTL_SIM_FAULTS=1`` only)."""

    kind: Literal["encoder-glitch", "accel-stuck", "nan", "over-speed", "clear"]
    counts: StrictInt = 1000


class ErrorInfo(BaseModel):
    """What went wrong: the lsctl error class, a message naming field, value and bound."""

    type: Literal[
        "LsctlError",
        "ValidationError",
        "SchemaVersionError",
        "LimitError",
        "UnstableError",
        "StateError",
        "NotFoundError",
        "LsctlTimeoutError",
    ]
    message: str
    field: str | None = None
    poles: list[tuple[float, float]] | None = Field(
        default=None, description="UnstableError only: closed-loop poles [re, im] (z-plane)"
    )


class ErrorReply(_Strict):
    """A refused command: one reply, on a concrete key, then the query ends."""

    ok: Literal[False]
    error: ErrorInfo


class _Ok(_Strict):
    ok: Literal[True]


class ActiveNames(BaseModel):
    """Names of what a target runs (``null``: no shaper)."""

    controller: str | None = None
    shaper: str | None = None
    plant: str | None = None
    limits: str | None = None


class DeployResult(_Strict):
    active: ActiveNames


class MoveResult(_Strict):
    move_id: str
    run_id: str
    start_tick: int = Field(description="seq of the move's first sample")


class StopResult(_Strict):
    stopped: bool = Field(description="false: no move was in progress")
    move_id: str | None = None


class StateResult(_Strict):
    state: Literal["UNCONFIGURED", "INACTIVE", "ACTIVE", "FINALIZED", "FAULT"]


class RunEntry(BaseModel):
    """One run as the target lists it (only complete runs have a sha256)."""

    run_id: str
    size_bytes: int
    sha256: str | None
    complete: bool
    recovered: bool = False
    truncated: bool = False
    reason: str = ""
    samples: int | None = None
    move_id: str | None = None
    tag: str | None = None
    stage_id: str | None = None
    created_s: float


class RunsResult(_Strict):
    runs: list[RunEntry]


class AckResult(_Strict):
    run_id: str
    deleted: Literal[True]


class SimFaultResult(_Strict):
    injected: str
    counts: int
    t_s: float | None


def _reply(name: str, result: type[BaseModel], doc: str) -> type[BaseModel]:
    return create_model(name, __base__=_Ok, __doc__=doc, __module__=__name__, result=result)


StatusReply = _reply(
    "StatusReply",
    StatusMsg,
    "Reply to cmd/status, and every publication on lsctl/<id>/status.",
)
DeployReply = _reply("DeployReply", DeployResult, "Reply to cmd/deploy.")
MoveReply = _reply("MoveReply", MoveResult, "Reply to cmd/move.")
StopReply = _reply("StopReply", StopResult, "Reply to cmd/stop.")
StateReply = _reply("StateReply", StateResult, "Reply to cmd/estop and cmd/reset.")
RunsReply = _reply("RunsReply", RunsResult, "Reply to cmd/runs.")
AckReply = _reply("AckReply", AckResult, "Reply to cmd/ack.")
SimFaultReply = _reply("SimFaultReply", SimFaultResult, "Reply to lsctl/<id>/sim/fault.")

#: Schema name -> model, in the order docs/wire.md lists them.
MODELS: dict[str, type[BaseModel]] = {
    "EmptyCommand": EmptyCommand,
    "DeployCommand": DeployCommand,
    "MoveCommand": MoveCommand,
    "AckCommand": AckCommand,
    "RunChunkRequest": RunChunkRequest,
    "SimFaultCommand": SimFaultCommand,
    "StatusReply": StatusReply,
    "DeployReply": DeployReply,
    "MoveReply": MoveReply,
    "StopReply": StopReply,
    "StateReply": StateReply,
    "RunsReply": RunsReply,
    "AckReply": AckReply,
    "SimFaultReply": SimFaultReply,
    "ErrorReply": ErrorReply,
}
__all__ += ["MODELS"]


def json_schemas() -> dict[str, dict[str, Any]]:
    """JSON Schema (draft 2020-12, as pydantic writes it) of every wire payload, by name."""
    out = {}
    for name, model in MODELS.items():
        schema = model.model_json_schema()
        schema["title"] = name
        schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}
        out[name] = schema
    return out
