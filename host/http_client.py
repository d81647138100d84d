"""Typed HTTP client of the host's REST API (used by the CLI, the demo and tests).

Every method raises the lsctl error the host answered with (rebuilt from the
``{"detail": {"type", "message", "field"}}`` body), so callers handle
``NotFoundError``, ``StateError``, ``ValidationError``... the same way whether
the error was local or remote. Nothing here imports the server side.

Example
-------
>>> with HostClient("http://127.0.0.1:8000", token) as c:  # doctest: +SKIP
...     c.deploy_file("examples/seed.yaml")
...     move = c.start_move(0.3, shaper="pickplace")
...     done = c.wait_move(move["id"])
...     c.runs_pull(done["run_id"], "runs/")
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import ssl
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import yaml

from common.errors import (
    LsctlError,
    LsctlTimeoutError,
    ValidationError,
    error_from_dict,
)
from common.wire import validate_run_id

__all__ = ["DEFAULT_HOST_URL", "HostClient", "default_token", "tls_context"]

DEFAULT_HOST_URL = "http://127.0.0.1:8000"
_REGISTRY_KINDS = ("controller", "shaper", "plant", "limits")


@functools.cache
def tls_context() -> ssl.SSLContext:
    """The process's one TLS context for HTTP clients (the CA bundle httpx would load).

    httpx builds a context for every client it makes, and loading the CA bundle into
    it costs ~25 ms of CPU (measured on this project's 2-core VM against 0.4 ms for a
    client given this context): each ``httpx.get`` pays it, and so did every poll of a
    stack's start and every CLI client. Pass it as ``verify=``.
    """
    return httpx.create_ssl_context()


def plural(kind: str) -> str:
    """A registry kind's REST path (``host.registry.plural``: ``limits`` stays)."""
    return kind if kind.endswith("s") else f"{kind}s"


def default_token(data_dir: str | Path | None = None) -> str | None:
    """The token a local client uses: ``LSCTL_TOKEN``, else the host's token file.

    The token file is ``<data_dir>/token`` or ``<data_dir>/host/token`` (``lsctl up``),
    ``data_dir`` being ``LSCTL_DATA_DIR``, else the host's default data directory; a
    host started without a configured token writes it.
    """
    token = os.environ.get("LSCTL_TOKEN")
    if token:
        return token
    if data_dir is None:
        data_dir = os.environ.get("LSCTL_DATA_DIR")
    if data_dir is None:
        from host.core.config import default_data_dir

        data_dir = default_data_dir()
    for path in (Path(data_dir) / "token", Path(data_dir) / "host" / "token"):  # host, lsctl up
        try:
            text = path.read_text().strip()
        except OSError:
            continue
        if text:
            return text
    return None


class HostClient:
    """Client of one host.

    Parameters
    ----------
    base_url : str, optional
        ``http://127.0.0.1:8000`` by default (or ``LSCTL_HOST``).
    token : str, optional
        Bearer token for mutating calls (default: :func:`default_token`).
    timeout_s : float
        Timeout of one HTTP request [s].
    """

    def __init__(
        self, base_url: str | None = None, token: str | None = None, timeout_s: float = 30.0
    ) -> None:
        self.base_url = (base_url or os.environ.get("LSCTL_HOST") or DEFAULT_HOST_URL).rstrip("/")
        self.token = token if token is not None else default_token()
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        self._http = httpx.Client(
            base_url=self.base_url, timeout=timeout_s, headers=headers, verify=tls_context()
        )

    def close(self) -> None:
        """Close the connection pool (idempotent)."""
        self._http.close()

    def __enter__(self) -> HostClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ plumbing

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            reply = self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as err:
            raise LsctlTimeoutError(f"{method} {self.base_url}{path}: no answer ({err})") from err
        except httpx.HTTPError as err:
            raise LsctlError(f"cannot reach the host at {self.base_url}: {err}") from err
        if reply.status_code >= 400:
            raise _error(reply)
        return reply

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._request(method, path, **kwargs).json()

    @staticmethod
    def _target(target: str | None) -> dict[str, str]:
        return {"target": target} if target else {}

    # ------------------------------------------------------------------ targets and state

    def health(self) -> dict[str, Any]:
        """``GET /health``."""
        return self._json("GET", "/health")

    def targets(self) -> list[dict[str, Any]]:
        """``GET /targets``: ``[{"id", "online", "state", "reason", ...}]``."""
        return self._json("GET", "/targets")["targets"]

    def wait_online(
        self, target: str | None = None, timeout_s: float = 30.0, poll_s: float = 0.1
    ) -> str:
        """Wait until ``target`` (or exactly one target, if None) is online; its id.

        Raises
        ------
        LsctlTimeoutError
            Not online within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        last = "host not reachable"
        while True:
            try:
                online = [t["id"] for t in self.targets() if t["online"]]
                if target is None and len(online) == 1:
                    return online[0]
                if target is not None and target in online:
                    return target
                last = f"online: {online or 'none'}"
            except LsctlError as err:
                last = err.message
            if time.monotonic() >= deadline:
                raise LsctlTimeoutError(
                    f"target {target or '(any one)'} not online within {timeout_s:g} s ({last})"
                )
            time.sleep(poll_s)

    def status(self, target: str | None = None) -> dict[str, Any]:
        """``GET /status``: the target's status now."""
        return self._json("GET", "/status", params=self._target(target))

    def stop(self, target: str | None = None) -> dict[str, Any]:
        """``POST /stop``: controlled stop of the move in progress."""
        return self._json("POST", "/stop", json=self._target(target))

    def estop(self, target: str | None = None) -> dict[str, Any]:
        """``POST /estop`` (every online target when ``target`` is None)."""
        return self._json("POST", "/estop", json=self._target(target))

    def reset(self, target: str | None = None) -> dict[str, Any]:
        """``POST /reset``: leave FAULT."""
        return self._json("POST", "/reset", json=self._target(target))

    # ------------------------------------------------------------------ registry and deploy

    def upload(self, kind: str, document: str | bytes | dict) -> dict[str, Any]:
        """``POST /<kinds>`` with one YAML text or a dict; ``{"kind", "name", "created"}``."""
        if kind not in _REGISTRY_KINDS:
            raise ValidationError(
                f"kind {kind!r} cannot be uploaded; one of {', '.join(_REGISTRY_KINDS)}",
                field="kind",
            )
        if isinstance(document, dict):
            body = json.dumps(document).encode()
            ctype = "application/json"
        else:
            body = document.encode() if isinstance(document, str) else document
            ctype = "application/yaml"
        return self._json("POST", f"/{plural(kind)}", content=body, headers={"Content-Type": ctype})

    def get_item(self, kind: str, name: str) -> dict[str, Any]:
        """``GET /<kinds>/{name}`` (shapers add impulses and the sensitivity curve)."""
        return self._json("GET", f"/{plural(kind)}/{name}")

    def list_items(self, kind: str) -> list[dict[str, Any]]:
        """``GET /<kinds>``."""
        return self._json("GET", f"/{plural(kind)}")["items"]

    def deploy(
        self,
        target: str | None = None,
        *,
        controller: str | None = None,
        shaper: str | None = None,
        plant: str | None = None,
        limits: str | None = None,
        clear_shaper: bool = False,
    ) -> dict[str, Any]:
        """``POST /deploy`` of registry names; ``{"target", "active"}``."""
        body: dict[str, Any] = {
            k: v
            for k, v in {
                "target": target,
                "controller": controller,
                "shaper": shaper,
                "plant": plant,
                "limits": limits,
            }.items()
            if v is not None
        }
        if clear_shaper:
            body["clear_shaper"] = True
        return self._json("POST", "/deploy", json=body)

    def deploy_file(self, path: str | Path, target: str | None = None) -> dict[str, Any]:
        """Upload every document of a YAML file, then deploy them in one ``POST /deploy``.

        Returns
        -------
        dict
            ``{"uploaded": [{"kind", "name", "created"}], "target", "active"}``.

        Raises
        ------
        ValidationError
            The file is not YAML, holds a kind the registry does not take, or two
            documents of one kind.
        """
        from common.schemas import load_yaml_documents

        text = Path(path).read_text(encoding="utf-8")
        try:
            docs = load_yaml_documents(text)
        except ValidationError as err:
            raise ValidationError(f"{path}: {err.message}", field="file") from err.__cause__
        names: dict[str, str] = {}
        for i, doc in enumerate(docs):
            kind = doc.get("kind") if isinstance(doc, dict) else None
            if kind not in _REGISTRY_KINDS:
                raise ValidationError(
                    f"{path}: document {i} has kind {kind!r}; deploy takes "
                    f"{', '.join(_REGISTRY_KINDS)}",
                    field=f"{i}.kind",
                )
            if kind in names:
                raise ValidationError(f"{path}: more than one {kind} document", field=kind)
            names[kind] = str(doc.get("name"))
        uploaded = [self.upload(str(doc["kind"]), yaml.safe_dump(doc)) for doc in docs]
        result = self.deploy(target, **names)
        return {"uploaded": uploaded, **result}

    # ------------------------------------------------------------------ moves

    def start_move(
        self, position_m: float, *, target: str | None = None, **fields: Any
    ) -> dict[str, Any]:
        """``POST /moves`` -> ``{"id", "state", "run_id"}``.

        Parameters
        ----------
        position_m : float
            Final position [m].
        target : str, optional
        **fields
            Any other MoveRequest field: ``profile``, ``velocity_m_s``, ``accel_m_s2``,
            ``jerk_m_s3``, ``shaper`` (a name, or None for unshaped), ``dwell_s``,
            ``tag``, ``tip_mass_kg``, ``tip_offset_m``, ``chirp``.
        """
        body = {"position_m": position_m, **self._target(target), **fields}
        return self._json("POST", "/moves", json=body)

    def get_move(self, move_id: str) -> dict[str, Any]:
        """``GET /moves/{id}``."""
        return self._json("GET", f"/moves/{move_id}")

    def wait_move(
        self,
        move_id: str,
        timeout_s: float = 120.0,
        poll_s: float = 0.1,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Poll a move until it is done, failed or aborted; return its final record.

        Parameters
        ----------
        progress : callable, optional
            Called with each polled record (for a progress display).

        Raises
        ------
        LsctlTimeoutError
            Still running after ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            rec = self.get_move(move_id)
            if progress is not None:
                progress(rec)
            if rec["state"] in ("done", "failed", "aborted"):
                return rec
            if time.monotonic() >= deadline:
                raise LsctlTimeoutError(
                    f"move {move_id} still {rec['state']} ({rec.get('phase')}) "
                    f"after {timeout_s:g} s"
                )
            time.sleep(poll_s)

    def move(self, position_m: float, *, wait: bool = True, **fields: Any) -> dict[str, Any]:
        """Start a move and (by default) wait for its end; the move record."""
        started = self.start_move(position_m, **fields)
        return self.wait_move(started["id"]) if wait else started

    # ------------------------------------------------------------------ runs

    def runs_list(self, target: str | None = None) -> list[dict[str, Any]]:
        """``GET /runs``: stored runs, newest first (only ``target``'s when given)."""
        return self._json("GET", "/runs", params=self._target(target))["runs"]

    def run(self, run_id: str) -> dict[str, Any]:
        """``GET /runs/{id}``."""
        return self._json("GET", f"/runs/{validate_run_id(run_id)}")

    def runs_pull(self, run_id: str, out_dir: str | Path = ".") -> Path:
        """Download ``GET /runs/{id}/mcap`` to ``out_dir/<run_id>.mcap``, SHA-256 checked.

        Returns
        -------
        Path
            The written file.
        """
        info = self.run(run_id)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        dest = out / f"{run_id}.mcap"
        tmp = dest.with_suffix(".mcap.part")
        digest = hashlib.sha256()
        try:
            with self._http.stream("GET", f"/runs/{run_id}/mcap") as reply:
                if reply.status_code >= 400:
                    reply.read()
                    raise _error(reply)
                with open(tmp, "wb") as f:
                    for chunk in reply.iter_bytes():
                        f.write(chunk)
                        digest.update(chunk)
        except httpx.HTTPError as err:
            tmp.unlink(missing_ok=True)
            raise LsctlError(f"download of run {run_id} failed: {err}") from err
        if digest.hexdigest() != info.get("sha256"):
            tmp.unlink(missing_ok=True)
            raise LsctlError(f"run {run_id}: downloaded SHA-256 does not match the host's")
        os.replace(tmp, dest)
        return dest

    def report_json(self, run_id: str) -> dict[str, Any]:
        """``GET /runs/{id}/report.json`` (NotFoundError until the pipeline made it)."""
        return self._json("GET", f"/runs/{validate_run_id(run_id)}/report.json")

    # ------------------------------------------------------------------ telemetry

    def telemetry(
        self,
        target: str | None = None,
        timeout_s: float | None = None,
        *,
        last_event_id: str | None = None,
        reconnect: bool = False,
    ) -> Iterator[dict[str, Any]]:
        """Yield the events of ``GET /telemetry/stream``: ``{"target", "points", "id"}``.

        ``id`` is the SSE event id (``stage:seq[,...]``); an ``event: gap`` (points the
        host could not deliver) is yielded as ``{"target", "points": [], "gap": {...},
        "id"}``.

        Parameters
        ----------
        timeout_s : float, optional
            Stop after this long [s]; None: until the caller stops iterating.
        last_event_id : str, optional
            Resume after this event id (an earlier event's ``id``): sent as ``Last-Event-ID``.
        reconnect : bool
            When the connection drops, reconnect after the stream's ``retry:`` delay,
            sending the last event id, so nothing still in the host's history is lost.
            A host that cannot be reached at the first attempt is an error all the same.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        state: dict[str, Any] = {"id": last_event_id, "retry_s": 1.0, "connected": False}
        while True:
            try:
                if (yield from self._telemetry_once(target, deadline, state)):
                    return
                err: LsctlError | None = None
            except LsctlError as e:
                if getattr(e, "status_code", 500) < 500:
                    raise
                err = e
            if not reconnect or not state["connected"]:
                if err is not None:
                    raise err
                return
            if deadline is not None and time.monotonic() + state["retry_s"] > deadline:
                return
            time.sleep(state["retry_s"])

    def _telemetry_once(
        self, target: str | None, deadline: float | None, state: dict[str, Any]
    ) -> Iterator[dict[str, Any]]:
        """One connection of :meth:`telemetry`; returns True when the deadline ended it."""
        params = self._target(target)
        headers = {"Last-Event-ID": state["id"]} if state["id"] else {}
        timeout = httpx.Timeout(5.0, read=5.0)
        try:
            with self._http.stream(
                "GET", "/telemetry/stream", params=params, headers=headers, timeout=timeout
            ) as reply:
                if reply.status_code >= 400:
                    reply.read()
                    raise _error(reply)
                state["connected"] = True
                event, data, event_id = "", [], None
                for line in reply.iter_lines():
                    if deadline is not None and time.monotonic() > deadline:
                        return True
                    if line.startswith("event:"):
                        event = line[6:].strip()
                    elif line.startswith("data:"):
                        data.append(line[5:].strip())
                    elif line.startswith("id:"):
                        event_id = line[3:].strip()
                    elif line.startswith("retry:"):
                        with contextlib.suppress(ValueError):
                            state["retry_s"] = int(line[6:].strip()) / 1000.0
                    elif line == "":
                        if event_id is not None:
                            state["id"] = event_id
                        if event == "telemetry" and data:
                            yield {**json.loads("\n".join(data)), "id": state["id"]}
                        elif event == "gap" and data:
                            gap = json.loads("\n".join(data))
                            yield {
                                "target": gap.get("target"),
                                "points": [],
                                "gap": gap,
                                "id": state["id"],
                            }
                        event, data, event_id = "", [], None
        except httpx.HTTPError as err:
            raise LsctlError(f"telemetry stream from {self.base_url} failed: {err}") from err
        return False


def _error(reply: httpx.Response) -> LsctlError:
    try:
        detail = reply.json().get("detail")
    except ValueError:
        detail = None
    if isinstance(detail, dict) and "message" in detail:
        err = error_from_dict(detail)
    elif isinstance(detail, list):  # a FastAPI validation list, should not happen
        err = ValidationError("; ".join(str(d.get("msg")) for d in detail))
    else:
        err = LsctlError(f"HTTP {reply.status_code}: {reply.text[:200]}")
    err.status_code = reply.status_code  # type: ignore[attr-defined]
    return err
