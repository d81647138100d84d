"""Scheduled analysis (pipelines.scheduler.schedule): exactly once across crashes.

Runs are real MCAP files written by the target's Recorder from the linear
closed loop of the seed's Table 2 model with its PD, eq. (2) (common.models);
the mode the runs table trends is checked against the closed-loop modes of the
same model (common.models.modes), the reference for the free response after a
ramp: the tip's lower closed-loop mode.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from common.models import (
    ClosedLoopResponse,
    FlexibleParams,
    closed_loop,
    modes,
    plant_discrete,
    simulate_closed_loop,
)
from pipelines.runs_table import DriftConfig, read_table, trend
from pipelines.scheduler import schedule
from pipelines.scheduler.schedule import (
    ProcessExecutor,
    SchedulerConfig,
    analyze_run,
    pending_runs,
    run_once,
)
from pipelines.sysid.linear import SEED_CONTROLLER
from tests._runfiles import closed_loop_samples, record_run, seed_metadata

REPO = Path(__file__).resolve().parents[2]
FAST = {"n_mass_points": 5}  # the report's tip-mass sweep, kept short for the tests


def _samples(tip_mass_kg: float, seed: int) -> np.ndarray:
    t_ref = np.arange(0, 6.0, 1e-3)
    ref = np.clip(t_ref - 0.5, 0.0, 1.0)
    sim = simulate_closed_loop(FlexibleParams(m_t=tip_mass_kg), SEED_CONTROLLER, ref)
    rng = np.random.default_rng(seed)
    return closed_loop_samples(sim, ref, ref, rng=rng, accel_noise_v=0.002, accel_offset_v=0.002)


def _free_samples(tip_mass_kg: float, seed: int) -> np.ndarray:
    """Free response of the closed loop (reference held at 0) to a 1 cm tip displacement,
    as the seed's Table 3 measurement (compensator running)."""
    from scipy.signal import dlsim

    cl = closed_loop(plant_discrete(FlexibleParams(m_t=tip_mass_kg), 1000.0), SEED_CONTROLLER)
    n = 6000
    x0 = np.zeros(cl.A.shape[0])
    x0[2] = 0.01  # tip position state
    t = np.arange(n) * 1e-3
    _, y, _ = dlsim((cl.A, cl.B, cl.C, cl.D, 1e-3), np.zeros(n), t, x0=x0)
    base, tip, u = y[:, 0], y[:, 1], y[:, 2]
    rng = np.random.default_rng(seed)
    free = ClosedLoopResponse(t, base, tip, u)
    return closed_loop_samples(free, np.zeros(n), np.zeros(n), rng=rng, accel_noise_v=0.002)


def record(
    run_dir: Path, run_id: str, tip_mass_kg: float = 1.481, seed: int = 0, *, free=False
) -> Path:
    meta = seed_metadata(run_id, tag="unloaded", tip_mass_kg=tip_mass_kg)
    samples = (_free_samples if free else _samples)(tip_mass_kg, seed)
    record_run(run_dir, run_id, samples, metadata=meta)
    return run_dir / f"{run_id}.mcap"


# --- analysis functions run in the workers (module level: picklable) ------------------


def counting_analyze(run_path: str, work_dir: str, options: dict) -> dict:
    """analyze_run, counting finished analyses in ``<work>/../../analyses.log``."""
    row = analyze_run(run_path, work_dir, options)
    log = Path(work_dir).parents[1] / "analyses.log"
    with open(log, "a") as f:
        f.write(Path(run_path).stem + "\n")
    return row


def crash_once_analyze(run_path: str, work_dir: str, options: dict) -> dict:
    """Dies (os._exit, as a segfault would) midway through the first analysis of a run
    whose marker file exists; analyses normally otherwise."""
    marker = Path(run_path).with_suffix(".crash")
    if marker.exists():
        Path(work_dir).mkdir(parents=True, exist_ok=True)
        (Path(work_dir) / "report.html").write_text("half")  # a half-written report
        marker.unlink()
        os._exit(13)
    return counting_analyze(run_path, work_dir, options)


def always_crash_analyze(run_path: str, work_dir: str, options: dict) -> dict:
    if Path(run_path).stem.endswith("bad"):
        os._exit(13)
    return counting_analyze(run_path, work_dir, options)


def hang_analyze(run_path: str, work_dir: str, options: dict) -> dict:
    if Path(run_path).stem.endswith("hang"):
        time.sleep(120)  # a hung analysis
    return counting_analyze(run_path, work_dir, options)


# --- tests -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    a = record(src, "stage1-20261213T000000-a", seed=1)
    b = record(src, "stage1-20261213T000001-b", seed=2)
    return a, b


def _store(tmp_path: Path, runs) -> Path:
    store = tmp_path / "runs"
    store.mkdir()
    for r in runs:
        (store / r.name).write_bytes(r.read_bytes())
    return store


def _analyses(out: Path) -> list[str]:
    log = out / "analyses.log"
    return log.read_text().split() if log.exists() else []


def _check_exactly_once(out: Path, run_ids):
    table = read_table(out / "runs.parquet")
    assert sorted(table["run_id"]) == sorted(run_ids)  # one row per run
    reports = sorted(p.name for p in (out / "reports").iterdir())
    assert reports == sorted(run_ids)  # one committed report per run
    assert not (out / ".work").exists() or not any((out / ".work").iterdir())
    return table


@pytest.mark.slow
def test_worker_killed_midway_each_run_analysed_once(two_runs, tmp_path):
    a, b = two_runs
    store = _store(tmp_path, [a, b])
    out = tmp_path / "out"
    store.joinpath(b.stem + ".crash").write_text("")  # b's first analysis dies midway
    res = run_once(store, out, 2, config=SchedulerConfig(report_options=FAST),
                   analyze=crash_once_analyze)  # fmt: skip
    assert sorted(res.analysed) == sorted([a.stem, b.stem]) and not res.failed
    assert b.stem in res.retried
    table = _check_exactly_once(out, [a.stem, b.stem])
    # the half-written report of the killed attempt was never committed
    assert (out / "reports" / b.stem / "report.html").read_text() != "half"
    assert sorted(_analyses(out)) == sorted([a.stem, b.stem])
    assert table.set_index("run_id").loc[b.stem, "attempts"] >= 2
    # a second pass (a restart) finds nothing new: no analysis, no row, no report added
    again = run_once(store, out, 2, config=SchedulerConfig(report_options=FAST),
                     analyze=counting_analyze)  # fmt: skip
    assert again.analysed == [] and again.skipped == 2
    _check_exactly_once(out, [a.stem, b.stem])
    assert len(_analyses(out)) == 2


_DRIVER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from pipelines.scheduler import schedule
    from tests.pipelines import test_scheduler as T

    def slow_on_b(run_path, work_dir, options):
        if Path(run_path).stem.endswith("-b"):
            Path(work_dir).mkdir(parents=True, exist_ok=True)
            (Path(work_dir) / "report.html").write_text("half")
            Path(sys.argv[3]).write_text("b started")
            time.sleep(600)  # killed here
        return T.counting_analyze(run_path, work_dir, options)

    schedule.run_once(sys.argv[1], sys.argv[2], 0,
                       config=schedule.SchedulerConfig(report_options=T.FAST),
                       analyze=slow_on_b)
    """
)


@pytest.mark.slow
def test_scheduler_sigkilled_midway_restart_analyses_each_once(two_runs, tmp_path):
    """The whole scheduler process is SIGKILLed while analysing b (after a committed);
    the restarted scheduler redoes b only."""
    a, b = two_runs
    store = _store(tmp_path, [a, b])
    out = tmp_path / "out"
    flag = tmp_path / "b-started"
    proc = subprocess.Popen(
        [sys.executable, "-c", _DRIVER, str(store), str(out), str(flag)],
        cwd=REPO, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not flag.exists():
            assert proc.poll() is None, "driver exited early"
            assert time.monotonic() < deadline, "driver never reached run b"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert _analyses(out) == [a.stem]
    assert pending_runs(store, out) == [b.stem]  # a done, b claimed but not done
    res = run_once(store, out, 1, config=SchedulerConfig(report_options=FAST),
                   analyze=counting_analyze)  # fmt: skip
    assert res.analysed == [b.stem] and res.retried == [b.stem] and res.skipped == 1
    _check_exactly_once(out, [a.stem, b.stem])
    assert sorted(_analyses(out)) == sorted([a.stem, b.stem])
    assert (out / "reports" / b.stem / "report.html").read_text() != "half"


def test_crash_after_commit_is_finished_without_reanalysis(two_runs, tmp_path):
    """Killed between the report's atomic rename and the table row: the restart
    records the committed report and does not analyse the run again."""
    a, _ = two_runs
    store = _store(tmp_path, [a])
    out = tmp_path / "out"
    work = out / "reports" / a.stem
    row = analyze_run(str(a), str(work), FAST)  # what the worker committed
    assert row["status"] == "ok"
    (out / "journal.jsonl").write_text(
        json.dumps({"run_id": a.stem, "event": "claim", "attempt": 1}) + '\n{"run_id": "tor'
    )  # the claim, then a line torn by the crash
    res = run_once(store, out, 0, config=SchedulerConfig(report_options=FAST),
                   analyze=counting_analyze)  # fmt: skip
    assert res.recovered == [a.stem] and res.analysed == [a.stem]
    assert _analyses(out) == []  # not re-analysed
    _check_exactly_once(out, [a.stem])


@pytest.mark.slow
def test_corrupt_and_truncated_runs_fail_with_reason_others_go_on(two_runs, tmp_path):
    a, b = two_runs
    store = _store(tmp_path, [a, b])
    (store / "stage1-20261213T000002-corrupt.mcap").write_bytes(b"\x89MCAP0\r\n" + b"junk" * 100)
    data = b.read_bytes()
    (store / "stage1-20261213T000003-trunc.mcap").write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    res = run_once(store, out, 2, config=SchedulerConfig(report_options=FAST))
    assert sorted(res.analysed) == sorted([a.stem, b.stem])
    assert set(res.failed) == {"stage1-20261213T000002-corrupt", "stage1-20261213T000003-trunc"}
    for reason in res.failed.values():
        assert reason.startswith("cannot load run")
    table = _check_exactly_once(out, [a.stem, b.stem, *res.failed])
    failed = table[table["status"] == "failed"]
    assert len(failed) == 2 and failed["reason"].str.contains("cannot load").all()


@pytest.mark.slow
def test_a_run_that_always_kills_its_worker_is_failed_after_max_attempts(two_runs, tmp_path):
    a, _ = two_runs
    bad = tmp_path / "stage1-20261213T000009-bad.mcap"
    bad.write_bytes(a.read_bytes())
    store = _store(tmp_path, [a, bad])
    out = tmp_path / "out"
    res = run_once(store, out, 2, config=SchedulerConfig(max_attempts=2, report_options=FAST),
                   analyze=always_crash_analyze,
                   executor_factory=lambda n: ProcessExecutor(n, "fork"))  # fmt: skip
    assert res.analysed == [a.stem]
    assert res.failed == {bad.stem: "analysis crashed its worker 2 times"}
    _check_exactly_once(out, [a.stem, bad.stem])
    assert _analyses(out) == [a.stem]


def test_a_hung_analysis_is_killed_and_failed_the_other_run_goes_on(two_runs, tmp_path):
    a, _ = two_runs
    hung = tmp_path / "stage1-20261213T000009-hang.mcap"
    hung.write_bytes(a.read_bytes())
    store = _store(tmp_path, [a, hung])
    out = tmp_path / "out"
    cfg = SchedulerConfig(max_attempts=1, timeout_s=3.0, report_options=FAST)
    t0 = time.monotonic()
    res = run_once(store, out, 2, config=cfg, analyze=hang_analyze,
                   executor_factory=lambda n: ProcessExecutor(n, "fork"))  # fmt: skip
    assert time.monotonic() - t0 < 60
    assert res.failed == {hung.stem: "analysis timed out (> 3 s), 1 attempt(s)"}
    # in flight or not when the pool was killed, a is committed exactly once
    assert res.analysed == [a.stem]
    _check_exactly_once(out, [a.stem, hung.stem])
    assert _analyses(out) == [a.stem]


def test_runs_table_trends_the_mode_and_flags_drift(tmp_path):
    """Unloaded runs then a loaded one (tip 1.481 → 2.6 kg, the seed's heaviest load):
    the measured f_d follows the model's closed-loop mode and the change is flagged."""
    store = tmp_path / "runs"
    store.mkdir()
    record(store, "stage1-20261213T000000-u1", 1.481, seed=3)
    record(store, "stage1-20261213T000001-u2", 1.481, seed=4)
    record(store, "stage1-20261213T000002-loaded", 2.6, seed=5)
    out = tmp_path / "out"
    cfg = SchedulerConfig(drift=DriftConfig(freq_tol_pct=3.0), report_options=FAST)
    res = run_once(store, out, 0, config=cfg)
    assert len(res.analysed) == 3
    tr = trend(read_table(out / "runs.parquet"), stage_id="stage1", tag="unloaded")
    assert list(tr["run_id"].str.rsplit("-", n=1).str[-1]) == ["u1", "u2", "loaded"]

    def model_fd(m_t):
        cl = closed_loop(plant_discrete(FlexibleParams(m_t=m_t), 1000.0), SEED_CONTROLLER)
        return [m.damped_freq_hz for m in modes(cl).modes]

    for m_t, fd in zip(tr["tip_mass_kg"], tr["damped_freq_hz"], strict=True):
        # the tip swings at one of the model's closed-loop modes (within 2 %)
        assert min(abs(fd / f - 1) for f in model_fd(m_t)) < 0.02, (m_t, fd, model_fd(m_t))
    assert list(tr["drift"]) == [False, False, True]
    assert abs(tr["drift_freq_pct"].iloc[1]) < 1.0
    assert tr["drift_freq_pct"].iloc[2] < -3.0  # heavier tip: lower frequency


def test_free_response_run_is_analysed_without_a_move(tmp_path):
    """A free-response run (no move, as the seed's Table 3 measurements): no report
    (nothing moved) but the mode is measured: the row holds what
    pipelines.free_response gives for the same run, and the damped-sinusoid fit is
    within 1 % of the model's upper closed-loop mode (common.models), the one the
    tip displacement mostly excites."""
    from pipelines.free_response import analyze_free_response
    from pipelines.io import load_run

    store = tmp_path / "runs"
    store.mkdir()
    run = record(store, "stage1-20261213T000000-free", 1.481, seed=6, free=True)
    out = tmp_path / "out"
    res = run_once(store, out, 0, config=SchedulerConfig(report_options=FAST))
    assert res.analysed == [run.stem]
    row = read_table(out / "runs.parquet").iloc[0]
    assert row["status"] == "ok" and row["reason"].startswith("no report")
    direct = analyze_free_response(load_run(run)[0])
    assert row["damped_freq_hz"] == pytest.approx(direct["damped_freq_hz"], rel=1e-12)
    assert row["zeta"] == pytest.approx(direct["zeta"], rel=1e-12)
    cl = closed_loop(plant_discrete(FlexibleParams(m_t=1.481), 1000.0), SEED_CONTROLLER)
    upper = modes(cl).modes[-1]
    assert row["fit_damped_freq_hz"] == pytest.approx(upper.damped_freq_hz, rel=0.01)
    assert row["drift"] == False  # noqa: E712 - first of its stage/tag: the reference


def test_scheduler_lock_refuses_a_second_scheduler(tmp_path):
    (tmp_path / "runs").mkdir()
    out = tmp_path / "out"
    out.mkdir()
    held = schedule._Lock(out / schedule.LOCK)
    try:
        with pytest.raises(Exception, match="another scheduler"):
            run_once(tmp_path / "runs", out, 0)
    finally:
        held.release()
    assert run_once(tmp_path / "runs", out, 0).analysed == []


def test_cli_run_once_and_serve(two_runs, tmp_path):
    from typer.testing import CliRunner

    from host.cli.main import app

    a, _ = two_runs
    store = _store(tmp_path, [a])
    out = tmp_path / "out"
    args = ["--runs", str(store), "--out", str(out), "--workers", "0"]
    first = CliRunner().invoke(app, ["pipeline", "run-once", *args, "--json"])
    assert first.exit_code == 0, first.output
    data = json.loads(first.stdout)
    assert data["analysed"] == [a.stem] and data["failed"] == {}
    # serve: one more pass finds nothing new; the table still has one row
    second = CliRunner().invoke(
        app, ["pipeline", "serve", *args, "--interval-s", "0.01", "--max-passes", "2"]
    )
    assert second.exit_code == 0, second.output
    assert second.output.count("analysed 0, failed 0") == 2
    _check_exactly_once(out, [a.stem])
