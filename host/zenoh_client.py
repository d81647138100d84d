"""The host's Zenoh side: session, target discovery, status, telemetry, commands.

Threading model: Zenoh runs callbacks on its own threads. They do nothing but
hand the raw sample to the asyncio loop with ``loop.call_soon_threadsafe`` (status,
liveliness, query replies) or drop it into a Zenoh ring channel drained by one
worker thread (telemetry, which arrives at ~50 batches/s per target; in bursts every
0.2 s while no stream client waits for it). A query's
reply callbacks run on Zenoh's network thread itself (``indirect=False``): a
Python thread started per query would cost the loop more than the query. Every
state this module keeps (the target table, pending queries) is touched only on
the event loop's thread, so it needs no locks. No Zenoh call here blocks the
loop: opening and closing the session run in a worker thread; ``session.get``
with a callback handler only enqueues the query.

Encodings (docs/wire.md): status and command replies must be ``application/json``
(the status publication is the ``cmd/status`` reply envelope), telemetry
``application/x-lsctl-batch;v=1``; anything else is dropped and logged once per
stage and encoding. A reply labelled JSON to a run-file query is the target's
error reply and is raised as its lsctl error.

Presence: a target is online while its liveliness token ``lsctl/<id>/alive``
exists and, once it has published status, while that status is younger than
``offline_after_s`` (a SIGSTOPped target keeps its token until the lease runs
out; the status silence is seen sooner).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import wire
from common.errors import (
    LsctlError,
    LsctlTimeoutError,
    NotFoundError,
    StateError,
    ValidationError,
)
from common.zenoh_config import zenoh_config
from host import trace

__all__ = ["TargetInfo", "ZenohClient", "session_config"]

log = logging.getLogger("lsctl.host.zenoh")

#: Lease of the host's links [ms]: a hung host is seen by the target within ~1 s.
LEASE_MS = 1000


def session_config(endpoints: list[str], base_file: str | Path | None = None) -> Any:
    """Zenoh config of the host: peer, no multicast scouting, connect with retry.

    Parameters
    ----------
    endpoints : list of str
        Endpoints to connect to (``tcp/127.0.0.1:7447``): targets or a router.
    base_file : path, optional
        Zenoh JSON5 config file to start from (TLS certificates, access control);
        the settings above are set over it, except ``mode``: the file's (peer
        unless it says ``client``, as on a routed site).
    """
    # Keep retrying forever, so a host started before its target finds it, and finds
    # it again after a restart.
    return zenoh_config(
        listen=[],
        connect=endpoints,
        base_file=base_file,
        gossip=True,
        lease_ms=LEASE_MS,
        retry_connect=True,
    )


@dataclass
class TargetInfo:
    """What the host knows of one target (touched on the event loop only)."""

    stage_id: str
    alive: bool = False
    online: bool = False
    changed_s: float = 0.0  # wall clock of the last online/offline change [s]
    reason: str = ""  # why it is offline
    status: dict[str, Any] | None = None
    status_rx_s: float | None = None  # monotonic time the last status arrived [s]

    def summary(self) -> dict[str, Any]:
        """JSON form for ``GET /targets``."""
        st = self.status or {}
        age = None if self.status_rx_s is None else time.monotonic() - self.status_rx_s
        return {
            "id": self.stage_id,
            "online": self.online,
            "since_s": self.changed_s,
            "reason": self.reason,
            "state": st.get("state"),
            "position_m": st.get("position_m"),
            "active": st.get("active") or {},
            "status_age_s": age,
        }


@dataclass
class _Pending:
    future: asyncio.Future
    chunks: list[tuple[bytes, str]] = field(default_factory=list)  # (payload, encoding)
    error: bytes | None = None


Listener = Callable[[str, Any], None]


#: How long a query that reached no queryable is retried before the target counts
#: as unreachable [s] (well inside the 2 s in which an outage must show).
UNREACHABLE_GRACE_S = 0.5

#: With no listener waiting for telemetry points, the worker drains its channel this
#: often [s] (:meth:`ZenohClient.set_telemetry_demand`) instead of waking per batch.
TELEMETRY_IDLE_DRAIN_S = 0.2

#: Telemetry batches the subscriber's ring channel holds (all stages): 1.5 s of 16
#: stages at 50 batches/s, so a drain every 0.2 s never loses one.
TELEMETRY_CHANNEL_BATCHES = 1200

#: How long a withdrawn liveliness token may take to come back before the target
#: counts as offline [s] (a SIGKILLed target still shows offline within ~0.3 s).
LIVELINESS_GRACE_S = 0.25


class ZenohClient:
    """One Zenoh session of the host and the target table built from it.

    Parameters
    ----------
    endpoints : list of str
        Zenoh endpoints to connect to.
    host_id : str
        Id of this host's liveliness token ``lsctl-host/<host_id>/alive``.
    offline_after_s : float
        A target whose status is older than this [s] is shown offline.
    command_timeout_s : float
        Default timeout of a command query [s].
    zenoh_config : path, optional
        Zenoh JSON5 config file the session starts from (TLS, access control).
    """

    def __init__(
        self,
        endpoints: list[str],
        host_id: str,
        *,
        offline_after_s: float = 1.5,
        command_timeout_s: float = 5.0,
        zenoh_config: str | Path | None = None,
    ) -> None:
        self.endpoints = list(endpoints)
        self.zenoh_config = zenoh_config
        self.host_id = wire.validate_stage_id(host_id)
        self.offline_after_s = float(offline_after_s)
        self.command_timeout_s = float(command_timeout_s)
        self.targets: dict[str, TargetInfo] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: Any = None
        self._decls: list[Any] = []
        self._worker: threading.Thread | None = None
        self._watch_task: asyncio.Task | None = None
        self._status_inflight: dict[str, asyncio.Future] = {}
        self._telemetry_wanted: Callable[[], bool] = lambda: True
        self._telemetry_wake = threading.Event()
        self._warned: set[tuple[str, str]] = set()  # (key, encoding) already logged
        self._listeners: dict[str, list[Listener]] = {
            "status": [],
            "online": [],
            "offline": [],
            "telemetry": [],
        }

    # ------------------------------------------------------------------ lifecycle

    def set_telemetry_demand(self, wanted: Callable[[], bool]) -> Callable[[], None]:
        """Tell the telemetry worker when its listeners wait for points.

        ``wanted()`` (called on the worker thread, must not block) False: the worker
        drains batches in bursts every :data:`TELEMETRY_IDLE_DRAIN_S`; True: it hands
        each over as it arrives (the default, for any listener). Returns the function
        to call (from any thread) when ``wanted()`` turns True, so the batches waiting
        go out at once.
        """
        self._telemetry_wanted = wanted
        return self._telemetry_wake.set

    @property
    def telemetry_thread_id(self) -> int | None:
        """Native id of the telemetry worker thread (None before :meth:`start`)."""
        return None if self._worker is None else self._worker.native_id

    @property
    def is_open(self) -> bool:
        """True while the session is open."""
        return self._session is not None

    def subscribe(self, event: str, fn: Listener) -> None:
        """Call ``fn(stage_id, data)`` on the event loop for ``event``.

        Events: ``status`` (data: status dict), ``online`` / ``offline`` (data:
        reason str), ``telemetry`` (data: SAMPLE_DTYPE array, whole batch; runs on
        the telemetry worker thread, not the loop).
        """
        self._listeners[event].append(fn)

    async def start(self) -> None:
        """Open the session (in a worker thread) and declare token and subscribers."""
        import zenoh

        self._loop = asyncio.get_running_loop()
        cfg = session_config(self.endpoints, self.zenoh_config)
        self._session = await asyncio.to_thread(zenoh.open, cfg)
        await asyncio.to_thread(self._declare)
        self._watch_task = asyncio.create_task(self._watch(), name="lsctl-target-watch")

    def _declare(self) -> None:
        import zenoh

        s = self._session
        live = s.liveliness()
        self._decls.append(live.declare_token(wire.host_alive_key(self.host_id)))
        self._decls.append(
            live.declare_subscriber(wire.alive_key("*"), self._on_alive, history=True)
        )
        self._decls.append(s.declare_subscriber("lsctl/*/status", self._on_status))
        tele = s.declare_subscriber(
            "lsctl/*/telemetry", zenoh.handlers.RingChannel(TELEMETRY_CHANNEL_BATCHES)
        )
        self._decls.append(tele)
        self._worker = threading.Thread(
            target=self._telemetry_worker, args=(tele,), name="lsctl-telemetry", daemon=True
        )
        self._worker.start()

    async def stop(self) -> None:
        """Close the session (in a worker thread); idempotent."""
        if self._watch_task is not None:
            self._watch_task.cancel()
            self._watch_task = None
        session, self._session = self._session, None
        if session is None:
            return
        await asyncio.to_thread(session.close)  # also ends the telemetry worker's recv()
        self._telemetry_wake.set()  # and its wait between two drains
        if self._worker is not None:
            await asyncio.to_thread(self._worker.join, 2.0)
        self._decls.clear()

    # ------------------------------------------------------------------ callbacks (zenoh threads)

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(fn, *args)

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._post(self._alive_changed, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_status(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if self._encoding_ok(key, sample.encoding, wire.ENCODING_JSON):
            self._post(self._status_received, key, sample.payload.to_bytes())

    def _encoding_ok(self, key: str, encoding: Any, expected: str) -> bool:
        """Whether a sample is labelled ``expected``; else it is logged (once) and dropped."""
        got = str(encoding)
        if got == expected:
            return True
        stage = key.split("/")[1] if key.count("/") >= 2 else key
        if (stage, got) not in self._warned:  # set.add is atomic: any thread may call this
            self._warned.add((stage, got))
            log.warning("dropped samples on %s: encoding %r, expected %r", key, got, expected)
        return False

    def _telemetry_worker(self, sub: Any) -> None:
        """Hand every telemetry batch to the listeners, until the session closes.

        While :meth:`set_telemetry_demand`'s predicate says nobody waits for the
        points, the channel is drained every :data:`TELEMETRY_IDLE_DRAIN_S` instead of
        waking for each batch: the same batches in the same order, in bursts. Measured
        on an idle host (load 6-9), a batch cost this thread ~300 us of CPU when it
        woke for it alone, caches cold, against a few tens in a burst.
        """
        stages: dict[str, str] = {}  # key expression -> its stage id, validated once
        while self._session is not None:
            if not self._telemetry_wanted():
                self._telemetry_wake.wait(TELEMETRY_IDLE_DRAIN_S)
                self._telemetry_wake.clear()
                try:
                    while (sample := sub.try_recv()) is not None:
                        self._telemetry_sample(sample, stages)
                except Exception:  # the session closed
                    return
                continue
            try:
                sample = sub.recv()
            except Exception:  # the session closed: the channel is empty and closed
                return
            self._telemetry_sample(sample, stages)

    def _telemetry_sample(self, sample: Any, stages: dict[str, str]) -> None:
        key = str(sample.key_expr)
        if not self._encoding_ok(key, sample.encoding, wire.ENCODING_BATCH):
            return
        t0 = time.monotonic() if trace.ENABLED else 0.0
        try:
            stage = stages.get(key)
            if stage is None:
                stage = stages[key] = wire.stage_id_from_key(key)
            batch = wire.decode_batch(sample.payload.to_bytes())
        except ValidationError as err:
            log.warning("dropped a telemetry batch: %s", err)
            return
        for fn in self._listeners["telemetry"]:
            try:
                fn(stage, batch)
            except Exception:  # a listener bug must not end the worker
                log.exception("telemetry listener failed")
        if trace.ENABLED:
            trace.mark("telemetry", dt_ms=(time.monotonic() - t0) * 1e3, n=len(batch))

    # ------------------------------------------------------------------ target table (loop thread)

    def _target(self, stage: str) -> TargetInfo:
        info = self.targets.get(stage)
        if info is None:
            info = self.targets[stage] = TargetInfo(stage_id=stage, changed_s=time.time())
        return info

    def _alive_changed(self, key: str, alive: bool) -> None:
        try:
            stage = wire.stage_id_from_key(key)
        except ValidationError:
            return
        info = self._target(stage)
        info.alive = alive
        if alive:
            info.status_rx_s = None
            self._set_online(info, True, "")
        else:
            # A token withdrawn and declared again within milliseconds (a link being
            # re-established) is not an outage; a killed target stays gone.
            asyncio.get_running_loop().call_later(LIVELINESS_GRACE_S, self._alive_lost, info)

    def _alive_lost(self, info: TargetInfo) -> None:
        if not info.alive:
            self._set_online(info, False, "liveliness token lost (target exited or unreachable)")

    def _status_received(self, key: str, payload: bytes) -> None:
        try:
            stage = wire.stage_id_from_key(key)
            status = wire.decode_status(payload)  # the cmd/status reply envelope
        except LsctlError:
            return
        if not isinstance(status, dict):
            return
        info = self._target(stage)
        info.status = status
        info.status_rx_s = time.monotonic()
        if info.alive and not info.online:
            self._set_online(info, True, "")
        self._emit("status", stage, status)

    def _set_online(self, info: TargetInfo, online: bool, reason: str) -> None:
        if info.online == online:
            return
        info.online = online
        info.reason = reason
        info.changed_s = time.time()
        log.info("target %s %s %s", info.stage_id, "online" if online else "offline", reason)
        self._emit("online" if online else "offline", info.stage_id, reason)

    def _emit(self, event: str, stage: str, data: Any) -> None:
        for fn in self._listeners[event]:
            try:
                fn(stage, data)
            except Exception:
                log.exception("%s listener failed", event)

    async def _watch(self) -> None:
        period_s = min(0.2, self.offline_after_s / 4)
        while True:
            await asyncio.sleep(period_s)
            now = time.monotonic()
            for info in list(self.targets.values()):
                if info.online and info.status_rx_s is not None:
                    age = now - info.status_rx_s
                    if age > self.offline_after_s:
                        self._set_online(
                            info, False, f"no status for {age:.1f} s (target hung or cut off)"
                        )

    # ------------------------------------------------------------------ queries

    def resolve(self, target: str | None) -> str:
        """The stage id a request means; ``None`` = the only online target.

        Raises
        ------
        NotFoundError
            ``target`` names no known target.
        StateError
            The target is offline, or no target (or more than one) is online.
        """
        if target is None:
            online = sorted(s for s, t in self.targets.items() if t.online)
            if len(online) == 1:
                return online[0]
            if not online:
                known = "; ".join(
                    f"{s} offline: {t.reason}" for s, t in sorted(self.targets.items())
                )
                raise StateError(
                    "no target is online"
                    + (f" ({known})" if known else "; start one (lsctl target)"),
                    field="target",
                )
            raise ValidationError(
                f"field 'target' is required: {len(online)} targets are online "
                f"({', '.join(online)})",
                field="target",
            )
        wire.validate_stage_id(target)
        info = self.targets.get(target)
        if info is None:
            known = ", ".join(sorted(self.targets)) or "none"
            raise NotFoundError(f"target {target!r} is unknown (known: {known})", field="target")
        if not info.online:
            raise StateError(f"target {target!r} is offline: {info.reason}", field="target")
        return target

    async def status(self, stage: str) -> dict:
        """``cmd/status`` of ``stage``, one query in flight per stage.

        Requests that arrive while a status query is on its way share its reply (at
        most one round trip old), so many clients polling ``GET /status`` cost the
        target one query per round trip, not one each. Do not mutate the result.
        """
        future = self._status_inflight.get(stage)
        if future is None:
            future = asyncio.ensure_future(self.command(stage, "status", {}))
            self._status_inflight[stage] = future
            future.add_done_callback(lambda _f: self._status_inflight.pop(stage, None))
        return await asyncio.shield(future)

    async def command(
        self, stage: str, verb: str, payload: dict | None = None, timeout_s: float | None = None
    ) -> dict:
        """Send ``cmd/<verb>`` to a target and return its result.

        Raises
        ------
        LsctlError
            The target's error reply, rebuilt as its lsctl class.
        LsctlTimeoutError
            No reply within ``timeout_s``.
        StateError
            No target answered (it is not there).
        """
        key = wire.cmd_key(stage, verb)
        raw, encoding = await self._query(key, wire.encode_json(payload or {}), timeout_s)
        if encoding != wire.ENCODING_JSON:
            raise ValidationError(
                f"reply on {key} has encoding {encoding!r}, expected {wire.ENCODING_JSON!r}",
                field="encoding",
            )
        return wire.decode_reply(raw)

    async def query(self, key: str, payload: bytes, timeout_s: float | None = None) -> bytes:
        """One Zenoh query resolved into bytes without blocking the loop.

        A reply labelled ``application/json`` that is an error envelope is raised as
        the target's lsctl error (a run-file query's data is ``application/octet-stream``).
        """
        raw, encoding = await self._query(key, payload, timeout_s)
        if encoding == wire.ENCODING_JSON and raw[:1] == b"{":
            try:
                data = wire.decode_json(raw)
            except ValidationError:
                data = None
            if isinstance(data, dict) and data.get("ok") is False:
                wire.decode_reply(raw)  # raises the target's error
        return raw

    async def _query(self, key: str, payload: bytes, timeout_s: float | None) -> tuple[bytes, str]:
        """``(payload, encoding)`` of the first reply to one query.

        A query that no queryable took (the target never saw it) is sent again for up
        to :data:`UNREACHABLE_GRACE_S`: routes are re-announced when a link is
        re-established, and a command sent in that moment must not fail.
        """
        deadline = time.monotonic() + UNREACHABLE_GRACE_S
        while True:
            try:
                return await self._query_once(key, payload, timeout_s)
            except StateError:
                if time.monotonic() >= deadline or self._session is None:
                    raise
                await asyncio.sleep(0.05)

    async def _query_once(
        self, key: str, payload: bytes, timeout_s: float | None
    ) -> tuple[bytes, str]:
        import zenoh

        session = self._session
        if session is None:
            raise StateError("the host's Zenoh session is not open")
        timeout_s = self.command_timeout_s if timeout_s is None else float(timeout_s)
        loop = asyncio.get_running_loop()
        pending = _Pending(loop.create_future())

        def on_reply(reply: Any) -> None:  # zenoh thread
            trace.mark("query_reply", key=key)
            if reply.ok is not None:
                pending.chunks.append((reply.ok.payload.to_bytes(), str(reply.ok.encoding)))
            else:
                pending.error = reply.err.payload.to_bytes()

        started_s = time.monotonic()

        def on_done() -> None:  # zenoh thread: all replies in (or timed out)
            waited_s = time.monotonic() - started_s
            self._post(_resolve, pending, key, waited_s >= 0.9 * timeout_s, timeout_s)

        trace.mark("query_sent", key=key)
        session.get(
            key,
            # Run on Zenoh's own thread (indirect=False): the default starts a Python
            # thread per handler, i.e. per query, on the event loop's thread (0.6 ms
            # median, up to 2 ms on this machine, in every command's path). Both
            # callbacks only copy bytes and post to the loop; they never block.
            zenoh.handlers.Callback(on_reply, on_done, indirect=False),
            payload=payload,
            encoding=zenoh.Encoding(wire.ENCODING_JSON),
            timeout=timeout_s,
            target=zenoh.QueryTarget.BEST_MATCHING,
        )
        try:
            return await asyncio.wait_for(pending.future, timeout_s + 1.0)
        except TimeoutError as err:
            raise LsctlTimeoutError(f"no reply on {key} within {timeout_s:g} s") from err


def _resolve(pending: _Pending, key: str, timed_out: bool, timeout_s: float) -> None:
    trace.mark("query_resolved", key=key)
    if pending.future.done():
        return
    if pending.chunks:
        pending.future.set_result(pending.chunks[0])
    elif pending.error is not None:
        text = pending.error.decode("utf-8", "replace")
        try:
            data = wire.decode_json(pending.error)
        except ValidationError:
            data = None
        if isinstance(data, dict) and "ok" in data:  # the target's error reply
            try:
                wire.decode_reply(pending.error)
            except LsctlError as err:
                pending.future.set_exception(err)
                return
        if timed_out or text.strip().lower() == "timeout":
            pending.future.set_exception(
                LsctlTimeoutError(f"no reply on {key} within {timeout_s:g} s", field="target")
            )
        else:
            pending.future.set_exception(LsctlError(f"error reply on {key}: {text[:200]}"))
    elif timed_out:  # a queryable took the query and did not answer in time
        pending.future.set_exception(
            LsctlTimeoutError(f"no reply on {key} within {timeout_s:g} s", field="target")
        )
    else:  # nothing answers on this key: the target is gone
        pending.future.set_exception(
            StateError(f"no reply on {key}: the target is not reachable", field="target")
        )
