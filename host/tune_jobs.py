"""Tune jobs: ``host.tune.tune`` run by the host itself, in a worker thread.

``POST /tune`` makes a :class:`TuneJob` and starts it; the job calls
``tune(HostClient(<this host>), TuneConfig(...), progress)`` exactly as ``lsctl
tune`` does (so every step goes through the REST API), keeps each progress line
with its time, and at the end the result table (``TuneResult.table()``) or the
error. Its report directory is ``<data_dir>/tune/<job_id>/``. Jobs live in the
host's memory: a restarted host lists none (their directories stay).

One job runs at a time: tuning is a sequence of moves on one stage.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import LsctlError, NotFoundError, StateError

__all__ = ["TuneCancelledError", "TuneJob", "TuneJobs"]

log = logging.getLogger("lsctl.host.tune")

#: Files of a job's directory served by ``GET /tune/{id}/files/{name}``, by suffix.
SERVED_SUFFIXES = {".json": "application/json", ".yaml": "application/yaml", ".html": "text/html"}


class TuneCancelledError(StateError):
    """The job was cancelled (``POST /tune/{id}/cancel``); raised from its progress hook."""


@dataclass
class TuneJob:
    """One run of the tune procedure and what it has said so far."""

    id: str
    target: str
    config: dict[str, Any]
    out_dir: Path
    state: str = "queued"  # queued | running | done | failed | cancelled
    created_s: float = field(default_factory=time.time)
    started_s: float | None = None
    ended_s: float | None = None
    lines: list[dict[str, Any]] = field(default_factory=list)
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    cancel: threading.Event = field(default_factory=threading.Event)

    def say(self, text: str) -> None:
        """The progress hook: keep the line; raise once the job was cancelled."""
        self.lines.append({"t_s": time.time(), "text": str(text)})
        if self.cancel.is_set():
            raise TuneCancelledError("tune cancelled from the console", field="tune")

    def files(self) -> list[str]:
        """Report files the procedure wrote so far (top level of ``out_dir``)."""
        if not self.out_dir.is_dir():
            return []
        return sorted(
            p.name for p in self.out_dir.iterdir() if p.is_file() and p.suffix in SERVED_SUFFIXES
        )

    def runs(self) -> list[str]:
        """Run ids the procedure pulled (``out_dir/runs/*.mcap``), in order of their ids."""
        folder = self.out_dir / "runs"
        return sorted(p.stem for p in folder.glob("*.mcap")) if folder.is_dir() else []

    def to_dict(self, since: int = 0) -> dict[str, Any]:
        """The job as ``GET /tune/{id}`` answers it (progress lines from index ``since``)."""
        return {
            "id": self.id,
            "target": self.target,
            "state": self.state,
            "config": self.config,
            "created_s": self.created_s,
            "started_s": self.started_s,
            "ended_s": self.ended_s,
            "n_lines": len(self.lines),
            "lines": self.lines[since:],
            "result": self.result,
            "error": self.error,
            "files": self.files(),
            "runs": self.runs(),
        }


class TuneJobs:
    """The host's tune jobs.

    Parameters
    ----------
    root : Path
        Parent of the jobs' report directories.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._jobs: dict[str, TuneJob] = {}
        self._lock = threading.Lock()

    def get(self, job_id: str) -> TuneJob:
        """The job ``job_id``; NotFoundError when there is none."""
        job = self._jobs.get(job_id)
        if job is None:
            raise NotFoundError(f"tune job {job_id!r} is unknown to this host", field="job_id")
        return job

    def all(self) -> list[TuneJob]:
        """Every job since the host started, oldest first."""
        return sorted(self._jobs.values(), key=lambda j: j.created_s)

    def running(self) -> TuneJob | None:
        """The job still queued or running, if any."""
        return next((j for j in self._jobs.values() if j.state in ("queued", "running")), None)

    def check_idle(self) -> None:
        """Raise StateError (``field="tune"``) while a job is queued or running."""
        busy = self.running()
        if busy is not None:
            raise StateError(
                f"tune job {busy.id} is still {busy.state} on {busy.target}; wait for it "
                "or cancel it",
                field="tune",
            )

    def start(
        self,
        target: str,
        config: dict[str, Any],
        run: Callable[[TuneJob], dict[str, Any]],
    ) -> TuneJob:
        """Make a job and run ``run(job)`` (which returns the result table) in a thread.

        Raises
        ------
        StateError
            Another job is still running (``field="tune"``).
        """
        with self._lock:
            self.check_idle()
            job_id = "t" + secrets.token_hex(6)
            job = TuneJob(job_id, target, config, self.root / job_id)
            self._jobs[job_id] = job
        worker = threading.Thread(
            target=self._run, args=(job, run), name=f"tune-{job_id}", daemon=True
        )
        worker.start()
        return job

    @staticmethod
    def _run(job: TuneJob, run: Callable[[TuneJob], dict[str, Any]]) -> None:
        job.state, job.started_s = "running", time.time()
        try:
            job.result = run(job)
            job.state = "done"
        except LsctlError as err:  # a cancel stops the move: tune fails with "aborted"
            job.error = err.to_dict()
            job.state = "cancelled" if job.cancel.is_set() else "failed"
        except Exception as err:  # reported to the person, never swallowed
            log.exception("tune job %s failed", job.id)
            job.error = {"type": type(err).__name__, "message": str(err), "field": None}
            job.state = "failed"
        finally:
            job.ended_s = time.time()
