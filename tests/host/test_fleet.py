"""One host, three targets, one router: a routed site on loopback.

Every part is a real process (``host.fleet.LocalFleet``): ``python -m host.router``
in router mode, three ``python -m target --virtual-clock`` as Zenoh clients of
it, and ``python -m host`` as another client, so every query, status and
telemetry sample crosses the router. Each target gets its own shaper; moves
on all three run at the same time; each run lands in the host's store under
its own stage; a SIGKILLed target shows offline while the other two go on.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from host.fleet import FleetConfig, LocalFleet
from host.http_client import HostClient

pytestmark = pytest.mark.slow

TOKEN = "fleet-token-0123456789"
STAGES = ["cell-a", "cell-b", "cell-c"]
# One shaper per stage, each a different method at the seed's loaded mode
# (Table 3: 1.829 Hz, zeta 0.0582); any three distinct valid shapers would do.
_LOADED = {"damped_freq_hz": 1.829, "zeta": 0.0582}
SHAPERS = {
    stage: {"name": f"fleet-{method}", "modes": [{"method": method, **_LOADED}]}
    for stage, method in zip(STAGES, ("zv", "zvd", "ei"), strict=True)
}
# A move of 0.1 m: 10 s of target time, ~0.1 s of wall time on the virtual clock.
MOVE = {"velocity_m_s": 0.01, "dwell_s": 0.3}
# The concurrency test's 0.3 m: 150 s of target time. Started from three threads at
# once; whether they overlap in wall time is not checked: on the virtual clock a move
# of 150-500 s ran in less than the spread of the three starts (0.1-0.3 s at 1500x),
# and a 1500 s one was too heavy for the suite (three 1.5 M-sample runs).
SLOW_MOVE = {"velocity_m_s": 0.002, "dwell_s": 0.3}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalFleet]:
    f = LocalFleet(FleetConfig(tmp_path_factory.mktemp("fleet"), STAGES, True, TOKEN))
    with f:
        yield f


@pytest.fixture(scope="module")
def client(fleet: LocalFleet) -> Iterator[HostClient]:
    with HostClient(fleet.base_url, TOKEN, timeout_s=30.0) as c:
        yield c


def _moves(
    client: HostClient, stages: list[str], to_m: float, move: dict | None = None
) -> dict[str, dict]:
    """Start one move per stage, all at once (one thread each), then wait for each."""
    from concurrent.futures import ThreadPoolExecutor

    def start(stage: str) -> dict:
        return client.start_move(
            to_m, target=stage, shaper=SHAPERS[stage]["name"], tag=stage, **(move or MOVE)
        )

    with ThreadPoolExecutor(len(stages)) as pool:
        started = dict(zip(stages, pool.map(start, stages), strict=True))
    return {s: client.wait_move(m["id"], timeout_s=60.0) for s, m in started.items()}


def test_router_carries_three_targets_concurrent_moves(fleet: LocalFleet, client: HostClient):
    targets = {t["id"]: t for t in client.targets()}
    assert sorted(targets) == STAGES
    assert all(targets[s]["online"] for s in STAGES)

    for stage, shaper in SHAPERS.items():
        client.upload("shaper", {"kind": "shaper", **shaper})
        result = client.deploy(stage, shaper=shaper["name"])
        assert result["active"]["shaper"] == shaper["name"]
    # Each deployment is the target's own: the others did not change (/targets shows
    # the last published status, ~10 Hz: give it a few periods).
    want = {s: SHAPERS[s]["name"] for s in STAGES}
    deadline = time.monotonic() + 3.0
    while (active := {t["id"]: t["active"]["shaper"] for t in client.targets()}) != want:
        assert time.monotonic() < deadline, active
        time.sleep(0.05)

    done = _moves(client, STAGES, 0.3, SLOW_MOVE)
    for stage, rec in done.items():
        assert rec["state"] == "done", rec
        assert rec["target"] == stage
        assert rec["run_id"].startswith(f"{stage}-")

    for stage, rec in done.items():
        mine = client.runs_list(target=stage)
        assert [r["run_id"] for r in mine] == [rec["run_id"]], (rec, client.runs_list())
        assert mine[0]["stage_id"] == stage
        # The run file holds this stage's shaper, not a neighbour's.
        from pipelines.io import load_run

        _, meta, _ = load_run(fleet.host_dir / "runs" / f"{rec['run_id']}.mcap")
        assert meta["stage_id"] == stage
        assert yaml.safe_load(meta["shaper"])["name"] == SHAPERS[stage]["name"]
        # 0.3 m reached (1 µm encoder: within a few counts after the dwell).
        assert rec["metrics"]["final_m"] == pytest.approx(0.3, abs=2e-4)
    assert len(client.runs_list()) == 3


def test_cli_selects_a_target_with_global_option(fleet: LocalFleet, monkeypatch):
    """``lsctl --target ID status --json`` asks that stage; without it three are ambiguous."""
    import json

    from typer.testing import CliRunner

    from host.cli.main import app

    monkeypatch.setenv("LSCTL_HOST", fleet.base_url)
    monkeypatch.setenv("LSCTL_TOKEN", TOKEN)
    # The --target callback sets LSCTL_TARGET in this process: setenv first so that
    # monkeypatch restores the variable's original state (unset) after the test.
    monkeypatch.setenv("LSCTL_TARGET", "")
    monkeypatch.delenv("LSCTL_TARGET")
    for stage in STAGES:
        result = CliRunner().invoke(app, ["--target", stage, "status", "--json"])
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout)["stage_id"] == stage
    monkeypatch.delenv("LSCTL_TARGET", raising=False)  # set by the callback above
    result = CliRunner().invoke(app, ["status", "--json"])
    assert result.exit_code == 2 and "3 targets are online" in result.output


def test_host_counts_telemetry_per_stage_through_the_router(fleet: LocalFleet, client: HostClient):
    # Every stage's telemetry reached the host through the router and is accounted
    # for. Virtual clocks stream at ~100x real time, three at once: whether a loaded
    # 2-core machine keeps up with that is load, not correctness, so the count of
    # samples lost is measured at 1 kHz real time by bench/bench_fleet.py (0 lost up
    # to 16 targets) rather than asserted to be 0 here.
    lost = client.health()["telemetry_lost"]
    assert set(STAGES) <= set(lost), lost
    assert all(isinstance(lost[s], int) and lost[s] >= 0 for s in STAGES), lost


def test_killed_target_goes_offline_others_carry_on(fleet: LocalFleet, client: HostClient):
    for shaper in SHAPERS.values():  # the test may run alone
        client.upload("shaper", {"kind": "shaper", **shaper})
    fleet.kill("target-cell-c")
    t0 = time.monotonic()
    seen = fleet.wait_online(["cell-c"], timeout_s=10.0, online=False)
    assert time.monotonic() - t0 < 5.0
    assert seen["cell-a"]["online"] and seen["cell-b"]["online"]
    assert "liveliness" in seen["cell-c"]["reason"] or "status" in seen["cell-c"]["reason"]

    done = _moves(client, ["cell-a", "cell-b"], 0.1)
    assert {s: r["state"] for s, r in done.items()} == {"cell-a": "done", "cell-b": "done"}
    with pytest.raises(Exception, match="offline"):
        client.start_move(0.2, target="cell-c")


def test_restarted_target_keeps_its_history(fleet: LocalFleet, client: HostClient):
    """A target back under the same id: same entry in /targets, its runs still its own."""
    if fleet.procs["target-cell-c"].poll() is None:
        fleet.kill("target-cell-c")
        fleet.wait_online(["cell-c"], timeout_s=10.0, online=False)
    before = [r["run_id"] for r in client.runs_list(target="cell-c")]
    fleet.start_target("cell-c")
    fleet.wait_online(STAGES, timeout_s=30.0)
    client.upload("shaper", {"kind": "shaper", **SHAPERS["cell-c"]})
    rec = _moves(client, ["cell-c"], 0.05)["cell-c"]
    assert rec["state"] == "done", rec
    after = [r["run_id"] for r in client.runs_list(target="cell-c")]
    assert after[1:] == before and after[0] == rec["run_id"]
    assert [t["id"] for t in client.targets()] == STAGES


def test_fleet_dirs_are_per_stage(fleet: LocalFleet):
    # Each target wrote under its own data directory (the run was acked: only the
    # index of what it holds may remain), the host under its own.
    for stage in STAGES:
        assert (fleet.target_dir(stage) / "runs").is_dir()
    assert Path(fleet.host_dir / "runs").is_dir()
