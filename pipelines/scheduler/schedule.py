"""Scheduled analysis of the run store: every new run analysed exactly once.

The run store is a directory of ``<run_id>.mcap`` files (as the host keeps
them). :func:`run_once` finds the runs not analysed yet, analyses them in
parallel (:class:`ProcessExecutor`, a process pool), writes each one's report
and appends a row to the runs table (:mod:`pipelines.runs_table`);
:func:`serve` repeats that every ``interval_s``.

Exactly once, across crashes, with this protocol per run (``out_dir`` layout:
``journal.jsonl``, ``runs.parquet``, ``reports/<run_id>/``, ``.work/``):

1. *claim*: append ``{"event": "claim", "run_id", "attempt"}`` to the journal
   (fsynced) before the analysis starts;
2. the worker analyses into a fresh directory under ``.work/`` and writes
   ``row.json`` there last;
3. *commit*: ``os.replace`` of that directory to ``reports/<run_id>`` — atomic:
   afterwards the report exists whole, before it not at all;
4. the row (read back from ``reports/<run_id>/row.json``) is upserted into the
   runs table by ``run_id`` (atomic rewrite), then ``{"event": "done"}`` is
   journalled.

At start-up a run claimed but not done is finished from step 4 when its report
was committed, and re-analysed otherwise; ``.work/`` leftovers are deleted. So
a crash anywhere (worker or coordinator, SIGKILL included) neither skips nor
duplicates a run: every run ends with one report directory and one table row.
A worker that dies (``BrokenProcessPool``) takes its pool down with the runs in
flight; those are retried each in a pool of its own, so a run that kills its
worker again is identified, and after ``max_attempts`` it is recorded as
failed. A run that cannot be read (corrupt, truncated) is a ``failed`` row with
the reason; the others go on. One scheduler at a time per ``out_dir`` (a lock
file, released by the kernel if the holder dies).

The executor is an interface (``submit``, ``map``, ``as_completed``,
``shutdown``): a Dask ``distributed.Client`` offers the same calls and can be
wrapped to replace the process pool.
"""

from __future__ import annotations

import concurrent.futures as cf
import fcntl
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import StateError, ValidationError
from pipelines.runs_table import DriftConfig, upsert_row
from pipelines.scheduler.analysis import ROW_FILE, analyze_run
from pipelines.scheduler.executors import Executor, ProcessExecutor, SerialExecutor

__all__ = [
    "Executor",
    "ProcessExecutor",
    "RunOnceResult",
    "SchedulerConfig",
    "SerialExecutor",
    "analyze_run",
    "pending_runs",
    "run_once",
    "serve",
]

log = logging.getLogger(__name__)

JOURNAL = "journal.jsonl"
TABLE = "runs.parquet"
REPORTS = "reports"
WORK = ".work"
LOCK = ".lock"


# --------------------------------------------------------------------------- journal


class _Journal:
    """Append-only JSON lines; the last record of a run is its state."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.state: dict[str, dict] = {}
        if path.exists():
            for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
                try:
                    rec = json.loads(line)
                    run_id = rec["run_id"]
                except (ValueError, KeyError, TypeError):
                    continue  # a line torn by a crash mid-write
                prev = self.state.get(run_id, {})
                rec.setdefault("attempt", prev.get("attempt", 0))
                self.state[run_id] = rec
        self._file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def append(self, rec: dict) -> None:
        rec = {**rec, "t_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        # a torn last line from a crash must not glue onto this record
        self._file.write("\n" + json.dumps(rec) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self.state[rec["run_id"]] = rec

    def close(self) -> None:
        self._file.close()


# --------------------------------------------------------------------------- scheduling


@dataclass(frozen=True)
class SchedulerConfig:
    """Options of :func:`run_once`.

    Parameters
    ----------
    workers : int
        Worker processes; 0 runs in-process (:class:`SerialExecutor`).
    max_attempts : int
        Analyses of one run that may crash their worker (or time out) before
        it is recorded as failed.
    timeout_s : float or None
        Longest one analysis may take [s]; a hung one has its worker killed and
        counts as a crash. None: no limit (and no limit with ``workers=0``).
    min_age_s : float
        Ignore run files modified less than this long ago [s] (still arriving).
    drift : DriftConfig
        Tolerances of the drift flag in the runs table.
    report_options : dict
        Passed to ``write_report`` (e.g. ``{"n_mass_points": 20}``).
    """

    workers: int = 2
    max_attempts: int = 3
    timeout_s: float | None = 600.0
    min_age_s: float = 0.0
    drift: DriftConfig = field(default_factory=DriftConfig)
    report_options: dict = field(default_factory=dict)


@dataclass
class RunOnceResult:
    """What one pass did.

    Attributes
    ----------
    analysed : list of str
        Runs committed in this pass with status ``ok``.
    failed : dict
        ``run_id -> reason`` for runs committed as failed in this pass.
    recovered : list of str
        Runs a previous crash left committed but not recorded; finished now.
    retried : list of str
        Runs re-analysed after a crash (previous pass or this one).
    skipped : int
        Runs already done before this pass.
    """

    analysed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    recovered: list[str] = field(default_factory=list)
    retried: list[str] = field(default_factory=list)
    skipped: int = 0

    def as_dict(self) -> dict:
        """JSON form."""
        return {
            "analysed": self.analysed,
            "failed": self.failed,
            "recovered": self.recovered,
            "retried": self.retried,
            "skipped": self.skipped,
        }


def _run_files(runs_dir: Path, min_age_s: float) -> dict[str, Path]:
    now = time.time()
    out = {}
    for p in sorted(runs_dir.glob("*.mcap")):
        if p.name.startswith(".") or not p.is_file():
            continue
        if min_age_s > 0 and now - p.stat().st_mtime < min_age_s:
            continue
        out[p.stem] = p
    return out


def pending_runs(runs_dir: str | Path, out_dir: str | Path) -> list[str]:
    """Run ids in ``runs_dir`` that have no ``done`` record in ``out_dir``'s journal."""
    journal = Path(out_dir) / JOURNAL
    done = set()
    if journal.exists():
        state: dict[str, str] = {}
        for line in journal.read_text(errors="replace").splitlines():
            try:
                rec = json.loads(line)
                state[rec["run_id"]] = rec["event"]
            except (ValueError, KeyError, TypeError):
                continue
        done = {k for k, v in state.items() if v == "done"}
    return [r for r in _run_files(Path(runs_dir), 0.0) if r not in done]


class _Lock:
    def __init__(self, path: Path) -> None:
        self._f = open(path, "a+")  # noqa: SIM115 - closed in release()
        try:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._f.close()
            raise StateError(
                f"another scheduler is working on {path.parent} (lock {path.name} held)"
            ) from None

    def release(self) -> None:
        self._f.close()


class _Pass:
    """One run_once pass: owns the journal, the table and the work directory."""

    def __init__(self, out: Path, cfg: SchedulerConfig, analyze: Callable) -> None:
        self.out = out
        self.cfg = cfg
        self.analyze = analyze
        self.reports = out / REPORTS
        self.work = out / WORK
        self.reports.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self.work, ignore_errors=True)  # half-written analyses of a crash
        self.work.mkdir()
        self.journal = _Journal(out / JOURNAL)
        self.result = RunOnceResult()
        self.timed_out: set[str] = set()

    def crash_reason(self, run_id: str) -> str:
        attempt = int(self.journal.state.get(run_id, {}).get("attempt", 0))
        if run_id in self.timed_out:
            return f"analysis timed out (> {self.cfg.timeout_s:g} s), {attempt} attempt(s)"
        return f"analysis crashed its worker {attempt} times"

    def commit_row(self, run_id: str, final: Path, attempt: int) -> None:
        row = json.loads((final / ROW_FILE).read_text())
        row["run_id"] = run_id
        row["report_dir"] = str(final)
        row["attempts"] = attempt
        row["analysed_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        upsert_row(self.out / TABLE, row, self.cfg.drift)
        self.journal.append({"run_id": run_id, "event": "done", "status": row["status"]})
        if row["status"] == "ok":
            self.result.analysed.append(run_id)
        else:
            self.result.failed[run_id] = row.get("reason") or "failed"

    def commit_failure(self, run_id: str, attempt: int, reason: str) -> None:
        tmp = self.work / f"{run_id}.failed"
        tmp.mkdir(exist_ok=True)
        (tmp / ROW_FILE).write_text(
            json.dumps({"run_id": run_id, "status": "failed", "reason": reason})
        )
        final = self.reports / run_id
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        self.commit_row(run_id, final, attempt)

    def claim(self, run_id: str) -> tuple[int, Path]:
        attempt = int(self.journal.state.get(run_id, {}).get("attempt", 0)) + 1
        self.journal.append({"run_id": run_id, "event": "claim", "attempt": attempt})
        work = self.work / f"{run_id}.{attempt}"
        return attempt, work

    def finish(self, run_id: str, attempt: int, work: Path) -> None:
        final = self.reports / run_id
        if not (work / ROW_FILE).exists():
            raise RuntimeError(f"analysis of {run_id} returned without writing {ROW_FILE}")
        if (final / ROW_FILE).exists():  # committed by an attempt that crashed before 'done'
            shutil.rmtree(work, ignore_errors=True)
        else:
            # a report someone else wrote there (``lsctl report``) is replaced; a crash
            # between the two steps leaves no report, and the run is redone
            shutil.rmtree(final, ignore_errors=True)
            os.replace(work, final)
        self.commit_row(run_id, final, attempt)


def _process(pas: _Pass, ex: Executor, todo: list[str], files: dict[str, Path], window: int):
    """Analyse ``todo`` with at most ``window`` runs in flight; commit each as it finishes.

    A run is claimed only when it is submitted, so a crash leaves claimed just
    the runs that were in flight. Returns (runs in flight when a worker died,
    runs not started because of it).
    """
    queue = list(todo)
    inflight: dict = {}
    started: dict = {}
    crashed: list[str] = []
    while queue or inflight:
        while queue and len(inflight) < window:
            run_id = queue.pop(0)
            attempt, work = pas.claim(run_id)
            args = (str(files[run_id]), str(work), pas.cfg.report_options)
            fut = ex.submit(pas.analyze, *args)
            inflight[fut] = (run_id, attempt, work)
            started[fut] = time.monotonic()
        fut = _next_done(pas, ex, inflight, started)
        run_id, attempt, work = inflight.pop(fut)
        try:
            fut.result()
        except cf.process.BrokenProcessPool:
            # the pool is dead: everything in flight and queued goes to the retries
            crashed.append(run_id)
            crashed.extend(r for r, _a, _w in inflight.values())
            return crashed, queue
        except Exception as err:  # the analysis function itself raised
            pas.commit_failure(run_id, attempt, f"analysis raised {type(err).__name__}: {err}")
            continue
        pas.finish(run_id, attempt, work)
    return crashed, []


def _next_done(pas: _Pass, ex: Executor, inflight: dict, started: dict):
    """The next finished future; kills the workers when one analysis overran."""
    limit = pas.cfg.timeout_s
    while True:
        if limit is None:
            return next(iter(ex.as_completed(list(inflight))))
        now = time.monotonic()
        first_deadline = min(started[f] for f in inflight) + limit
        try:
            return next(iter(ex.as_completed(list(inflight), max(0.0, first_deadline - now))))
        except (TimeoutError, cf.TimeoutError):
            overdue = [f for f in inflight if time.monotonic() - started[f] >= limit]
            for f in overdue:
                pas.timed_out.add(inflight[f][0])
            log.warning("analysis of %s exceeded %g s: killing its workers",
                        [inflight[f][0] for f in overdue], limit)  # fmt: skip
            ex.kill()
            # the broken pool now fails the futures; loop to collect them
            limit = None


def _make_executor(workers: int) -> Executor:
    return SerialExecutor() if workers == 0 else ProcessExecutor(workers)


def run_once(
    runs_dir: str | Path,
    out_dir: str | Path,
    workers: int | None = None,
    *,
    config: SchedulerConfig | None = None,
    analyze: Callable[..., dict] = analyze_run,
    executor_factory: Callable[[int], Executor] = _make_executor,
) -> RunOnceResult:
    """Analyse every run of ``runs_dir`` not analysed yet; commit each exactly once.

    Parameters
    ----------
    runs_dir : str or Path
        The run store (``<run_id>.mcap`` files).
    out_dir : str or Path
        Reports, journal and runs table (created).
    workers : int, optional
        Worker processes (overrides ``config.workers``); 0: in-process.
    config : SchedulerConfig, optional
    analyze : callable
        ``analyze(run_path, work_dir, report_options) -> row``, picklable
        (module level); default :func:`analyze_run`.
    executor_factory : callable
        ``workers -> Executor``; default a process pool (plug a Dask client here).

    Returns
    -------
    RunOnceResult
    """
    cfg = config or SchedulerConfig()
    n_workers = cfg.workers if workers is None else int(workers)
    if n_workers < 0:
        raise ValidationError(f"workers {n_workers} must be >= 0", field="workers")
    runs = Path(runs_dir)
    if not runs.is_dir():
        raise ValidationError(f"run store {str(runs)!r} is not a directory", field="runs_dir")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lock = _Lock(out / LOCK)
    try:
        pas = _Pass(out, cfg, analyze)
        try:
            return _run_pass(pas, runs, n_workers, executor_factory)
        finally:
            pas.journal.close()
            shutil.rmtree(pas.work, ignore_errors=True)
    finally:
        lock.release()


def _run_pass(pas: _Pass, runs: Path, n_workers: int, factory) -> RunOnceResult:
    files = _run_files(runs, pas.cfg.min_age_s)
    todo: list[str] = []
    for run_id in files:
        rec = pas.journal.state.get(run_id)
        if rec is None:
            todo.append(run_id)
        elif rec["event"] == "done":
            pas.result.skipped += 1
        elif (pas.reports / run_id / ROW_FILE).exists():  # committed, then crashed
            pas.commit_row(run_id, pas.reports / run_id, int(rec.get("attempt", 1)))
            pas.result.recovered.append(run_id)
        elif int(rec.get("attempt", 0)) >= pas.cfg.max_attempts:
            pas.commit_failure(run_id, int(rec["attempt"]), pas.crash_reason(run_id))
        else:
            pas.result.retried.append(run_id)
            todo.append(run_id)
    if not todo:
        return pas.result
    crashed: list[str] = []
    while todo:  # a fresh full pool for the runs a crash kept from starting
        ex = factory(n_workers)
        try:
            suspects, todo = _process(pas, ex, todo, files, window=max(n_workers, 1))
        finally:
            ex.shutdown()
        crashed += suspects
    # a dead worker broke the pool for every run in flight: retry each alone
    for run_id in crashed:
        while True:
            attempt = int(pas.journal.state.get(run_id, {}).get("attempt", 0))
            if attempt >= pas.cfg.max_attempts:
                pas.commit_failure(run_id, attempt, pas.crash_reason(run_id))
                break
            pas.result.retried.append(run_id)
            ex = factory(min(n_workers, 1))
            try:
                again, _ = _process(pas, ex, [run_id], files, window=1)
            finally:
                ex.shutdown()
            if not again:
                break
    return pas.result


def serve(
    runs_dir: str | Path,
    out_dir: str | Path,
    interval_s: float = 60.0,
    *,
    config: SchedulerConfig | None = None,
    max_passes: int | None = None,
    on_pass: Callable[[RunOnceResult], None] | None = None,
) -> None:
    """Run :func:`run_once` every ``interval_s`` seconds (until interrupted).

    Parameters
    ----------
    runs_dir, out_dir : str or Path
        As :func:`run_once`.
    interval_s : float
        Time between the starts of two passes [s], > 0.
    config : SchedulerConfig, optional
    max_passes : int, optional
        Stop after this many passes (tests); default forever.
    on_pass : callable, optional
        Called with each pass's result (the CLI prints it).
    """
    if not (math.isfinite(interval_s) and interval_s > 0):
        raise ValidationError(f"interval_s {interval_s} must be > 0", field="interval_s")
    passes = 0
    next_start = time.monotonic()
    while max_passes is None or passes < max_passes:
        try:
            result = run_once(runs_dir, out_dir, config=config)
        except StateError as err:  # another scheduler holds the lock: try next time
            log.warning("%s", err.message)
            result = RunOnceResult()
        except OSError as err:  # a disk hiccup must not end the service: next pass retries
            log.error("analysis pass failed: %s", err)
            result = RunOnceResult()
        passes += 1
        if on_pass is not None:
            on_pass(result)
        if max_passes is not None and passes >= max_passes:
            break
        next_start += interval_s
        time.sleep(max(0.0, next_start - time.monotonic()))
