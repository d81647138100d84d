"""Run ids, names and file paths: no traversal, no overwrite of another run.

Against the REST API (every path parameter of the schema that names a file: run
ids, registry names) and the target's commands (``move_id`` → run id, ``ack``).
The run-file queryable with unsafe ids is in tests/target/test_cmd_fuzz.py; the
run index's own refusals in tests/target/test_runstore.py.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import time
from pathlib import Path

import httpx
import pytest

from common.errors import LsctlError
from tests.host.conftest import EXAMPLES, TOKEN
from tests.reliability.conftest import close_observer, observe
from tests.target.conftest import fetch_run

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {TOKEN}"}

#: Path segments as a client could send them (already URL-encoded where it matters).
UNSAFE = [
    "..",
    "%2e%2e",
    "..%2F..%2F..%2Fetc%2Fpasswd",
    "%2Fetc%2Fpasswd",
    "..%5C..%5Cwindows",
    "a%00b",
    ".hidden",
    "a..b",
    "x" * 300,
    "-leading-dash",
    "a%20b",
    "%252e%252e%252f",
]


def _tree(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


@pytest.mark.parametrize(
    "template",
    [
        "/runs/{}",
        "/runs/{}/mcap",
        "/runs/{}/report",
        "/runs/{}/report.json",
        "/controllers/{}",
        "/shapers/{}",
        "/plants/{}",
        "/moves/{}",
    ],
)
def test_unsafe_ids_in_paths_are_refused(sstack, template):
    # http.client sends the path as given (httpx would resolve ".." itself).
    conn = http.client.HTTPConnection("127.0.0.1", sstack.http_port, timeout=10.0)
    try:
        for seg in UNSAFE:
            conn.request("GET", template.format(seg), headers=AUTH)
            r = conn.getresponse()
            text = r.read().decode(errors="replace")
            assert r.status in (404, 422), (template, seg, r.status, text[:200])
            assert "root:" not in text  # /etc/passwd was not read
            if r.status == 422:
                assert json.loads(text)["detail"]["message"]
    finally:
        conn.close()


@pytest.mark.parametrize("kind", ["controller", "shaper", "plant"])
def test_unsafe_names_in_uploads_create_no_file(sstack, kind):
    data_dir = sstack.config.data_dir
    doc = EXAMPLES / {"controller": "seed-pd", "shaper": "pickplace", "plant": "table2"}[kind]
    text = doc.with_suffix(".yaml").read_text()
    name_line = next(line for line in text.splitlines() if line.startswith("name:"))
    before = _tree(data_dir)
    for bad in ("../../evil", "/tmp/evil", "a/b", "..", ".x", "x" * 100, "a\\b", "é"):
        body = text.replace(name_line, f"name: {bad!r}")
        r = httpx.post(
            f"{sstack.base_url}/{kind}s",
            content=body,
            headers={**AUTH, "Content-Type": "application/yaml"},
        )
        assert r.status_code == 422, (bad, r.status_code, r.text[:200])
        assert r.json()["detail"]["field"].endswith("name"), r.json()
    new = _tree(data_dir) - before
    assert not [p for p in new if "registry" in p.parts or "evil" in p.name], new
    assert not Path("/tmp/evil").exists()


def test_a_run_is_never_overwritten_by_a_move_with_the_same_id(sstack, tmp_path):
    """The move id is part of the run id; a second move with the same id must not
    replace the first's file (nor may an unsafe move id build a path)."""
    obs = observe(sstack)
    try:
        st = obs.status()
        if st["state"] == "FAULT":
            obs.call("reset")
        pos = obs.status()["position_m"]
        first = obs.call("move", {"move_id": "dup1", "position_m": pos + 0.01, "dwell_s": 0.05})
        obs.wait_move("dup1")
        kept = fetch_run(obs, first["run_id"], tmp_path / "first.mcap").read_bytes()
        # The same move id again, at once (same second: the same run id would be built).
        try:
            second = obs.call("move", {"move_id": "dup1", "position_m": pos, "dwell_s": 0.05})
        except LsctlError as err:
            second = None
            assert "dup1" in str(err) or "run" in str(err), err
        if second is not None:
            obs.wait_status(
                lambda s: (
                    (s.get("last_move") or {}).get("run_id") == second["run_id"]
                    and s.get("move") is None
                    and not s["run_busy"]
                ),
                30.0,
            )
            assert second["run_id"] != first["run_id"]
        again = fetch_run(obs, first["run_id"], tmp_path / "again.mcap").read_bytes()
        assert hashlib.sha256(again).digest() == hashlib.sha256(kept).digest()
        # Unsafe move ids never become paths.
        for bad in ("../x", "a/b", "..", "x" * 200, "a\x00b", ""):
            with pytest.raises(LsctlError):
                obs.call("move", {"move_id": bad, "position_m": pos})
        # ack of an unsafe or unknown run id deletes nothing.
        before = {r["run_id"] for r in obs.call("runs")["runs"]}
        for bad in ("../" + first["run_id"], first["run_id"] + "/..", "*", first["run_id"] + "x"):
            with pytest.raises(LsctlError):
                obs.call("ack", {"run_id": bad})
        time.sleep(0.1)
        assert {r["run_id"] for r in obs.call("runs")["runs"]} >= before
    finally:
        close_observer(obs)
