"""The target's Zenoh face: command queryables, telemetry and status, runs, liveliness.

Threads:

- Zenoh's callback threads answer queries. They do the heavy work (JSON and
  schema validation, the stability check, building steppers and profiles) and
  hand the finished objects to the loop through :meth:`Loop.call`, which runs
  them between two ticks; nothing is half-applied.
- One publisher thread (:class:`target.publisher.Publisher`) follows the loop's
  sample ring: telemetry batches, the recorder's feed, status every
  ``status_period_s``.

Key expressions, encodings and codecs come from :mod:`common.wire`; docs/wire.md
is the contract. One queryable on ``lsctl/<id>/cmd/**`` answers every command
query: a verb runs only when the query's key is the concrete
``lsctl/<id>/cmd/<verb>``; a wildcard anywhere in the key, or a key naming no
verb, runs nothing and gets one error reply. The run-file and sim-fault
queryables refuse wildcards the same way. Every query gets exactly one reply from
each queryable it reaches, on a concrete key, and is finalised (``with query``)
as soon as that reply is sent.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError as PydanticValidationError

from common import __version__
from common import runformat as rf
from common.errors import LsctlError, NotFoundError, StateError, ValidationError
from common.pydantic_errors import validation_error
from common.schemas import DeployCommand, MoveCommand, dump_yaml
from common.wire import (
    CMD_VERBS,
    ENCODING_BATCH,
    ENCODING_JSON,
    ENCODING_OCTETS,
    alive_key,
    cmd_key,
    cmd_prefix,
    concrete_key,
    decode_json,
    encode_reply_error,
    encode_reply_ok,
    encode_status,
    host_alive_key,
    is_concrete,
    runs_prefix,
    sim_fault_key,
    status_key,
    telemetry_key,
    validate_run_id,
    verb_from_key,
)
from common.wire_schemas import MAX_CHUNK_BYTES, AckCommand, RunChunkRequest, SimFaultCommand
from common.zenoh_config import zenoh_config as common_zenoh_config
from target.config import TargetConfig
from target.deployment import build_active
from target.lifecycle import State
from target.loop import MoveStart
from target.publisher import Publisher

if TYPE_CHECKING:
    import zenoh

    from target.loop import Active
    from target.protocols import RunRecorder, RunStore, ServiceLoop

__all__ = ["MAX_CHUNK_BYTES", "MAX_COMMAND_BYTES", "TargetService", "make_run_id", "zenoh_config"]

#: Largest command payload accepted [bytes] (the host's default ``max_body_bytes``).
MAX_COMMAND_BYTES = 1 << 20

_TIMING_MAX_AGE_S = 0.1  # timing percentiles in status are recomputed at most this often


def zenoh_config(
    listen: str | None, connect: list[str], lease_ms: int = 1000, base_file: Path | None = None
):
    """A peer-mode Zenoh config with multicast scouting off and explicit endpoints.

    Parameters
    ----------
    listen : str or None
        Endpoint to listen on (``tcp/127.0.0.1:7447``).
    connect : list of str
        Endpoints to connect to (a router or other peers).
    lease_ms : int
        Transport lease [ms]: how soon a hung peer's liveliness token disappears.
    base_file : Path, optional
        Zenoh JSON5 config file to start from (TLS, ``access_control``); the
        settings above are set over it, except ``mode``: the file's (peer unless
        it says ``client``, as on a routed site, ``deploy/zenoh/client.json5``).
    """
    return common_zenoh_config(
        listen=[listen] if listen else [], connect=connect, base_file=base_file, lease_ms=lease_ms
    )


def make_run_id(stage_id: str, move_id: str, now: datetime | None = None) -> str:
    """``<stage>-<UTC yyyymmddThhmmss>-<move_id>``."""
    now = now or datetime.now(UTC)
    return validate_run_id(f"{stage_id}-{now:%Y%m%dT%H%M%S}-{move_id}")


class TargetService:
    """Zenoh queryables, publishers and the liveliness token of one target.

    Parameters
    ----------
    loop : target.protocols.ServiceLoop
        The running loop: a :class:`target.loop.Loop` in this process (driven
        through ``Loop.call`` and its ``mailbox``), or a
        ``target.shm_client.LoopClient`` (``remote``) whose commands cross to the
        loop's process.
    cfg : TargetConfig
        Endpoints, stage id, telemetry and status periods.
    recorder : target.protocols.RunRecorder or None
        Where the samples of each move's run go (None: no recording).
    run_index : target.protocols.RunStore or None
        The runs on disk, served in chunks.
    info : dict, optional
        Extra start-up facts reported in status (real-time policy, recovered runs).
    """

    def __init__(
        self,
        loop: ServiceLoop,
        cfg: TargetConfig,
        recorder: RunRecorder | None = None,
        run_index: RunStore | None = None,
        info: dict | None = None,
    ) -> None:
        self.loop = loop
        # The loop in a process of its own (target.shm_client.LoopClient): its commands
        # are called directly (each crosses to the loop process), and nothing here needs
        # to keep out of the loop's way in time.
        self._remote = bool(getattr(loop, "remote", False))
        self.cfg = cfg
        self.recorder = recorder
        self.run_index = run_index
        self.info = dict(info or {})
        self.stage_id = cfg.stage_id
        self._session: zenoh.Session | None = None
        self._decls: list[Any] = []  # queryables and subscribers: undeclare() each
        self._token: zenoh.LivelinessToken | None = None
        self._status_pub: zenoh.Publisher | None = None
        self._json: zenoh.Encoding | None = None  # of JSON replies (set by open)
        self._octets: zenoh.Encoding | None = None
        self.publisher = Publisher(
            loop, cfg, recorder, self._publish_status, self._publisher_error, self._remote
        )
        self._hosts: set[str] = set()  # hosts whose liveliness token is present
        self._timing: dict | None = None
        self._timing_at = -math.inf
        self._files_yaml: tuple[Active, dict[str, str]] | None = None
        self._verbs = {
            "status": self._cmd_status,
            "deploy": self._cmd_deploy,
            "move": self._cmd_move,
            "stop": self._cmd_stop,
            "estop": self._cmd_estop,
            "reset": self._cmd_reset,
            "runs": self._cmd_runs,
            "ack": self._cmd_ack,
        }

    # ------------------------------------------------------------------ open / close

    def open(self) -> None:
        """Open the session, declare everything, start the publisher thread."""
        import zenoh

        cfg = self.cfg
        self._session = zenoh.open(
            zenoh_config(cfg.listen, cfg.connect, cfg.lease_ms, cfg.zenoh_config)
        )
        s = self._session
        self._json = zenoh.Encoding(ENCODING_JSON)
        self._octets = zenoh.Encoding(ENCODING_OCTETS)
        telemetry_pub = s.declare_publisher(
            telemetry_key(self.stage_id),
            encoding=zenoh.Encoding(ENCODING_BATCH),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._status_pub = s.declare_publisher(status_key(self.stage_id), encoding=self._json)
        if self.recorder is not None:
            # Status at once when a run is closed and listed: a host waiting for the run
            # learns of it then, not at the next period (or its next poll).
            self.recorder.set_on_run_end(self._publish_status)
        self._decls.append(s.declare_queryable(cmd_prefix(self.stage_id), self._on_command))
        self._decls.append(s.declare_queryable(runs_prefix(self.stage_id), self._on_run_chunk))
        if os.environ.get("LSCTL_SIM_FAULTS") == "1" and hasattr(self.loop.driver, "inject_fault"):
            # Test-only: sensor faults of the simulated stage injected from outside.
            self._decls.append(
                s.declare_queryable(sim_fault_key(self.stage_id), self._on_sim_fault)
            )
        self._decls.append(
            s.liveliness().declare_subscriber(host_alive_key("*"), self._on_host, history=True)
        )
        # On the virtual clock the loop hands over each batch itself, on its own thread,
        # so no GIL passes between two busy threads (target.publisher).
        self.publisher.start(telemetry_pub)
        self._token = s.liveliness().declare_token(alive_key(self.stage_id))

    def close(self) -> None:
        """Drain the last samples and events, undeclare, close the session. Idempotent."""
        if self._session is None:
            return
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self.publisher.stop(timeout_s=10.0)
        if self.recorder is not None:
            self.recorder.set_on_run_end(None)
        for decl in self._decls:
            with contextlib.suppress(Exception):  # closing goes on whatever one says
                decl.undeclare()
        self._decls.clear()
        self._session.close()
        self._session = None

    # ------------------------------------------------------------------ queries

    def _on_command(self, query: zenoh.Query) -> None:
        """The command queryable: a verb runs only on its concrete key."""
        with query:  # finalised when the reply is out, whatever still refers to it
            key = str(query.key_expr)
            try:
                verb = verb_from_key(self.stage_id, key)
            except ValidationError as err:
                self._refuse(query, key, err, self._cmd_keys(), f"lsctl/{self.stage_id}/cmd")
                return
            self._reply(query, key, self._run(verb, query, self._verbs[verb]))

    def _on_sim_fault(self, query: zenoh.Query) -> None:
        """Test-only queryable of the simulated stage's sensor faults."""
        with query:
            key = str(query.key_expr)
            own = sim_fault_key(self.stage_id)
            if key != own:
                err = ValidationError(
                    f"key expression {key!r} is not a concrete key: nothing was injected; "
                    f"faults are injected only on {own}",
                    field="key_expr",
                )
                self._refuse(query, key, err, [own])
                return
            self._reply(query, key, self._run("sim_fault", query, self._cmd_sim_fault))

    def _cmd_keys(self) -> list[str]:
        return [cmd_key(self.stage_id, verb) for verb in CMD_VERBS]

    def _run(self, verb: str, query: zenoh.Query, fn: Callable[[dict], dict]) -> bytes:
        """The JSON reply to one command (never raises)."""
        try:
            size = len(query.payload) if query.payload is not None else 0
            if size > MAX_COMMAND_BYTES:
                # Refused before it is copied or parsed: megabytes of it would hold
                # the GIL long enough to make the loop late.
                raise ValidationError(
                    f"{verb} payload of {size} bytes exceeds {MAX_COMMAND_BYTES} bytes",
                    field="payload",
                )
            self._quiet_window()
            raw = query.payload.to_bytes() if query.payload is not None else b""
            data = decode_json(raw) if raw.strip() else {}
            if not isinstance(data, dict):
                raise ValidationError(f"{verb} payload must be a JSON object")
            return encode_reply_ok(fn(data))
        except LsctlError as err:
            return encode_reply_error(err)
        except Exception as err:  # a bug answers as an error, never as silence
            return encode_reply_error(
                LsctlError(f"internal error in {verb}: {type(err).__name__}: {err}")
            )

    def _reply(
        self, query: zenoh.Query, key: str, payload: bytes, encoding: zenoh.Encoding | None = None
    ) -> None:
        """One reply on ``key``; a reply Zenoh refuses becomes an error reply."""
        try:
            query.reply(key, payload, encoding=encoding or self._json)
        except Exception as err:
            self._reply_err(query, LsctlError(f"reply on {key!r} failed: {err}"))

    def _refuse(
        self, query: zenoh.Query, key: str, err: LsctlError, own_keys: list[str], prefix: str = ""
    ) -> None:
        """One error reply to a query that runs nothing, on a concrete key it matches.

        The key is the first of ``own_keys`` (the queryable's concrete keys) the query
        matches, else a concrete key under ``prefix`` (the queryable is ``prefix/**``)
        that it matches, else :func:`common.wire.concrete_key` of the query's key:
        never the wildcard, so a caller's consolidation keeps one reply per queryable.
        """
        import zenoh

        candidates = list(own_keys)
        if prefix:
            chunks = key.split("/")
            depth = prefix.count("/") + 1
            candidates += [f"{prefix}/_", f"{prefix}/{concrete_key(chunks[-1])}"]
            if len(chunks) > depth:
                candidates.append(f"{prefix}/{concrete_key('/'.join(chunks[depth:]))}")
            candidates.append(prefix)
        try:
            asked = zenoh.KeyExpr(key)
            reply_key = next(
                (k for k in candidates if asked.intersects(zenoh.KeyExpr(k))), concrete_key(key)
            )
        except Exception:  # never silence: an error reply without a key, then
            self._reply_err(query, err)
            return
        self._reply(query, reply_key, encode_reply_error(err))

    def status(self) -> dict:
        """The status object: the loop's snapshot plus recorder, telemetry and start-up facts."""
        now = time.monotonic()
        if now - self._timing_at >= _TIMING_MAX_AGE_S:
            self._timing_at = now
            self._timing = self.loop.stats.summary()
        st = self.loop.status(self._timing)
        rec = self.recorder.status() if self.recorder is not None else {}
        st["recorder"] = rec
        # True until the last run's file is closed and listed (a host waits for it).
        st["run_busy"] = bool(
            self.loop.recording
            or self.publisher.busy()
            or not self.loop.events.empty()
            or rec.get("writing")
            or rec.get("queue_depth")
        )
        pub = self.publisher
        st["telemetry"] = {
            "published": pub.published,
            "lost": pub.lost + getattr(self.loop, "lost", 0),
            "batches": pub.batches,
        }
        st["events"] = list(pub.recent_events)
        st["hosts"] = sorted(self._hosts)
        st["clock"] = {"t0_monotonic_s": getattr(self.loop.clock, "t0_monotonic_s", None)}
        st.update(self.info)
        return st  # non-finite floats go out as null (common.wire.encode_json_lenient)

    def _cmd_status(self, data: dict) -> dict:
        return self.status()

    def _cmd_deploy(self, data: dict) -> dict:
        try:
            cmd = DeployCommand.model_validate(data)
        except PydanticValidationError as err:
            raise validation_error(err, "deploy") from err
        loop = self.loop
        if loop.move is not None:
            raise StateError("deploy refused: a move is in progress", field="state")
        active = build_active(loop.active, cmd, loop.rate_hz)
        result = self._on_loop("apply_active", active)
        self._active_yaml(active)  # now, so that the next move does not wait for it
        return result

    def _active_yaml(self, active: Active) -> dict[str, str]:
        """The YAML of ``active``'s files for run metadata, dumped once per deployment.

        Dumping four files takes ~1.5 ms; a move waits for none of it.
        """
        cached = self._files_yaml
        if cached is None or cached[0] is not active:
            files = {
                "plant": dump_yaml(active.plant_file),
                "controller": dump_yaml(active.controller_file),
                "shaper": dump_yaml(active.shaper_file) if active.shaper_file is not None else "",
                "limits": dump_yaml(active.limits_file),
            }
            cached = self._files_yaml = (active, files)
        return cached[1]

    def _cmd_move(self, data: dict) -> dict:
        from common.profiles import make_profile

        try:
            cmd = MoveCommand.model_validate(data)
        except PydanticValidationError as err:
            raise validation_error(err, "move") from err
        loop = self.loop
        state = loop.lifecycle.state
        if state is not State.ACTIVE:
            reason = loop.lifecycle.fault or {}
            raise StateError(
                f"move refused in state {state.value}"
                + (
                    f" ({reason.get('code')}: {reason.get('message')}); reset first"
                    if reason
                    else ""
                ),
                field="state",
            )
        if loop.move is not None:
            raise StateError("move refused: a move is in progress", field="state")
        active = loop.active
        deployed = active.shaper_file.name if active.shaper_file is not None else None
        if cmd.shaper is not None and cmd.shaper != deployed:
            raise NotFoundError(
                f"shaper {cmd.shaper!r} is not deployed on {self.stage_id} "
                f"(deployed: {deployed!r}); deploy it first or send shaper null",
                field="shaper",
            )
        generation = loop.hold_generation
        start_m = loop.hold_m
        profile = make_profile(cmd, start_m, active.limits_file)
        run_id = make_run_id(self.stage_id, cmd.move_id)
        if self.run_index is not None and self._run_exists(run_id):
            # Never write over another run: the same move id within the same second.
            raise StateError(
                f"run {run_id!r} exists already: move id {cmd.move_id!r} was used within "
                "the same second; send a new move id",
                field="move_id",
            )
        prepared = None
        if cmd.tip_mass_kg is not None or cmd.tip_offset_m is not None:
            # Validated and discretised here, so the loop's thread only swaps it in.
            prepared = loop.driver.prepare_run(
                tip_mass_kg=cmd.tip_mass_kg, tip_offset_m=cmd.tip_offset_m
            )
        tip = (
            cmd.tip_mass_kg
            if cmd.tip_mass_kg is not None
            else getattr(loop.driver, "tip_mass_kg", None)
        )
        files = self._active_yaml(active)
        metadata = {
            "run_id": run_id,
            "stage_id": self.stage_id,
            "move_id": cmd.move_id,
            "tag": cmd.tag,
            "sample_rate_hz": repr(loop.rate_hz),
            "software_version": __version__,
            "tip_mass_kg": "" if tip is None else repr(float(tip)),
            "plant": files["plant"],
            "controller": files["controller"],
            "shaper": files["shaper"] if cmd.shaper is not None else "",
            "limits": files["limits"],
            "move": cmd.model_dump_json(),
            "driver": self.cfg.driver,
            "virtual_clock": "true" if loop.virtual else "false",
        }
        ms = MoveStart(
            cmd=cmd,
            run_id=run_id,
            profile=profile,
            start_m=start_m,
            metadata=metadata,
            hold_generation=generation,
            host_alive=cmd.host_id is None or cmd.host_id in self._hosts,
            prepared_run=prepared,
        )
        return self._on_loop("start_move", ms)

    def _run_exists(self, run_id: str) -> bool:
        """Whether any file of run ``run_id`` is on disk (three stats, no directory scan)."""
        run_dir = self.run_index.run_dir
        return any(
            (run_dir / f"{run_id}{suffix}").exists()
            for suffix in (rf.RUN_SUFFIX, rf.PART_SUFFIX, rf.INDEX_SUFFIX)
        )

    def _on_loop(self, name: str, *args: Any, timeout_s: float = 5.0) -> Any:
        """Run the loop's command ``name(*args)`` between two ticks and return its result:
        through :meth:`Loop.call`, or in the loop process (``LoopClient``)."""
        loop = self.loop
        if self._remote:
            return getattr(loop, name)(*args)
        return loop.call(lambda: getattr(loop, name)(*args), timeout_s=timeout_s)

    def _cmd_stop(self, data: dict) -> dict:
        return self._on_loop("stop_move")

    def _cmd_estop(self, data: dict) -> dict:
        try:
            return self._on_loop("estop", timeout_s=0.5)
        except LsctlError:
            # The loop did not answer: cut the amplifier from here, then report.
            self.loop.driver.disable()
            raise

    def _cmd_reset(self, data: dict) -> dict:
        return self._on_loop("reset")

    def _cmd_runs(self, data: dict) -> dict:
        if self.run_index is None:
            return {"runs": []}
        runs = self.run_index.list()
        failed = self.recorder.failed_runs() if self.recorder is not None else {}
        for entry in runs:
            # A write that failed on a full disk left a .part without its index entry:
            # say why it is incomplete (not "being written"), so nobody waits for it.
            if not entry["complete"] and entry["run_id"] in failed:
                entry["reason"] = failed[entry["run_id"]]
        return {"runs": runs}

    def _cmd_sim_fault(self, data: dict) -> dict:
        try:
            cmd = SimFaultCommand.model_validate(data)
        except PydanticValidationError as err:
            raise validation_error(err, "sim fault") from err
        driver = self.loop.driver
        # Between two ticks, on the loop's thread, as any command.
        if self._remote:  # the loop process answers with its time at the injection
            t_s = driver.inject_fault(cmd.kind, counts=cmd.counts)["t_s"]
            return {"injected": cmd.kind, "counts": cmd.counts, "t_s": t_s}
        loop = self.loop

        def inject() -> float:
            driver.inject_fault(cmd.kind, counts=cmd.counts)
            # The tick the fault follows, read on the loop's thread: a status read
            # after the call returns may already see a later tick.
            return loop.t_s

        t_s = loop.call(inject)
        return {"injected": cmd.kind, "counts": cmd.counts, "t_s": t_s}

    def _cmd_ack(self, data: dict) -> dict:
        try:
            cmd = AckCommand.model_validate(data)
        except PydanticValidationError as err:
            raise validation_error(err, "ack") from err
        run_id = validate_run_id(cmd.run_id)
        if self.run_index is None:
            raise NotFoundError(f"run {run_id!r} not found: this target records nothing")
        self.run_index.ack(run_id)
        return {"run_id": run_id, "deleted": True}

    def _on_run_chunk(self, query: zenoh.Query) -> None:
        """The run-file queryable: bytes of one complete run on its concrete key."""
        with query:
            key = str(query.key_expr)
            prefix = runs_prefix(self.stage_id).removesuffix("**")
            if not is_concrete(key):
                err = ValidationError(
                    f"key expression {key!r} is not a concrete key: nothing was read; "
                    f"run files are served on {prefix}<run_id>, one run id of cmd/runs",
                    field="key_expr",
                )
                self._refuse(query, key, err, [], prefix.removesuffix("/"))
                return
            # A refused chunk of a concrete key is a Zenoh error reply (ReplyError) with
            # the JSON error: both kinds of error are told from data by their encoding.
            try:
                data = self._run_chunk(query, key.removeprefix(prefix))
            except LsctlError as err:
                self._reply_err(query, err)
            except (TypeError, ValueError, ArithmeticError, OSError) as err:
                self._reply_err(query, ValidationError(f"run chunk: {err}"))
            except Exception as err:  # a bug answers as an error, never as silence
                self._reply_err(
                    query, LsctlError(f"internal error in run chunk: {type(err).__name__}")
                )
            else:
                self._reply(query, key, data, self._octets)

    def _reply_err(self, query: zenoh.Query, err: LsctlError) -> None:
        with contextlib.suppress(Exception):  # the query ends with the block all the same
            query.reply_err(encode_reply_error(err), encoding=self._json)

    def _run_chunk(self, query: zenoh.Query, run_id: str) -> bytes:
        run_id = validate_run_id(run_id)  # one key chunk: no '/' in it
        if query.payload is not None and len(query.payload) > 4096:
            raise ValidationError("run chunk payload over 4096 bytes", field="payload")
        raw = query.payload.to_bytes() if query.payload is not None else b""
        req = decode_json(raw) if raw.strip() else {}
        if not isinstance(req, dict):
            raise ValidationError("run chunk payload must be a JSON object", field="payload")
        try:
            chunk = RunChunkRequest.model_validate(req)
        except PydanticValidationError as err:
            raise validation_error(err, "run chunk") from err
        if self.run_index is None:
            raise NotFoundError(f"run {run_id!r} not found", field="run_id")
        return self.run_index.read_chunk(run_id, chunk.offset, chunk.length)

    def _on_host(self, sample: zenoh.Sample) -> None:
        import zenoh

        parts = str(sample.key_expr).split("/")
        if len(parts) < 3:
            return
        host_id = parts[1]
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive:
            self._hosts.add(host_id)
        else:
            self._hosts.discard(host_id)
        if self._remote:
            self.loop.host_presence(host_id, alive)
            return
        self.loop.mailbox.put(
            (lambda: self.loop.host_presence(host_id, alive), queue.SimpleQueue())
        )

    # ------------------------------------------------------------------ timing and status

    def _quiet_window(self) -> None:
        """Real time: if the loop is about to spin towards its next deadline, wait until
        just after that tick (< 0.4 ms), so a query's Python work does not make it late."""
        t0 = getattr(self.loop.clock, "t0_monotonic_s", None)
        if self.loop.virtual or not t0 or self._remote:
            return
        tick_s = self.loop.period_s
        now = time.monotonic()
        phase = ((now - t0) / tick_s) % 1.0
        if phase > 0.7:
            time.sleep((1.3 - phase) * tick_s)

    def _publish_status(self) -> None:
        """Publish status now (any thread; never raises)."""
        pub = self._status_pub
        if pub is None:
            return
        try:
            pub.put(encode_status(self.status()))
        except Exception as err:
            self.info["publisher_error"] = f"{type(err).__name__}: {err}"

    def _publisher_error(self, message: str) -> None:
        """The publisher thread's last error, reported in status (``publisher_error``)."""
        self.info["publisher_error"] = message
