"""Move tracker: start moves on targets and follow them to their end.

``POST /moves`` -> :meth:`MoveTracker.start`: the request is checked against
the target (online, not FAULT, no move running) and its limits (through
:func:`common.profiles.make_profile`); when it names a shaper other than the
one deployed, that shaper is deployed first; then ``cmd/move`` is sent and the
move is ``running``. The tracker follows the target's status: ``last_move``
with this move's id ends it. A target that goes offline during a move fails
the move with the reason. A finished move's run is pulled into the run store
and its metrics computed by the pipeline before the move shows ``done`` (while
that happens ``phase`` says ``transferring`` / ``analyzing``).

A target that goes offline may only be unreachable (a network cut) and finish
the move all the same. Such a move is ``failed`` at once (the host cannot know
better) with ``outcome_pending``; when the target is back online the host
reconciles it with the target's own record: its status ``last_move`` (after
the move has ended, if it was still running), else the run's ``move_end`` event
(or its ``run_end`` metadata). The move then takes the target's outcome
(``done`` with its metrics from the pulled run, or ``aborted``/``failed`` with
the target's reason), and ``outage`` says when the target was unreachable and
where the outcome came from. A target with no record of the move (killed and
restarted) leaves it ``failed``. Pending moves are kept on disk, so a restarted
host reconciles them too.

States: ``queued`` (accepted by the host, not yet by the target), ``running``,
``done``, ``failed``, ``aborted``.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import secrets
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from common.errors import LsctlError, LsctlTimeoutError, NotFoundError, StateError
from common.schemas import MoveRequest
from common.strict_json import strict_json
from host import trace
from host.deploy import deploy, known_limits
from host.registry import Registry
from host.runstore import RunStore
from host.zenoh_client import ZenohClient

__all__ = ["MOVE_STATES", "MoveRecord", "MoveTracker", "compute_metrics"]

log = logging.getLogger("lsctl.host.moves")

MOVE_STATES = ("queued", "running", "done", "failed", "aborted")
_TERMINAL = ("done", "failed", "aborted")
_FRESH_STATUS_S = 0.3  # a published status younger than this [s] stands for a query
_RECONCILE_POLL_S = 0.25  # status poll while a reconciled move is still running [s]
_RECONCILE_MARGIN_S = 60.0  # wait for a still-running move: its duration and this [s]


@dataclass
class MoveRecord:
    """One move as the host follows it."""

    id: str
    target: str
    request: dict[str, Any]
    state: str = "queued"
    phase: str = ""  # running: moving | transferring | analyzing
    run_id: str | None = None
    start_tick: int | None = None  # the target's tick (sample seq) the move started at
    reason: str = ""
    created_s: float = field(default_factory=time.time)
    started_s: float | None = None
    ended_s: float | None = None
    duration_s: float | None = None  # the profile's duration [s]
    metrics: dict[str, Any] | None = None
    run_stored: bool = False
    run_error: str = ""
    offline_s: float | None = None  # the target went unreachable during the move [s, epoch]
    outcome_pending: bool = False  # failed by an outage, to be checked with the target
    outage: str = ""  # when the target was unreachable, and where the outcome came from

    def to_dict(self) -> dict[str, Any]:
        """JSON form of ``GET /moves/{id}``."""
        return asdict(self)


def compute_metrics(path: str) -> dict[str, Any]:
    """Move metrics of one run file via the pipeline (runs in a worker thread).

    Returns
    -------
    dict
        ``pipelines.metrics.move_metrics`` output with non-finite values as None.
    """
    from pipelines.io import load_run
    from pipelines.metrics import move_metrics

    trace.mark("metrics_thread_start")
    loaded = load_run(path)  # (samples, metadata[, events])
    df, meta = loaded[0], loaded[1]
    trace.mark("metrics_loaded")
    out = strict_json(move_metrics(df, meta))
    trace.mark("metrics_thread_end")
    return out


class MoveTracker:
    """Starts and follows moves; keeps the last ``keep`` of them in memory.

    Parameters
    ----------
    zenoh : ZenohClient
    registry : Registry
    runs : RunStore
    run_wait_s : float
        How long a finished run may take to be listed complete by the target [s].
    """

    def __init__(
        self,
        zenoh: ZenohClient,
        registry: Registry,
        runs: RunStore,
        *,
        run_wait_s: float = 20.0,
        deploy_timeout_s: float = 30.0,
        keep: int = 1000,
        store_dir: Path | None = None,
    ) -> None:
        self.zenoh = zenoh
        self.registry = registry
        self.runs = runs
        self.run_wait_s = run_wait_s
        self.deploy_timeout_s = deploy_timeout_s
        self.moves: collections.OrderedDict[str, MoveRecord] = collections.OrderedDict()
        self._keep = keep
        self._tasks: set[asyncio.Task] = set()
        self._busy: dict[str, str] = {}  # stage -> id of the move being started or run
        self._reconciling: set[str] = set()  # ids of moves being reconciled
        self.store_dir = Path(store_dir) if store_dir is not None else None
        if self.store_dir is not None:
            self.store_dir.mkdir(parents=True, exist_ok=True)
            self._load()
        zenoh.subscribe("status", self._on_status)
        zenoh.subscribe("offline", self._on_offline)
        zenoh.subscribe("online", self._on_online)

    # ------------------------------------------------------------------ API

    def get(self, move_id: str) -> MoveRecord:
        """The move ``move_id``; NotFoundError if unknown."""
        rec = self.moves.get(move_id)
        if rec is None:
            raise NotFoundError(f"move {move_id!r} is unknown to this host", field="id")
        return self._with_store(rec)

    def all(self) -> list[MoveRecord]:
        """Every move kept, oldest first."""
        return [self._with_store(rec) for rec in list(self.moves.values())]

    def _with_store(self, rec: MoveRecord) -> MoveRecord:
        """``rec`` with ``run_stored`` as the run store has it: a run pulled by a sync is
        listed in ``/runs`` before the sync has gone through the moves."""
        if rec.run_id and not rec.run_stored and self.runs.has(rec.run_id):
            rec.run_stored = True
            rec.run_error = ""
            if rec.state in _TERMINAL:
                self._save(rec)
        return rec

    async def start(self, req: MoveRequest) -> MoveRecord:
        """Validate a move request, deploy its shaper if needed, and start it.

        Raises
        ------
        StateError
            Target offline, in FAULT, not ACTIVE, or busy with another move.
        LimitError, ValidationError
            The move would break the target's limits or is malformed.
        NotFoundError
            Unknown target or shaper.
        """
        from common.profiles import make_profile

        trace.mark("move_route")
        stage = self.zenoh.resolve(req.target)
        if stage in self._busy:
            raise StateError(
                f"target {stage!r} is busy with move {self._busy[stage]!r}", field="target"
            )
        move_id = f"m{secrets.token_hex(6)}"
        self._busy[stage] = move_id
        try:
            # A shaped move decides on the deployed shaper: that must not come from a
            # published status older than a deploy that just changed it.
            status = await self._status(stage, fresh=req.shaper is not None)
            trace.mark("move_status")
            _check_state(stage, status)
            # The move starts from the position the loop holds (else the measured one).
            start_m = status.get("hold_m", status.get("position_m"))
            start_m = float(start_m) if isinstance(start_m, (int, float)) else 0.0
            profile = make_profile(req, start_m, known_limits(status))
            trace.mark("move_profile")
            active_shaper = (status.get("active") or {}).get("shaper")
            if req.shaper is not None and req.shaper != active_shaper:
                await deploy(
                    self.zenoh,
                    self.registry,
                    stage,
                    status,
                    shaper=req.shaper,
                    timeout_s=self.deploy_timeout_s,
                )
            request = req.model_dump(mode="json")
            rec = MoveRecord(
                id=move_id,
                target=stage,
                request=request,
                duration_s=float(profile.duration_s),
            )
            # The MoveCommand payload: the validated request and two fields made here
            # (the move id above, the host id validated when the client was built);
            # the target validates it as a MoveCommand in any case.
            cmd = {**request, "target": stage, "move_id": move_id, "host_id": self.zenoh.host_id}
            trace.mark("move_cmd", id=move_id)
            result = await self.zenoh.command(stage, "move", cmd)
            trace.mark("move_reply", id=move_id)
        except BaseException:
            self._busy.pop(stage, None)
            raise
        rec.state = "running"
        rec.phase = "moving"
        rec.run_id = result.get("run_id")
        tick = result.get("start_tick")
        rec.start_tick = int(tick) if isinstance(tick, int) else None
        rec.started_s = time.time()
        self._remember(rec)
        return rec

    async def _status(self, stage: str, *, fresh: bool = False) -> dict[str, Any]:
        """The target's status: the last published one when fresh and idle, else asked for.

        The published status (~10 Hz) spares a round trip on the way to ``cmd/move``;
        anything that would refuse the move is confirmed by a fresh query first. The
        target checks the move against its own state and limits again in any case.
        """
        info = None if fresh else self.zenoh.targets.get(stage)
        if info is not None and info.status is not None and info.status_rx_s is not None:
            fresh = time.monotonic() - info.status_rx_s < _FRESH_STATUS_S
            status = info.status
            if fresh and status.get("state") == "ACTIVE" and not status.get("move"):
                return status
        return await self.zenoh.status(stage)

    # ------------------------------------------------------------------ following (loop thread)

    def _remember(self, rec: MoveRecord) -> None:
        self.moves[rec.id] = rec
        while len(self.moves) > self._keep:
            old_id, old = next(iter(self.moves.items()))
            if old.state not in _TERMINAL:
                break
            del self.moves[old_id]

    def _running_on(self, stage: str) -> list[MoveRecord]:
        return [
            r
            for r in self.moves.values()
            if r.target == stage and r.state == "running" and r.phase == "moving"
        ]

    def _on_status(self, stage: str, status: dict[str, Any]) -> None:
        running = self._running_on(stage)
        if not running:
            return
        last = status.get("last_move") or {}
        current = (status.get("move") or {}).get("move_id")
        for rec in running:
            if last.get("move_id") == rec.id:
                state = str(last.get("state", "done"))
                if state not in _TERMINAL:
                    state = "failed"
                self._move_ended(rec, state, str(last.get("reason") or ""))
            elif current != rec.id and status.get("state") == "FAULT":
                fault = status.get("fault") or {}
                self._move_ended(rec, "failed", f"target fault: {fault.get('message', fault)}")

    def _on_offline(self, stage: str, reason: str) -> None:
        for rec in self._running_on(stage):
            rec.run_error = "the target went offline before the run was transferred"
            rec.offline_s = time.time()
            rec.outcome_pending = True
            rec.outage = (
                f"target unreachable from {_utc(rec.offline_s)} ({reason}); "
                "outcome pending: checked with the target's record when it is back"
            )
            self._finish(rec, "failed", f"target {stage!r} went offline during the move: {reason}")

    def _on_online(self, stage: str, _reason: str) -> None:
        # Runs a crash or an outage left on the target come over when it is back.
        self._spawn(self._sync(stage))
        # Moves failed by the outage take the target's own outcome.
        online_s = time.time()
        for rec in list(self.moves.values()):
            if rec.target == stage and rec.outcome_pending and rec.id not in self._reconciling:
                self._reconciling.add(rec.id)
                self._spawn(self._reconcile(rec, online_s))

    async def _sync(self, stage: str) -> None:
        await asyncio.sleep(0.5)
        try:
            pulled = await self.runs.sync(stage)
        except LsctlError as err:
            log.info("run sync with %s: %s", stage, err)
            return
        for rec in self.moves.values():
            if rec.run_id in pulled:
                rec.run_stored = True
                rec.run_error = ""
                self._save(rec)

    def _move_ended(self, rec: MoveRecord, state: str, reason: str) -> None:
        rec.reason = reason
        rec.ended_s = time.time()
        rec.phase = "transferring"
        self._spawn(self._collect(rec, state))

    def _finish(self, rec: MoveRecord, state: str, reason: str | None = None) -> None:
        if reason is not None:
            rec.reason = reason
        rec.ended_s = rec.ended_s or time.time()
        rec.state = state
        rec.phase = ""
        if self._busy.get(rec.target) == rec.id:
            del self._busy[rec.target]
        self._save(rec)

    def _save(self, rec: MoveRecord) -> None:
        """Keep a finished move on disk (``<store_dir>/<id>.json``) for a restarted host."""
        if self.store_dir is None:
            return
        path = self.store_dir / f"{rec.id}.json"
        tmp = path.with_suffix(".tmp")
        try:
            tmp.write_text(json.dumps(rec.to_dict(), allow_nan=False))
            os.replace(tmp, path)
        except (OSError, ValueError) as err:
            log.warning("move %s not saved: %s", rec.id, err)

    def _load(self) -> None:
        files = sorted(self.store_dir.glob("m*.json"), key=lambda p: p.stat().st_mtime)  # type: ignore[union-attr]
        for path in files[-self._keep :]:
            try:
                rec = MoveRecord(**json.loads(path.read_text()))
            except (OSError, ValueError, TypeError):
                continue
            if rec.state in _TERMINAL:
                self.moves[rec.id] = rec

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _collect(self, rec: MoveRecord, state: str) -> None:
        """Pull the run of a finished move, compute its metrics, then end the move."""
        # The target is free for the next move as soon as its move has ended.
        if self._busy.get(rec.target) == rec.id:
            del self._busy[rec.target]
        trace.mark("collect_start", id=rec.id)
        try:
            await self._store_run(rec, state)
        finally:
            if rec.state == "running":
                self._finish(rec, state)
            trace.mark("collect_end", id=rec.id)

    async def _store_run(self, rec: MoveRecord, state: str, *, analyze: bool = True) -> None:
        """Pull the move's run and (``done``) compute its metrics; errors go to ``run_error``."""
        try:
            if rec.run_id:
                wait_s = self.run_wait_s if state == "done" else min(self.run_wait_s, 5.0)
                await self.runs.pull(rec.target, rec.run_id, wait_s=wait_s)
                trace.mark("collect_pulled", id=rec.id)
                rec.run_stored = True
                rec.run_error = ""
                if state == "done" and analyze:
                    if rec.state == "running":
                        rec.phase = "analyzing"
                    path = str(self.runs.mcap_path(rec.run_id))
                    try:
                        rec.metrics = await asyncio.to_thread(compute_metrics, path)
                        trace.mark("collect_metrics", id=rec.id)
                        await asyncio.to_thread(
                            self.runs.update, rec.run_id, metrics=rec.metrics, move_id=rec.id
                        )
                    except Exception as err:  # the analysis is not the move: report, go on
                        log.warning("metrics of run %s failed: %s", rec.run_id, err)
                        rec.run_error = f"metrics failed: {type(err).__name__}: {err}"
        except LsctlError as err:
            self._not_stored(rec, f"run not transferred: {err.message}")
        except Exception as err:
            log.exception("collecting run %s failed", rec.run_id)
            self._not_stored(rec, f"run not transferred: {type(err).__name__}: {err}")

    def _not_stored(self, rec: MoveRecord, error: str) -> None:
        if rec.run_id and self.runs.has(rec.run_id):  # a sync pulled it meanwhile
            rec.run_stored = True
        else:
            rec.run_error = error

    # ------------------------------------------------------------------ reconciliation

    async def _reconcile(self, rec: MoveRecord, online_s: float) -> None:
        """A move failed by an outage takes the target's outcome, now that it is back."""
        try:
            try:
                outcome = await self._target_outcome(rec)
            except LsctlError as err:  # offline again, or no answer: the next online retries
                log.info("move %s: not reconciled yet: %s", rec.id, err)
                return
            span = f"target unreachable from {_utc(rec.offline_s)} to {_utc(online_s)}"
            if outcome is None:
                rec.outcome_pending = False
                rec.outage = f"{span}; the target has no record of the move (restarted?)"
                self._save(rec)
                return
            state, reason, source, wall_s = outcome
            await self._store_run(rec, state)
            # One step (no await in between): a reader sees pending, or the outcome.
            rec.outcome_pending = False
            rec.state = state
            rec.reason = reason
            rec.outage = f"{span}; outcome from the target's record ({source})"
            if wall_s is not None and rec.started_s is not None:
                rec.ended_s = rec.started_s + wall_s
            log.info("move %s reconciled after an outage: %s (%s)", rec.id, state, source)
            self._save(rec)
        finally:
            self._reconciling.discard(rec.id)

    async def _target_outcome(self, rec: MoveRecord) -> tuple[str, str, str, float | None] | None:
        """``(state, reason, source, wall_s)`` of the move as the target recorded it.

        Waits for the end of a move the target is still running. None when the
        target has no record of the move.
        """
        deadline = time.monotonic() + (rec.duration_s or 0.0) + _RECONCILE_MARGIN_S
        while True:
            status = await self.zenoh.status(rec.target)
            running = (status.get("move") or {}).get("move_id") == rec.id
            if not running:
                break
            if time.monotonic() > deadline:
                raise LsctlTimeoutError(f"move {rec.id!r} still running on {rec.target!r}")
            await asyncio.sleep(_RECONCILE_POLL_S)
        last = status.get("last_move") or {}
        if last.get("move_id") == rec.id:
            wall = last.get("wall_s")
            wall_s = float(wall) if isinstance(wall, (int, float)) else None
            return (
                _terminal(last.get("state")),
                str(last.get("reason") or ""),
                "status last_move",
                wall_s,
            )
        if not rec.run_id:
            return None
        # Not the target's last move (another came after, or it restarted): the run.
        await self._store_run(rec, "failed", analyze=False)
        if not rec.run_stored:
            return None
        found = await asyncio.to_thread(
            _outcome_from_run, str(self.runs.mcap_path(rec.run_id)), rec.id
        )
        if found is None:
            return None
        return (*found, None)

    async def close(self) -> None:
        """Cancel the background collections (at shutdown)."""
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)


def _utc(epoch_s: float | None) -> str:
    """ISO 8601 UTC time of ``epoch_s`` [s] to the millisecond ("?" when unknown)."""
    if epoch_s is None:
        return "?"
    import datetime

    t = datetime.datetime.fromtimestamp(epoch_s, tz=datetime.UTC)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _terminal(state: Any) -> str:
    return str(state) if state in _TERMINAL else "failed"


def _outcome_from_run(path: str, move_id: str) -> tuple[str, str, str] | None:
    """``(state, reason, source)`` of ``move_id`` from its run file, None if it has none.

    The ``move_end`` event of the move, else the run's ``run_end`` metadata
    (complete: the move was done). A run the target recovered after a crash has
    neither.
    """
    from pipelines.io import load_any

    try:
        run = load_any(path)
    except LsctlError as err:
        log.warning("run %s unreadable for reconciliation: %s", path, err)
        return None
    if run.metadata.get("move_id") not in ("", None, move_id):
        return None
    events = run.events
    if "type" in events and "move_id" in events:
        ends = events[(events["type"] == "move_end") & (events["move_id"] == move_id)]
        if len(ends):
            end = ends.iloc[-1]
            reason = end.get("reason")
            return _terminal(end.get("state")), str(reason or ""), "run move_end event"
    if run.metadata.get("move_id") == move_id and run.end.get("complete") == "true":
        return "done", str(run.end.get("reason") or ""), "run run_end metadata"
    return None


def _check_state(stage: str, status: dict[str, Any]) -> None:
    state = status.get("state")
    if state == "FAULT":
        fault = status.get("fault") or {}
        raise StateError(
            f"target {stage!r} is in FAULT ({fault.get('code', '?')}: "
            f"{fault.get('message', '')}); POST /reset first",
            field="target",
        )
    if state != "ACTIVE":
        raise StateError(f"target {stage!r} is {state}, moves need ACTIVE", field="target")
    move = status.get("move")
    if move:
        raise StateError(
            f"target {stage!r} is running move {move.get('move_id')!r}; wait or POST /stop",
            field="target",
        )
