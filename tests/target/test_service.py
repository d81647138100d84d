"""The target process over real Zenoh on loopback: commands, telemetry, runs.

Every test talks to ``python -m target`` (sim stage, on a free port) from a Zenoh peer
session in the pytest process (multicast scouting off). A test that reads the target from
its start (tick count, first sequence number, real time, a kill) starts its own; the
others share one virtual-clock target (``shared_target``), put back to its start-up
deployment, ACTIVE and idle, before each of them.
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from common.wire import FLAG_BITS, encode_json
from tests.target.conftest import example_docs, fetch_run, read_run

REC = FLAG_BITS["recording"]
FAULT = FLAG_BITS["fault"]
AMP = FLAG_BITS["amp_enabled"]

SEED_MOVE = {"position_m": 1.0, "profile": "ramp", "velocity_m_s": 1.0, "dwell_s": 3.0}


def _contiguous(samples: np.ndarray) -> bool:
    return bool(len(samples)) and bool(np.all(np.diff(samples["seq"].astype(np.int64)) == 1))


def test_seed_move_end_to_end(target, tmp_path):
    _tp, client = target
    tel = client.subscribe_telemetry()
    time.sleep(0.5)  # let the subscription reach the target before it ticks
    assert "pid" in client.status()["recorder"]  # the recorder runs in its own process
    deployed = client.call("deploy", example_docs("seed-pd.yaml", "pickplace.yaml"))
    assert deployed["active"]["shaper"] == "pickplace"
    assert deployed["active"]["controller"] == "seed-pd"
    started = client.call("move", {**SEED_MOVE, "move_id": "seed1", "shaper": "pickplace"})
    assert started["run_id"].startswith("t1-") and started["run_id"].endswith("-seed1")
    last = client.wait_move("seed1")
    assert last["state"] == "done", last
    time.sleep(0.3)
    got = tel.samples()
    assert _contiguous(got), "telemetry has a sequence gap"
    assert got["seq"][0] == 0  # virtual clock: no tick before the move
    recorded_tel = got[(got["flags"] & REC) != 0]
    # The move: 1 s ramp + 747 ms shaper + 3 s dwell at 1 kHz.
    assert len(recorded_tel) == 1000 + 747 + 3000

    path = fetch_run(client, started["run_id"], tmp_path / "run.mcap")
    samples, events, meta, n_json = read_run(path)
    assert samples.tobytes() == recorded_tel.tobytes()  # the same samples, bit for bit
    assert n_json == len(samples)  # the per-sample viewable channel too
    assert meta["move_id"] == "seed1" and meta["stage_id"] == "t1"
    assert "2612.5" in meta["controller"] and "pickplace" in meta["shaper"]
    assert json.loads(meta["move"])["velocity_m_s"] == 1.0
    assert meta["sample_rate_hz"] == "1000.0"
    types = [e["type"] for e in events]
    assert types[:1] == ["move_start"] and "move_end" in types
    # the reference arrives at 1 m and the stage follows it there
    assert samples["ref_m"][-1] == pytest.approx(1.0, abs=1e-9)
    assert samples["base_m"][-1] == pytest.approx(1.0, abs=0.01)


def test_run_metadata_follows_each_deployment(shared_target, tmp_path):
    """The files' YAML in run metadata is dumped once per deployment (target/service.py
    ``_active_yaml``): every move's run must still carry the files active for it."""
    _tp, client = shared_target
    docs = example_docs("seed-pd.yaml", "pickplace.yaml")
    client.call("deploy", docs)
    gains = []
    for k, gain in enumerate((2750.0, 2000.0)):
        ctl = {**docs["controller"], "name": f"pd{k}", "num": [gain, -0.95 * gain]}
        client.call("deploy", {"controller": ctl})
        for shaped in (False, True):
            move_id = f"md{k}{int(shaped)}"
            goal = 0.01 * (2 * k + int(shaped) + 1)
            move = {"position_m": goal, "velocity_m_s": 1.0, "dwell_s": 0.0, "move_id": move_id}
            started = client.call("move", {**move, "shaper": "pickplace" if shaped else None})
            assert client.wait_move(move_id)["state"] == "done"
            *_, meta, _n = read_run(
                fetch_run(client, started["run_id"], tmp_path / f"{move_id}.mcap")
            )
            gains.append((meta["controller"], meta["shaper"]))
    for (ctl_yaml, shaper_yaml), name, gain, shaped in zip(
        gains,
        ("pd0", "pd0", "pd1", "pd1"),
        (2750.0, 2750.0, 2000.0, 2000.0),
        (False, True, False, True),
        strict=True,
    ):
        assert f"name: {name}" in ctl_yaml and str(gain) in ctl_yaml
        assert ("pickplace" in shaper_yaml) is shaped


def test_status_carries_the_active_limits_a_host_checks_moves_against(shared_target):
    """host.deploy.known_limits reads status ``limits_file``: a host must check a move
    against the limits the target enforces, not the defaults."""
    from host.deploy import known_limits

    _tp, client = shared_target
    wide = {"kind": "limits", "name": "wide", "travel_min_m": -0.05, "travel_max_m": 2.5}
    client.call("deploy", {"limits": wide})
    status = client.call("status")
    assert status["active"]["limits"] == "wide"
    assert status["limits_file"]["travel_max_m"] == 2.5
    assert known_limits(status).travel_max_m == 2.5
    client.call("deploy", {"limits": {**wide, "name": "tight", "travel_max_m": 0.3}})
    assert known_limits(client.call("status")).travel_max_m == 0.3


@pytest.mark.slow
def test_real_time_move_has_every_sample(target_factory, tmp_path):
    _tp, client = target_factory(virtual=False, name="rt")
    tel = client.subscribe_telemetry()
    time.sleep(0.5)
    started = client.call(
        "move", {"move_id": "rt1", "position_m": 0.3, "velocity_m_s": 1.0, "dwell_s": 0.5}
    )
    assert client.wait_move("rt1")["state"] == "done"
    time.sleep(0.3)
    got = tel.samples()
    assert _contiguous(got)
    rec = got[(got["flags"] & REC) != 0]
    assert len(rec) == 300 + 500
    st = client.status()
    assert st["timing"]["ticks"] > 1000
    assert set(st["timing"]["lateness_us"]) == {"p50", "p99", "max"}
    samples, *_ = read_run(fetch_run(client, started["run_id"], tmp_path / "rt.mcap"))
    assert samples.tobytes() == rec.tobytes()
    assert np.all(samples["tet_us"] > 0)  # measured on real time (0 on the virtual clock)


def test_invalid_uploads_are_refused_and_change_nothing(shared_target):
    _tp, client = shared_target
    client.call("deploy", example_docs("seed-pd.yaml", "pickplace.yaml"))
    before = client.status()["active"]
    seed = example_docs("seed-pd.yaml")["controller"]

    def refused(payload, err_type: str, *needles: str) -> None:
        result = client.session.get(
            "lsctl/t1/cmd/deploy",
            payload=payload if isinstance(payload, bytes) else encode_json(payload),
        )
        reply = json.loads(next(iter(result)).ok.payload.to_bytes())
        assert reply["ok"] is False
        assert reply["error"]["type"] == err_type, reply
        for needle in needles:
            assert needle in reply["error"]["message"], reply
        assert client.status()["active"] == before

    # Unstable: the seed's PD with its sign flipped is positive feedback (one real
    # closed-loop pole outside the unit circle, by common.models.check_stability).
    unstable = {**seed, "name": "hot", "num": [-2750.0, 2612.5]}
    refused({"controller": unstable}, "UnstableError", "unstable", "|z|")
    # A custom shaper whose amplitudes sum to 0.9.
    bad_shaper = {
        "kind": "shaper",
        "name": "lossy",
        "modes": [
            {
                "method": "custom",
                "impulses": [{"time_s": 0, "amplitude": 0.5}, {"time_s": 0.2, "amplitude": 0.4}],
            }
        ],
    }
    refused({"shaper": bad_shaper}, "ValidationError", "sum")
    # NaN coefficients (not JSON; refused by the decoder before any schema).
    nan_payload = (
        b'{"controller": {"kind": "controller", "name": "n", "num": [NaN, 1], "den": [1, 0]}}'
    )
    refused(nan_payload, "ValidationError", "NaN")
    # Unknown keys, at the top and inside a file.
    refused({"controler": seed}, "ValidationError", "controler", "unknown key")
    refused({"controller": {**seed, "gain": 3}}, "ValidationError", "gain", "unknown key")
    # All or nothing: a good controller with a bad shaper deploys neither.
    good = {**seed, "name": "seed-pd-2"}
    refused({"controller": good, "shaper": bad_shaper}, "ValidationError", "sum")
    # Moves the target cannot run are refused with the reason, nothing starts.
    with pytest.raises(Exception, match="travel"):
        client.call("move", {"move_id": "far", "position_m": 2.0})
    with pytest.raises(Exception, match="not deployed"):
        client.call("move", {"move_id": "x", "position_m": 0.1, "shaper": "other"})
    assert client.status()["move"] is None


@pytest.mark.slow
def test_estop_and_host_lost_over_zenoh(target_factory, tmp_path):
    # Real time, so the host's disappearance lands mid-move whatever the machine's load.
    _tp, client = target_factory(virtual=False, name="t1")
    host = client.declare_host("h1")
    client.wait_status(lambda s: "h1" in s["hosts"], timeout_s=10)  # the target sees it
    slow = {"position_m": 1.0, "velocity_m_s": 0.4, "dwell_s": 0.5, "host_id": "h1"}
    started = client.call("move", {**slow, "move_id": "wd1"})  # 3 s
    time.sleep(0.2)
    host.undeclare()  # the host disappears mid-move; default watchdog: stop after 1 s
    st = client.wait_status(lambda s: s["state"] == "FAULT", timeout_s=30)
    assert st["fault"]["code"] == "host_lost"
    assert st["u_v"] == 0.0 and st["amp_enabled"] is False
    assert client.wait_move("wd1")["state"] == "aborted"
    samples, events, *_ = read_run(fetch_run(client, started["run_id"], tmp_path / "wd.mcap"))
    faults = [e for e in events if e["type"] == "fault"]
    assert [f["code"] for f in faults] == ["host_lost"]
    k = int(np.flatnonzero(samples["flags"] & FAULT)[0])
    assert samples["u_v"][k] == 0.0 and not samples["flags"][k] & AMP

    assert client.call("reset")["state"] == "ACTIVE"
    started = client.call("move", {**slow, "move_id": "es1", "host_id": None})
    time.sleep(0.2)
    assert client.call("estop")["state"] == "FAULT"
    st = client.status()
    assert st["fault"]["code"] == "estop" and st["amp_enabled"] is False
    assert client.wait_move("es1")["state"] == "failed"
    samples, events, *_ = read_run(fetch_run(client, started["run_id"], tmp_path / "es.mcap"))
    assert [e["code"] for e in events if e["type"] == "fault"] == ["estop"]
    k = int(np.flatnonzero(samples["flags"] & FAULT)[0])
    assert samples["u_v"][k] == 0.0 and not samples["flags"][k] & AMP
    with pytest.raises(Exception, match="FAULT"):
        client.call("move", {"move_id": "no", "position_m": 0.0})


@pytest.mark.slow
def test_kill9_during_a_move_loses_at_most_the_last_second(tmp_path):
    import zenoh

    from tests.target.conftest import (
        TargetClient,
        client_config,
        start_target_process,
        wait_alive,
    )

    data = tmp_path / "k"
    tp = start_target_process(data, virtual=False, stage_id="k9")
    session = zenoh.open(client_config(tp.endpoint))
    try:
        wait_alive(session, "k9")
        client = TargetClient(session, "k9")
        tel = client.subscribe_telemetry()
        time.sleep(0.3)
        started = client.call(
            "move", {"move_id": "k1", "position_m": 1.0, "velocity_m_s": 0.25, "dwell_s": 1.0}
        )
        time.sleep(2.5)
        tp.kill(signal.SIGKILL)  # mid-ramp, no chance to close the file
        got = tel.samples()
        client.close()
    finally:
        session.close()
        tp.kill()
    recorded = got[(got["flags"] & REC) != 0]
    assert len(recorded) > 2000  # the loop really was in the move for > 2 s

    # A restart serves the run: closed by the recorder's own process when the
    # target's pipe broke, or (if that died too) recovered from disk at start-up.
    tp2 = start_target_process(data, virtual=True, stage_id="k9")
    session = zenoh.open(client_config(tp2.endpoint))
    try:
        wait_alive(session, "k9")
        client = TargetClient(session, "k9")
        listing = {r["run_id"]: r for r in client.call("runs")["runs"]}
        assert listing[started["run_id"]]["complete"] is True
        path = fetch_run(client, started["run_id"], tmp_path / "recovered.mcap")
    finally:
        session.close()
        tp2.kill(signal.SIGTERM)
    samples, events, meta, _ = read_run(path)
    assert meta["move_id"] == "k1"
    assert events[0]["type"] == "move_start"
    assert _contiguous(samples) and samples["seq"][0] == recorded["seq"][0]
    # at most the last second (1000 samples at 1 kHz) is lost...
    assert samples["seq"][-1] >= recorded["seq"][-1] - 1000
    # ...and what is kept is exactly what was streamed
    n = len(samples)
    assert samples.tobytes() == recorded[:n].tobytes()


def test_runs_ack_and_chunk_errors(shared_target, tmp_path):
    _tp, client = shared_target
    started = client.call("move", {"move_id": "a1", "position_m": 0.1, "dwell_s": 0.2})
    client.wait_move("a1")
    run_id = started["run_id"]
    listing = {r["run_id"]: r for r in client.call("runs")["runs"]}
    assert listing[run_id]["complete"] is True and listing[run_id]["move_id"] == "a1"
    fetch_run(client, run_id, tmp_path / "a1.mcap", chunk=4096)  # many small chunks
    replies = list(
        client.session.get(
            f"lsctl/t1/runs/{run_id}", payload=encode_json({"offset": 0, "length": 2 << 20})
        )
    )
    err = json.loads(replies[0].err.payload.to_bytes())
    assert err["error"]["type"] == "ValidationError" and "length" in err["error"]["message"]
    assert client.call("ack", {"run_id": run_id})["run_id"] == run_id
    assert run_id not in {r["run_id"] for r in client.call("runs")["runs"]}


def test_lsctl_target_execs_python_m_target():
    import subprocess
    import sys
    from pathlib import Path

    lsctl = Path(sys.executable).with_name("lsctl")
    out = subprocess.run([str(lsctl), "target", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    assert "python -m target" in out.stdout and "--virtual-clock" in out.stdout


def test_recorder_as_a_thread_records_the_same(target_factory, tmp_path):
    # recorder_process: false keeps the recorder in the target's process (a thread).
    cfg = tmp_path / "target.yaml"
    cfg.write_text("kind: target\nrecorder_process: false\n")
    _tp, client = target_factory(extra=["--config", str(cfg)], name="thr")
    assert "pid" not in client.status()["recorder"]  # not the child-process proxy
    tel = client.subscribe_telemetry()
    time.sleep(0.5)
    started = client.call("move", {"move_id": "th1", "position_m": 0.2, "dwell_s": 0.3})
    assert client.wait_move("th1")["state"] == "done"
    time.sleep(0.3)
    got = tel.samples()
    rec = got[(got["flags"] & REC) != 0]
    samples, *_ = read_run(fetch_run(client, started["run_id"], tmp_path / "th.mcap"))
    assert len(samples) == 200 + 300 and samples.tobytes() == rec.tobytes()


def test_status_is_published_when_a_move_ends(target_factory, tmp_path):
    # status_period_s 10: a status with the ended move, while the run still records its
    # 1 s dwell, can only be the publication on the move's end (target/publisher.py).
    cfg = tmp_path / "target.yaml"
    cfg.write_text("kind: target\nstatus_period_s: 10\n")
    _tp, client = target_factory(virtual=False, extra=["--config", str(cfg)], name="pubend")
    published = client.subscribe_status()
    time.sleep(1.0)  # past the publisher's first status
    n_before = len(published)
    client.call("move", {"move_id": "e1", "position_m": 0.2, "dwell_s": 1.0})
    deadline = time.monotonic() + 5.0
    ended = []
    while not ended and time.monotonic() < deadline:
        ended = [
            s for s in published[n_before:] if (s.get("last_move") or {}).get("move_id") == "e1"
        ]
        time.sleep(0.01)
    assert ended, f"no status with the ended move within 5 s ({len(published) - n_before} seen)"
    assert ended[0]["last_move"]["state"] == "done"
    assert ended[0]["run_busy"], "published only when the run closed, not when the move ended"


@pytest.mark.parametrize(
    ("recorder_process", "virtual"), [(True, True), (False, True), (True, False)]
)
def test_status_is_published_when_a_run_closes(target_factory, tmp_path, recorder_process, virtual):
    # status_period_s 10: only the publication on a closed run can arrive within the wait.
    # Recorder process: its report thread (virtual clock) or the publisher's poll (real
    # time); in process: the recorder's writer thread.
    cfg = tmp_path / "target.yaml"
    cfg.write_text(
        f"kind: target\nstatus_period_s: 10\nrecorder_process: {str(recorder_process).lower()}\n"
    )
    name = f"pub{int(recorder_process)}{int(virtual)}"
    _tp, client = target_factory(virtual=virtual, extra=["--config", str(cfg)], name=name)
    published = client.subscribe_status()
    time.sleep(1.0)  # past the publisher's first status
    n_before = len(published)
    client.call("move", {"move_id": "p1", "position_m": 0.2, "dwell_s": 0.3})
    deadline = time.monotonic() + 5.0
    closed = []
    while not closed and time.monotonic() < deadline:
        closed = [
            s
            for s in published[n_before:]
            if (s.get("last_move") or {}).get("move_id") == "p1" and not s["run_busy"]
        ]
        time.sleep(0.01)
    assert closed, f"no status with the closed run within 5 s ({len(published) - n_before} seen)"
    assert closed[0]["last_move"]["state"] == "done"
    assert closed[0]["recorder"]["runs_completed"] == 1
