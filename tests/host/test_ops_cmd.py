"""The operator CLI against a real host and target: output, JSON, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from host.cli.common_opts import EXIT_CODES
from host.cli.main import app
from tests.host.conftest import EXAMPLES, TOKEN

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def run(stack):
    runner = CliRunner()
    env = {"LSCTL_HOST": stack.base_url, "LSCTL_TOKEN": TOKEN}

    def _run(*args: str):
        return runner.invoke(app, list(args), env=env)

    return _run


def test_deploy_move_wait_and_runs(run, tmp_path):
    seed = tmp_path / "seed.yaml"
    seed.write_text(
        "\n---\n".join(
            (EXAMPLES / f"{n}.yaml").read_text() for n in ("pickplace", "seed-pd", "table2")
        )
    )
    r = run("deploy", str(seed), "--json")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert {u["kind"] for u in out["uploaded"]} == {"shaper", "controller", "plant"}
    assert out["active"]["shaper"] == "pickplace"

    st = json.loads(run("status", "--json").stdout)
    r = run(
        "move",
        "--to",
        str(st["position_m"] + 0.1),
        "--shaper",
        "pickplace",
        "--dwell",
        "0.4",
        "--wait",
        "--json",
    )
    assert r.exit_code == 0, r.output
    rec = json.loads(r.stdout)
    assert rec["state"] == "done" and rec["metrics"]["residual_vibration_m"] >= 0

    listing = json.loads(run("runs", "list", "--json").stdout)
    assert rec["run_id"] in [x["run_id"] for x in listing["runs"]]
    r = run("runs", "pull", rec["run_id"], "--out", str(tmp_path), "--json")
    assert r.exit_code == 0, r.output
    path = json.loads(r.stdout)["path"]
    assert Path(path).read_bytes()[:8] == b"\x89MCAP0\r\n"  # the MCAP magic

    text = run("status").stdout
    assert "sim1: ACTIVE" in text and "shaper=pickplace" in text


def test_exit_codes(run):
    r = run("move", "--to", "0.2", "--shaper", "nope")
    assert r.exit_code == EXIT_CODES["not_found"] and "nope" in r.output
    r = run("move", "--to", "9")
    assert r.exit_code == EXIT_CODES["usage"] and "travel_max_m" in r.output
    r = run("runs", "pull", "no-such-run")
    assert r.exit_code == EXIT_CODES["not_found"]
    r = run("status", "--target", "ghost")
    assert r.exit_code == EXIT_CODES["not_found"]
    r = run("estop")
    assert r.exit_code == 0 and "estop sim1" in r.output
    r = run("move", "--to", "0.2")
    assert r.exit_code == EXIT_CODES["state"] and "FAULT" in r.output
    assert run("reset").exit_code == 0


def test_an_open_loop_step_from_the_cli(run):
    st = json.loads(run("status", "--json").stdout)
    here = st["position_m"]
    to = here + 0.2 if here < 0.7 else here - 0.2
    volts = "1.5" if to > here else "-1.5"
    r = run("move", "--to", str(to), "--profile", "step", "--voltage", volts,
            "--step-s", "0.4", "--dwell", "0.2", "--wait", "--json")  # fmt: skip
    assert r.exit_code == 0, r.output
    rec = json.loads(r.stdout)
    assert rec["state"] == "done" and rec["request"]["step"]["voltage_v"] == float(volts)
    moved = json.loads(run("status", "--json").stdout)["position_m"] - here
    assert 0.01 < abs(moved) <= 0.21 and (moved > 0) == (to > here)
    r = run("move", "--to", str(to), "--profile", "step")  # no --voltage
    assert r.exit_code == EXIT_CODES["usage"] and "profile step needs step" in r.output


def test_wrong_token_and_unreachable_host(stack):
    runner = CliRunner()
    r = runner.invoke(
        app, ["stop"], env={"LSCTL_HOST": stack.base_url, "LSCTL_TOKEN": "wrong-token-123"}
    )
    assert r.exit_code == EXIT_CODES["error"] and "token refused" in r.output
    r = runner.invoke(app, ["status"], env={"LSCTL_HOST": "http://127.0.0.1:9"})
    assert r.exit_code == EXIT_CODES["error"] and "cannot reach" in r.output


def test_tail_prints_telemetry_lines(run):
    r = run("tail", "--count", "5", "--json")
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 5 and all(x["target"] == "sim1" for x in lines)


def test_tail_without_a_host_fails_instead_of_waiting():
    # tail reconnects a stream that dropped; a host that was never reached is an error
    # (exit 1, as every command), not an endless retry.
    r = CliRunner().invoke(app, ["tail", "--count", "1"], env={"LSCTL_HOST": "http://127.0.0.1:9"})
    assert r.exit_code == EXIT_CODES["error"], r.output
    assert "Connection refused" in r.output


def _lsctl(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    exe = Path(sys.executable).parent / "lsctl"
    return subprocess.run(
        [str(exe), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **(env or {})},
    )


def test_runs_recover_rewrites_a_truncated_file(run, stack, tmp_path):
    listing = json.loads(run("runs", "list", "--json").stdout)["runs"]
    if not listing:
        st = json.loads(run("status", "--json").stdout)
        run("move", "--to", str(st["position_m"] + 0.05), "--dwell", "0.3", "--wait")
        listing = json.loads(run("runs", "list", "--json").stdout)["runs"]
    path = Path(
        json.loads(
            run("runs", "pull", listing[0]["run_id"], "--out", str(tmp_path), "--json").stdout
        )["path"]
    )
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])  # a crash: no footer, a torn chunk
    out = tmp_path / "fixed.mcap"
    r = _lsctl("runs", "recover", str(cut), "--out", str(out))
    assert r.returncode == 0, r.stderr
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        # a short run's /samples chunk may lie in the cut third: count the sample channels
        n = sum(1 for _ in make_reader(f).iter_messages(topics=["/samples", "/batch"]))
    assert n > 0


def test_host_refuses_a_public_bind_without_token(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "host",
            "--bind",
            "0.0.0.0",
            "--port",
            "0",
            "--data-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )
    assert r.returncode == 2 and "not loopback" in r.stderr


def test_up_starts_target_and_host_until_terminated(tmp_path):
    import signal
    import time

    import httpx

    from host.stack import free_port

    port, zport = free_port(), free_port()
    exe = Path(sys.executable).parent / "lsctl"
    proc = subprocess.Popen(
        [
            str(exe),
            "up",
            "--port",
            str(port),
            "--zenoh",
            f"tcp/127.0.0.1:{zport}",
            "--data-dir",
            str(tmp_path),
            "--stage-id",
            "up1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        online = False
        while time.monotonic() < deadline and not online:
            try:
                targets = httpx.get(f"http://127.0.0.1:{port}/targets", timeout=1).json()
                online = any(t["id"] == "up1" and t["online"] for t in targets["targets"])
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        assert online
        assert (tmp_path / "host" / "token").stat().st_mode & 0o077 == 0  # owner only
    finally:
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopping" in err
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://127.0.0.1:{port}/health", timeout=1)
