"""Operator commands: ``up``, ``host``, ``deploy``, ``move``, ``status``, ``tail``,
``stop``, ``estop``, ``reset``, ``runs list|pull|recover``.

Each parses its arguments, calls :class:`host.http_client.HostClient` (or starts
processes), and prints a short table or one JSON object with ``--json``. Exit
codes are :data:`host.cli.common_opts.EXIT_CODES`; a move that ends failed or
aborted exits with ``move_failed``.
"""

# ruff: noqa: B008  (Typer declares options as parameter defaults)
from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from host.cli.common_opts import EXIT_CODES, echo_json, fail, run_cli

__all__ = ["register"]

_HOST_OPT = typer.Option(
    None, "--host", envvar="LSCTL_HOST", help="Host URL (default http://127.0.0.1:8000)."
)
_TOKEN_OPT = typer.Option(
    None, "--token", envvar="LSCTL_TOKEN", help="Bearer token (default: the host's token file)."
)
_TARGET_OPT = typer.Option(
    None,
    "--target",
    envvar="LSCTL_TARGET",
    help="Stage id (optional with one target online; also `lsctl --target ID ...`).",
)
_JSON_OPT = typer.Option(False, "--json", help="Print one JSON object.")


def _client(host: str | None, token: str | None) -> Any:
    from host.http_client import HostClient

    return HostClient(host, token)


def _progress(rec: dict[str, Any], shown: dict[str, str]) -> None:
    """One stderr line per change of state/phase (a long wait shows where it is)."""
    label = rec["state"] + (f" ({rec['phase']})" if rec.get("phase") else "")
    if shown.get("label") != label:
        shown["label"] = label
        typer.echo(f"  move {rec['id']}: {label}", err=True)


def _fmt(value: Any, unit: str = "", digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}{unit}"
    return f"{value}{unit}"


runs_app = typer.Typer(help="Runs in the host's store.", no_args_is_help=True)


def up(
    port: int = typer.Option(8000, "--port", help="HTTP port of the host."),
    data_dir: Path | None = typer.Option(None, "--data-dir", help="target/, host/, logs/."),
    zenoh: str = typer.Option("tcp/127.0.0.1:7447", "--zenoh", help="Target's endpoint."),
    virtual_clock: bool = typer.Option(False, "--virtual-clock", help="Sim as fast as CPU."),
    stage_id: str = typer.Option("sim1", "--stage-id", help="Id of the simulated stage."),
) -> None:
    """Start a simulated target and the host on loopback, until Ctrl-C."""
    from host.core.config import default_data_dir
    from host.core.security import ensure_token
    from host.stack import LocalStack, StackConfig

    def _run() -> None:
        root = Path(data_dir) if data_dir is not None else default_data_dir()
        zport = _endpoint_port(zenoh)
        token = ensure_token(os.environ.get("LSCTL_TOKEN"), root / "host" / "token")
        cfg = StackConfig(
            data_dir=root,
            http_port=port,
            zenoh_port=zport,
            stage_id=stage_id,
            virtual_clock=virtual_clock,
            token=token,
        )
        stack = LocalStack(cfg)
        signal.signal(signal.SIGTERM, _raise_interrupt)  # kill PID stops both as Ctrl-C
        typer.echo(
            f"starting target {stage_id} on {stack.zenoh_endpoint} and the host ...", err=True
        )
        try:
            stack.start()
            typer.echo(
                f"lsctl up: {stack.base_url}  (docs {stack.base_url}/docs, live "
                f"page {stack.base_url}/)",
                err=True,
            )
            typer.echo(
                f"token file: {root / 'host' / 'token'} "
                f"(other shells: export LSCTL_DATA_DIR={root / 'host'})",
                err=True,
            )
            typer.echo("Ctrl-C stops both.", err=True)
            while True:
                time.sleep(0.5)
                for name, proc in stack._procs.items():
                    if proc.poll() is not None:
                        fail(f"{name} exited with {proc.returncode}; logs in {root / 'logs'}")
        except KeyboardInterrupt:
            typer.echo("stopping ...", err=True)
        finally:
            stack.stop()

    run_cli(_run)


def host_cmd(
    config: Path | None = typer.Option(None, "--config", help="YAML settings file."),
    port: int | None = typer.Option(None, "--port", help="HTTP port (default 8000)."),
    zenoh: str | None = typer.Option(None, "--zenoh", help="Endpoint(s) to connect to."),
    data_dir: Path | None = typer.Option(None, "--data-dir", help="Registry, runs, reports."),
    bind: str | None = typer.Option(None, "--bind", help="Bind address (needs a token)."),
) -> None:
    """Serve the host's REST API (same as ``python -m host``)."""
    from host.__main__ import serve
    from host.core.config import load_settings

    settings = run_cli(
        lambda: load_settings(config, port=port, zenoh=zenoh, data_dir=data_dir, bind_host=bind)
    )
    serve(settings)


def deploy(
    file: Path = typer.Argument(..., exists=True, dir_okay=False, help="YAML file(s)."),
    target: str | None = _TARGET_OPT,
    host: str | None = _HOST_OPT,
    token: str | None = _TOKEN_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """Upload the file's controller/shaper/plant/limits to the registry and deploy them."""
    with _client(host, token) as c:
        result = run_cli(lambda: c.deploy_file(file, target))
    if as_json:
        echo_json(result)
        return
    for item in result["uploaded"]:
        typer.echo(
            f"uploaded {item['kind']} {item['name']}"
            + (" (new)" if item["created"] else " (replaced)")
        )
    active = ", ".join(f"{k}={v}" for k, v in result["active"].items())
    typer.echo(f"deployed on {result['target']}: {active}")


def move(
    to: float = typer.Option(..., "--to", help="Final position (m)."),
    profile: str = typer.Option(
        "ramp", "--profile", help="ramp | trapezoid | scurve | hold | step (open loop)."
    ),
    shaper: str | None = typer.Option(None, "--shaper", help="Shaper name (none: unshaped)."),
    velocity: float | None = typer.Option(None, "--velocity", help="Peak velocity (m/s)."),
    accel: float | None = typer.Option(None, "--accel", help="Acceleration (m/s^2)."),
    jerk: float | None = typer.Option(None, "--jerk", help="Jerk (m/s^3), scurve."),
    dwell: float | None = typer.Option(None, "--dwell", help="Recording after arrival (s)."),
    tag: str | None = typer.Option(None, "--tag", help="Label stored with the run."),
    tip_mass: float | None = typer.Option(None, "--tip-mass", help="Sim tip mass (kg)."),
    voltage: float | None = typer.Option(
        None, "--voltage", help="Open-loop step voltage (V; sign = direction), with step."
    ),
    step_s: float = typer.Option(
        1.0, "--step-s", help="Longest open-loop step (s); it also ends at --to."
    ),
    wait: bool = typer.Option(False, "--wait", help="Wait for the end, print metrics."),
    timeout: float = typer.Option(300.0, "--timeout", help="Longest wait (s)."),
    target: str | None = _TARGET_OPT,
    host: str | None = _HOST_OPT,
    token: str | None = _TOKEN_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """Start a move (and with --wait follow it to done/failed/aborted)."""
    fields = {
        "profile": profile,
        "velocity_m_s": velocity,
        "accel_m_s2": accel,
        "jerk_m_s3": jerk,
        "dwell_s": dwell,
        "tag": tag,
        "tip_mass_kg": tip_mass,
    }
    fields = {k: v for k, v in fields.items() if v is not None}
    fields["shaper"] = shaper
    if voltage is not None:
        fields["step"] = {"voltage_v": voltage, "duration_s": step_s}
    with _client(host, token) as c:
        started = run_cli(lambda: c.start_move(to, target=target, **fields))
        if not wait:
            if as_json:
                echo_json(started)
            else:
                typer.echo(f"move {started['id']} {started['state']} (run {started['run_id']})")
            return
        shown: dict[str, str] = {}
        rec = run_cli(
            lambda: c.wait_move(
                started["id"],
                timeout_s=timeout,
                progress=None if as_json else (lambda r: _progress(r, shown)),
            )
        )
    if as_json:
        echo_json(rec)
    else:
        typer.echo(
            f"move {rec['id']}: {rec['state']}"
            + (f" ({rec['reason']})" if rec.get("reason") else "")
        )
        typer.echo(
            f"run {rec['run_id']}"
            + (" stored" if rec["run_stored"] else f" not stored: {rec['run_error']}")
        )
        for key, value in sorted((rec.get("metrics") or {}).items()):
            typer.echo(f"  {key:28s} {_fmt(value)}")
    if rec["state"] != "done":
        raise typer.Exit(EXIT_CODES["move_failed"])


def status(
    target: str | None = _TARGET_OPT,
    host: str | None = _HOST_OPT,
    token: str | None = _TOKEN_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """The target's state, position, active files and loop timing."""
    with _client(host, token) as c:
        st = run_cli(lambda: c.status(target))
    if as_json:
        echo_json(st)
        return
    timing = st.get("timing") or {}
    late, tet = timing.get("lateness_us") or {}, timing.get("tet_us") or {}
    typer.echo(f"{st['stage_id']}: {st['state']}  position {_fmt(st.get('position_m'), ' m')}")
    if st.get("fault"):
        typer.echo(f"  fault: {st['fault'].get('code')}: {st['fault'].get('message')}")
    if st.get("move"):
        typer.echo(f"  moving: {st['move'].get('move_id')}")
    if st.get("last_move"):
        lm = st["last_move"]
        typer.echo(f"  last move: {lm.get('move_id')} {lm.get('state')} {lm.get('reason', '')}")
    active = ", ".join(f"{k}={v}" for k, v in (st.get("active") or {}).items())
    typer.echo(f"  active: {active}")
    typer.echo(
        f"  ticks {timing.get('ticks')}  overruns {timing.get('overruns')}  "
        f"lateness p50/p99/max {_fmt(late.get('p50'))}/{_fmt(late.get('p99'))}/"
        f"{_fmt(late.get('max'))} us  TET p50/p99/max {_fmt(tet.get('p50'))}/"
        f"{_fmt(tet.get('p99'))}/{_fmt(tet.get('max'))} us"
    )


def tail(
    target: str | None = _TARGET_OPT,
    count: int | None = typer.Option(None, "--count", help="Stop after N lines."),
    host: str | None = _HOST_OPT,
    token: str | None = _TOKEN_OPT,
    as_json: bool = typer.Option(False, "--json", help="One JSON object per line."),
) -> None:
    """Live telemetry lines (~50 Hz): t, reference, position, tip deflection, u.

    A dropped connection is resumed where it stopped (SSE ``Last-Event-ID``);
    points the host could not deliver are reported on stderr, never skipped
    silently.
    """
    import json

    def _run() -> None:
        n = 0
        with _client(host, token) as c:
            if not as_json:
                typer.echo(
                    f"{'target':10s} {'t_s':>10s} {'ref_m':>10s} {'base_m':>10s} "
                    f"{'defl_mm':>9s} {'u_v':>7s}"
                )
            for event in c.telemetry(target, reconnect=True):
                gap = event.get("gap")
                if gap:
                    typer.echo(
                        f"{event['target']}: {gap.get('lost_points')} points lost "
                        f"(seq {gap.get('from_seq')}..{gap.get('to_seq')})",
                        err=True,
                    )
                for p in event["points"]:
                    if as_json:
                        typer.echo(json.dumps({"target": event["target"], **p}))
                    else:
                        defl = p.get("defl_m")
                        typer.echo(
                            f"{event['target']:10s} {p['t_s']:10.3f} "
                            f"{_fmt(p.get('ref_m'), digits=6):>10s} "
                            f"{_fmt(p.get('base_m'), digits=6):>10s} "
                            f"{'-' if defl is None else f'{defl * 1e3:9.3f}':>9s} "
                            f"{_fmt(p.get('u_v'), digits=3):>7s}"
                        )
                    n += 1
                    if count is not None and n >= count:
                        return

    with contextlib.suppress(KeyboardInterrupt):
        run_cli(_run)


def _target_verb(verb: str, doc: str) -> Callable[..., None]:
    """A command calling ``HostClient.<verb>(target)`` and printing each target's result."""

    def cmd(
        target: str | None = _TARGET_OPT,
        host: str | None = _HOST_OPT,
        token: str | None = _TOKEN_OPT,
        as_json: bool = _JSON_OPT,
    ) -> None:
        with _client(host, token) as c:
            result = run_cli(lambda: getattr(c, verb)(target))
        if as_json:
            echo_json(result)
        else:
            for item in result.get("targets", [result]):
                typer.echo(f"{verb} {item['target']}: {item['result']}")

    cmd.__doc__ = doc
    return cmd


stop = _target_verb("stop", "Controlled stop of the move in progress (it ends aborted).")
estop = _target_verb(
    "estop", "E-stop: FAULT, output 0, amplifier off (all online targets by default)."
)
reset = _target_verb("reset", "Leave FAULT (ACTIVE again, holding the current position).")


@runs_app.command("list")
def runs_list(
    host: str | None = _HOST_OPT,
    token: str | None = _TOKEN_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """Runs in the host's store, newest first."""
    with _client(host, token) as c:
        runs = run_cli(c.runs_list)
    if as_json:
        echo_json({"runs": runs})
        return
    typer.echo(f"{'run_id':48s} {'stage':8s} {'size_kB':>8s} {'vib_mm':>8s}  tag")
    for r in runs:
        vib = (r.get("metrics") or {}).get("residual_vibration_m")
        typer.echo(
            f"{r['run_id']:48s} {r['stage_id']:8s} {r['size_bytes'] / 1e3:8.1f} "
            f"{'-' if vib is None else f'{vib * 1e3:8.3f}':>8s}  {r.get('tag') or ''}"
        )


@runs_app.command("pull")
def runs_pull(
    run_id: str = typer.Argument(..., help="Run id (lsctl runs list)."),
    out: Path = typer.Option(Path("."), "--out", help="Directory to write RUN_ID.mcap in."),
    host: str | None = _HOST_OPT,
    token: str | None = _TOKEN_OPT,
    as_json: bool = _JSON_OPT,
) -> None:
    """Download a run's MCAP file (SHA-256 checked)."""
    with _client(host, token) as c:
        path = run_cli(lambda: c.runs_pull(run_id, out))
    if as_json:
        echo_json({"run_id": run_id, "path": str(path)})
    else:
        typer.echo(str(path))


@runs_app.command("recover")
def runs_recover(
    file: Path = typer.Argument(..., exists=True, dir_okay=False, help="Truncated MCAP."),
    out: Path | None = typer.Option(None, "--out", help="Write the recovered file here."),
) -> None:
    """Rewrite a run file a crash left truncated (python -m target.runfiles.recover)."""
    args = [sys.executable, "-m", "target.runfiles.recover", str(file)]
    if out is not None:
        args += ["--out", str(out)]
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, args)


def register(app: typer.Typer) -> None:
    """Add this module's commands to the ``lsctl`` app."""
    app.add_typer(runs_app, name="runs")
    app.command("up")(up)
    app.command("host")(host_cmd)
    app.command("deploy")(deploy)
    app.command("move")(move)
    app.command("status")(status)
    app.command("tail")(tail)
    app.command("stop")(stop)
    app.command("estop")(estop)
    app.command("reset")(reset)


def _raise_interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def _endpoint_port(endpoint: str) -> int:
    """Port of a ``tcp/127.0.0.1:7447`` endpoint (loopback only for ``lsctl up``)."""
    from common.errors import ValidationError

    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or host not in ("127.0.0.1", "localhost") or not port.isdigit():
        raise ValidationError(
            f"--zenoh {endpoint!r}: lsctl up runs on loopback, give tcp/127.0.0.1:<port>",
            field="zenoh",
        )
    return int(port)
