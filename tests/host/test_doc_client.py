"""A client written from docs/wire.md alone, against a real target and host; and a
shaper above Nyquist refused on every path (REST deploy, REST move, Zenoh).

The target (``python -m target``, real-time 1 kHz sim stage) and the host
(``python -m host`` under uvicorn) run as processes on loopback
(``host.stack.LocalStack`` through tests/host/conftest.py). The doc client
(tests/wire_client/doc_client.py) runs as a third process and imports only
zenoh, numpy and the standard library (checked from its source).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.errors import ValidationError
from host.http_client import HostClient
from host.stack import LocalStack
from tests.host.conftest import SHORT_MOVE, TOKEN, kill_stack, start_stack

DOC_CLIENT = Path(__file__).resolve().parents[1] / "wire_client" / "doc_client.py"
#: What the doc client may import: Zenoh, numpy and the standard library it uses.
ALLOWED_IMPORTS = {"__future__", "argparse", "json", "struct", "sys", "threading", "time"}
ALLOWED_IMPORTS |= {"numpy", "zenoh"}
#: A ZV at 600 Hz, above the 500 Hz Nyquist frequency of the 1 kHz loop.
ZV_600 = {"kind": "shaper", "name": "zv600", "modes": [{"method": "zv", "freq_hz": 600.0}]}
NYQUIST_FIELD = "shaper.modes.0.freq_hz"


@pytest.fixture(scope="module")
def rt_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    """A real-time target + host of this module's own (the tests deploy shapers)."""
    s = start_stack(tmp_path_factory.mktemp("doc-stack"))
    yield s
    kill_stack(s)


def test_doc_client_imports_nothing_of_lsctl():
    tree = ast.parse(DOC_CLIENT.read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    assert imported <= ALLOWED_IMPORTS, imported - ALLOWED_IMPORTS


def test_doc_client_against_a_real_target_and_host(rt_stack: LocalStack):
    stage = rt_stack.config.stage_id
    proc = subprocess.Popen(
        [sys.executable, str(DOC_CLIENT), "--connect", rt_stack.zenoh_endpoint, "--stage", stage],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=DOC_CLIENT.parent,
    )
    try:
        first = json.loads(proc.stdout.readline() or "{}")
        assert first.get("ready") is True, (first, proc.stderr.read() if proc.poll() else "")
        with HostClient(rt_stack.base_url, TOKEN, timeout_s=30.0) as http:
            move = http.start_move(0.1, target=stage, **SHORT_MOVE)
            done = http.wait_move(move["id"], timeout_s=60.0)
            assert done["state"] == "done", done
        out, err = proc.communicate(timeout=90.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    result = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0 and result["ok"], (result, err)
    assert result["state"] == "ACTIVE"
    assert result["seq_contiguous"], result
    assert result["encodings_ok"] and result["status_publications"] > 0
    # the move: a 0.1 m ramp at 1 m/s is 100 ticks of reference at 1 kHz (moving), then
    # 0.4 s of dwell; every tick of both is recorded
    assert result["moving_samples"] == 100, result
    assert result["recording_samples"] >= 500, result
    assert result["max_ref_m"] == pytest.approx(0.1, abs=1e-9)
    assert result["deploy_ok"] and result["active_shaper"] == "doc-zv"
    assert result["nyquist_refused"], result
    assert result["nyquist_error"]["field"] == NYQUIST_FIELD
    assert result["wildcard_replies"] == [[f"lsctl/{stage}/cmd/status", "key_expr"]]


def test_shaper_above_nyquist_refused_over_rest_and_zenoh(rt_stack: LocalStack):
    """ZV at 600 Hz at a 1 kHz loop: the registry takes it (it does not know the loop
    rate), the target refuses it on every way it can arrive, naming the field."""
    stage = rt_stack.config.stage_id
    with HostClient(rt_stack.base_url, TOKEN, timeout_s=30.0) as http:
        before = http.status(stage)["active"]
        http.upload("shaper", ZV_600)
        with pytest.raises(ValidationError) as deploy_err:
            http.deploy(stage, shaper="zv600")
        assert deploy_err.value.field == NYQUIST_FIELD
        assert "Nyquist" in deploy_err.value.message and "600" in deploy_err.value.message
        with pytest.raises(ValidationError) as move_err:
            http.start_move(0.1, target=stage, shaper="zv600", **SHORT_MOVE)
        assert move_err.value.field == NYQUIST_FIELD
        # Zenoh, straight to the target (the doc-client test sends it from outside too)
        import zenoh

        from tests.target.conftest import TargetClient, client_config

        with zenoh.open(client_config(rt_stack.zenoh_endpoint)) as session:
            client = TargetClient(session, stage)
            body = json.dumps({"shaper": ZV_600}).encode()
            replies = list(session.get(f"lsctl/{stage}/cmd/deploy", payload=body, timeout=10))
            assert len(replies) == 1
            reply = json.loads(replies[0].ok.payload.to_bytes())
            assert reply["ok"] is False and reply["error"]["field"] == NYQUIST_FIELD
            assert client.status()["active"] == before  # nothing changed
        time.sleep(0.3)
        assert http.status(stage)["active"] == before
