"""The scheduled analysis on a Dask cluster gives the process pool's results.

The same directory of runs (real MCAP files of the seed's Table 2 closed loop,
as in test_scheduler) is analysed twice: by ``run_once`` with the default
process pool and with :class:`pipelines.scheduler.dask_executor.DaskExecutor` on a
``distributed.LocalCluster`` on loopback. The reference is the process pool's
own runs table: every row must be equal (timestamps and paths aside).
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest

distributed = pytest.importorskip(
    "distributed", reason="dask/distributed not installed (pip install 'lsctl[dask]')"
)

from pipelines.runs_table import read_table  # noqa: E402
from pipelines.scheduler.dask_executor import DaskExecutor, dask_address, executor_factory  # noqa: E402
from pipelines.scheduler.schedule import SchedulerConfig, run_once  # noqa: E402
from tests.pipelines.test_scheduler import FAST, record  # noqa: E402

pytestmark = pytest.mark.slow

# Columns that differ between two passes by construction: when and where.
_VARYING = {"report_dir", "analysed_utc"}


@pytest.fixture(scope="module")
def cluster():
    import dask

    # a task that kills its worker fails at once (KilledWorker), not after 3 more
    # workers died of it: the scheduler's own retry-alone policy takes over
    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 0}),
        distributed.LocalCluster(
            host="127.0.0.1",
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as c,
    ):
        yield c


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    # a ramp unloaded and a free response at the seed's heaviest load (1.481 + 0.538 kg)
    for i, m_t in enumerate((1.481, 2.019)):
        record(d, f"stage1-20260101T00000{i}-m{i:04d}", tip_mass_kg=m_t, seed=i, free=i % 2 == 1)
    (d / "stage1-20260101T000009-mbad.mcap").write_bytes(b"not an mcap file")
    return d


def _rows(out: Path) -> list[dict]:
    table = read_table(out / "runs.parquet").sort_values("run_id")
    rows = table.drop(columns=[c for c in _VARYING if c in table.columns]).to_dict("records")
    return [{k: (None if v != v else v) for k, v in r.items()} for r in rows]  # NaN == NaN


def test_dask_cluster_gives_the_process_pool_results(cluster, runs_dir: Path, tmp_path: Path):
    cfg = SchedulerConfig(workers=2, report_options=FAST)
    pool = run_once(runs_dir, tmp_path / "pool", config=cfg)

    address = cluster.scheduler_address
    assert address.startswith("tcp://127.0.0.1:")
    factory = executor_factory("dask://" + address.removeprefix("tcp://"))
    dask = run_once(runs_dir, tmp_path / "dask", config=cfg, executor_factory=factory)

    assert sorted(pool.analysed) == sorted(dask.analysed)
    assert len(pool.analysed) == 2
    assert pool.failed.keys() == dask.failed.keys() == {"stage1-20260101T000009-mbad"}
    pool_rows, dask_rows = _rows(tmp_path / "pool"), _rows(tmp_path / "dask")
    assert len(pool_rows) == 3
    assert dask_rows == pool_rows
    # the results were committed by the coordinator from the workers' work dirs, the
    # same files as the pool's (a free response has no move to report on)
    for run_id in dask.analysed:
        files = {p.name for p in (tmp_path / "dask" / "reports" / run_id).iterdir()}
        assert "row.json" in files
        assert files == {p.name for p in (tmp_path / "pool" / "reports" / run_id).iterdir()}
    # a second pass finds nothing to do (exactly once holds on Dask too)
    again = run_once(runs_dir, tmp_path / "dask", config=cfg, executor_factory=factory)
    assert again.analysed == [] and again.skipped == 3


def crash_analyze(run_path: str, work_dir: str, options: dict) -> dict:
    """Kills its worker process on every run named ``*-mcrash`` (as a segfault would)."""
    import os

    if Path(run_path).stem.endswith("-mcrash"):
        os._exit(13)
    from pipelines.scheduler.analysis import analyze_run

    return analyze_run(run_path, work_dir, options)


def test_worker_killed_by_a_run_is_recorded_failed(cluster, tmp_path: Path):
    runs = tmp_path / "runs"
    runs.mkdir()
    record(runs, "stage1-20260101T000000-m0000", seed=0)
    shutil.copy(
        runs / "stage1-20260101T000000-m0000.mcap", runs / "stage1-20260101T000001-mcrash.mcap"
    )
    with distributed.Client(cluster, set_as_default=False) as client:
        ex = DaskExecutor(client)
        res = run_once(
            runs,
            tmp_path / "out",
            config=SchedulerConfig(workers=2, max_attempts=2, report_options=FAST),
            analyze=crash_analyze,
            executor_factory=lambda _n: ex,
        )
        client.wait_for_workers(2, timeout=60)
    assert res.analysed == ["stage1-20260101T000000-m0000"]
    assert "crashed its worker" in res.failed["stage1-20260101T000001-mcrash"]


def test_executor_spec_is_checked():
    assert executor_factory(None) is None and executor_factory("process") is None
    assert dask_address("dask://10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    for bad in ("dask://nohost", "dask://h:0", "ray://h:1", "dask://h:port"):
        with pytest.raises(ValueError, match="executor"):
            executor_factory(bad)


def test_cli_run_once_on_dask(cluster, runs_dir: Path, tmp_path: Path):
    import json

    from typer.testing import CliRunner

    from host.cli.main import app

    spec = "dask://" + cluster.scheduler_address.removeprefix("tcp://")
    args = ["pipeline", "run-once", "--runs", str(runs_dir), "--out", str(tmp_path)]
    result = CliRunner().invoke(app, [*args, "--executor", spec, "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert len(out["analysed"]) == 2 and list(out["failed"]) == ["stage1-20260101T000009-mbad"]
    bad = CliRunner().invoke(app, [*args, "--executor", "dask://nohost"])
    assert bad.exit_code == 2 and "dask://HOST:PORT" in bad.output
