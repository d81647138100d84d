"""CLI commands (registered by host.cli.main): ``lsctl pipeline run-once | serve``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from host.cli.common_opts import echo_json, run_cli

pipeline_app = typer.Typer(
    help="Scheduled analysis of the run store: each new run analysed exactly once.",
    no_args_is_help=True,
)

RunsOpt = Annotated[
    Path | None,
    typer.Option("--runs", help="Run store, a directory of <run_id>.mcap [<data-dir>/runs]."),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="Reports (reports/<run_id>/, where the host serves them), journal and "
        "runs.parquet [<data-dir>].",
    ),
]
WorkersOpt = Annotated[int, typer.Option("--workers", help="Worker processes (0: in-process).")]
FreqTolOpt = Annotated[
    float, typer.Option("--freq-tol-pct", help="Mode-frequency drift that flags a re-tune [%].")
]
ZetaTolOpt = Annotated[
    float, typer.Option("--zeta-tol-pct", help="Damping-ratio drift that flags a re-tune [%].")
]
TimeoutOpt = Annotated[
    float, typer.Option("--timeout-s", help="Longest one analysis may take [s].")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")]
ExecutorOpt = Annotated[
    str,
    typer.Option(
        "--executor",
        help="process (a local process pool) or dask://HOST:PORT (a Dask scheduler; "
        "needs the dask extra, and the run store at the same path on the workers).",
    ),
]


def _paths(runs: Path | None, out: Path | None) -> tuple[Path, Path]:
    import os

    from host.core.config import default_data_dir

    data_dir = Path(os.environ.get("LSCTL_DATA_DIR") or default_data_dir())
    return (runs or data_dir / "runs"), (out or data_dir)


def _config(workers: int, freq_tol_pct: float, zeta_tol_pct: float, timeout_s: float):
    from pipelines.runs_table import DriftConfig
    from pipelines.scheduler.schedule import SchedulerConfig

    return SchedulerConfig(
        workers=workers,
        timeout_s=timeout_s,
        drift=DriftConfig(freq_tol_pct=freq_tol_pct, zeta_tol_pct=zeta_tol_pct),
    )


def _print_pass(result, out: Path) -> None:
    import pandas as pd

    from pipelines.runs_table import read_table

    res = result.as_dict()
    typer.echo(
        f"analysed {len(res['analysed'])}, failed {len(res['failed'])}, "
        f"recovered {len(res['recovered'])}, retried {len(res['retried'])}, "
        f"already done {res['skipped']}"
    )
    for run_id, reason in res["failed"].items():
        typer.echo(f"  failed {run_id}: {reason}")
    table = read_table(out / "runs.parquet")
    new = table[table["run_id"].isin(res["analysed"])]
    for row in new.itertuples():
        fd = "-" if pd.isna(row.damped_freq_hz) else f"{row.damped_freq_hz:.3f} Hz"
        zeta = "-" if pd.isna(row.zeta) else f"{row.zeta:.4f}"
        drift = ""
        if row.drift is True:
            drift = f"  DRIFT {row.drift_freq_pct:+.1f} % in f_d: stage or load changed, re-tune"
        typer.echo(f"  {row.run_id}: f_d {fd}, zeta {zeta}{drift}")


@pipeline_app.command("run-once")
def run_once_cmd(
    runs: RunsOpt = None,
    out: OutOpt = None,
    workers: WorkersOpt = 2,
    freq_tol_pct: FreqTolOpt = 3.0,
    zeta_tol_pct: ZetaTolOpt = 30.0,
    timeout_s: TimeoutOpt = 600.0,
    as_json: JsonOpt = False,
    executor: ExecutorOpt = "process",
) -> None:
    """Analyse every run of the store not analysed yet, then exit."""

    def go() -> None:
        from pipelines.scheduler.dask_executor import executor_factory
        from pipelines.scheduler.schedule import run_once

        runs_dir, out_dir = _paths(runs, out)
        factory = executor_factory(executor)
        result = run_once(
            runs_dir, out_dir, config=_config(workers, freq_tol_pct, zeta_tol_pct, timeout_s),
            **({"executor_factory": factory} if factory is not None else {}),
        )  # fmt: skip
        if as_json:
            table = str(out_dir / "runs.parquet")
            echo_json({**result.as_dict(), "out": str(out_dir), "runs_table": table})
        else:
            _print_pass(result, out_dir)

    run_cli(go)


@pipeline_app.command("serve")
def serve_cmd(
    runs: RunsOpt = None,
    out: OutOpt = None,
    interval_s: Annotated[
        float, typer.Option("--interval-s", help="Seconds between two passes.")
    ] = 60.0,
    workers: WorkersOpt = 2,
    freq_tol_pct: FreqTolOpt = 3.0,
    zeta_tol_pct: ZetaTolOpt = 30.0,
    timeout_s: TimeoutOpt = 600.0,
    max_passes: Annotated[
        int | None, typer.Option("--max-passes", help="Stop after N passes (default: never).")
    ] = None,
) -> None:
    """Analyse new runs every --interval-s seconds until Ctrl-C."""

    def go() -> None:
        from pipelines.scheduler.schedule import serve

        runs_dir, out_dir = _paths(runs, out)
        try:
            serve(
                runs_dir, out_dir, interval_s,
                config=_config(workers, freq_tol_pct, zeta_tol_pct, timeout_s),
                max_passes=max_passes,
                on_pass=lambda r: _print_pass(r, out_dir),
            )  # fmt: skip
        except KeyboardInterrupt:
            typer.echo("stopped")

    run_cli(go)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(pipeline_app, name="pipeline")
