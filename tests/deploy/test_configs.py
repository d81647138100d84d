"""deploy/: every shipped file parses and says what the README promises.

- Zenoh configs (json5) load with ``zenoh.Config.from_file`` and have the mode
  and the security settings their name promises; the router configs open as
  a router (``lsctl router --config``) and route between clients; the ACL
  router lets the host command a stage and keeps another client to watching
  (certificates made here with ``trustme``, the shipped file's paths pointed
  at them).
- systemd units have the keys the deployment relies on (capabilities and
  limits for SCHED_FIFO and memory locking, restart policy, watchdog, timer),
  and ``systemd-analyze verify`` accepts them where it is installed.
- The example host and target configs load with the project's own config
  classes (``host.core.config.load_settings``, ``target.config.load_config``).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from common.zenoh_config import zenoh_config
from host.core.config import load_settings
from host.router import Router, router_config
from host.stack import free_port
from target.config import load_config

zenoh = pytest.importorskip("zenoh")

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ZENOH = DEPLOY / "zenoh"
SYSTEMD = DEPLOY / "systemd"


def _get(cfg, key: str):
    raw = cfg.get_json(key)
    return json.loads(raw) if isinstance(raw, str) else raw


# --------------------------------------------------------------------------- zenoh


@pytest.mark.parametrize("path", sorted(ZENOH.glob("*.json5")), ids=lambda p: p.name)
def test_every_zenoh_config_parses(path: Path):
    cfg = zenoh.Config.from_file(str(path))
    mode = _get(cfg, "mode")
    if path.name.startswith("router"):
        assert mode == "router"
    elif path.name.startswith("client"):
        assert mode == "client"
        assert _get(cfg, "connect/timeout_ms") == -1  # waits for the router, never exits
    elif path.name.startswith("peer"):
        assert mode == "peer"
    if "tls" in path.name or "acl" in path.name:
        tls = _get(cfg, "transport/link/tls")
        assert tls["root_ca_certificate"].startswith("/etc/lsctl/tls/")
        assert tls["enable_mtls"] is True
    if path.name.startswith("router") and ("tls" in path.name or "acl" in path.name):
        assert all(ep.startswith("tls/") for ep in _get(cfg, "listen/endpoints"))
    if "acl" in path.name:
        acl = _get(cfg, "access_control")
        assert acl["enabled"] is True and acl["default_permission"] == "deny"


def test_every_zenoh_config_keeps_multicast_off_where_it_says_so():
    for name in ("peer.json5", "router.json5", "router-tls.json5", "router-acl.json5"):
        cfg = zenoh.Config.from_file(str(ZENOH / name))
        assert _get(cfg, "scouting/multicast/enabled") is False, name


def _client(endpoint: str, config_file: Path | None = None):
    return zenoh.open(
        zenoh_config(listen=None, connect=[endpoint], base_file=config_file, mode="client")
    )


def _replies(session, key: str, timeout_s: float = 2.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout_s) if r.ok]


def test_router_json5_routes_between_clients():
    """router.json5 as shipped, its listen endpoint moved to a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router([endpoint], ZENOH / "router.json5") as router:
        assert router.listening() == [endpoint]
        a = _client(endpoint, ZENOH / "client.json5")
        b = _client(endpoint, ZENOH / "client.json5")
        try:
            q = a.declare_queryable("lsctl/s1/cmd/status", lambda q: q.reply(q.key_expr, b"ok"))
            time.sleep(0.3)
            assert _replies(b, "lsctl/s1/cmd/status") == [b"ok"]
            q.undeclare()
        finally:
            a.close()
            b.close()


def test_router_config_refuses_bad_input(tmp_path: Path):
    with pytest.raises(ValueError, match="does not exist"):
        router_config(None, tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ValueError, match="router config"):
        router_config(None, bad)
    with pytest.raises(ValueError, match="listen"):
        router_config(["127.0.0.1:7447"])
    loud = tmp_path / "loud.json5"
    loud.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    cfg = router_config(None, loud)  # lsctl router never scouts by multicast
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "scouting/multicast/enabled") is False


@pytest.fixture
def pki(tmp_path: Path) -> Path:
    trustme = pytest.importorskip("trustme")
    d = tmp_path / "tls"
    d.mkdir()
    ca = trustme.CA()
    ca.cert_pem.write_to_path(str(d / "ca.pem"))
    names = {"router": "127.0.0.1", "host": "lsctl-host", "stage": "stage1", "viewer": "viewer"}
    for file, cn in names.items():
        cert = ca.issue_cert("127.0.0.1", "localhost", cn, common_name=cn)
        cert.private_key_pem.write_to_path(str(d / f"{file}.key"))
        cert.cert_chain_pems[0].write_to_path(str(d / f"{file}.pem"))
    return d


def _render(name: str, tls: Path, out: Path, client: str | None = None) -> Path:
    text = (ZENOH / name).read_text()
    if client is not None:
        text = text.replace("/client.", f"/{client}.")
    path = out / f"{client or 'router'}-{name}"
    path.write_text(text.replace("/etc/lsctl/tls/", f"{tls}/"))
    return path


@pytest.mark.slow
def test_acl_router_lets_the_host_command_and_others_only_watch(pki: Path, tmp_path: Path):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_file = _render("router-acl.json5", pki, tmp_path)
    with Router([endpoint], router_file):
        sessions = {
            who: _client(endpoint, _render("client-tls.json5", pki, tmp_path, who))
            for who in ("stage", "host", "viewer")
        }
        try:
            stage, host, viewer = sessions["stage"], sessions["host"], sessions["viewer"]
            q = stage.declare_queryable(
                "lsctl/stage1/cmd/status", lambda q: q.reply(q.key_expr, b'{"ok":true}')
            )
            got: list[bytes] = []
            sub = viewer.declare_subscriber("lsctl/*/telemetry", lambda s: got.append(1))
            time.sleep(0.5)
            assert _replies(host, "lsctl/stage1/cmd/status") == [b'{"ok":true}']
            assert _replies(viewer, "lsctl/stage1/cmd/status", timeout_s=1.0) == []
            for _ in range(5):
                stage.put("lsctl/stage1/telemetry", b"x")
            time.sleep(0.5)
            assert len(got) == 5  # the viewer watches
            q.undeclare()
            sub.undeclare()
        finally:
            for s in sessions.values():
                s.close()


# --------------------------------------------------------------------------- systemd


def _unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> values (systemd allows a key more than once)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = out.setdefault(line[1:-1], {})
            continue
        key, _, value = line.partition("=")
        assert section is not None, f"{path.name}: {line!r} before any section"
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def test_target_unit_grants_realtime_and_restarts():
    unit = _unit(SYSTEMD / "lsctl-target@.service")
    svc = unit["Service"]
    assert set(svc["AmbientCapabilities"][0].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert int(svc["LimitRTPRIO"][0]) >= 80  # the config's rt_priority must fit under it
    assert svc["LimitMEMLOCK"] == ["infinity"]
    assert svc["Restart"] == ["on-failure"]
    assert svc["Type"] == ["notify"] and svc["WatchdogSec"][0].endswith("s")
    assert "%i" in svc["ExecStart"][0]
    assert svc["KillSignal"] == ["SIGINT"]  # the target's clean shutdown
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]
    # the target config's default priority fits under the limit
    assert load_config(None, {}).rt_priority <= int(svc["LimitRTPRIO"][0])


def test_host_router_pipeline_units():
    host = _unit(SYSTEMD / "lsctl-host.service")["Service"]
    assert host["Restart"] == ["on-failure"] and "lsctl host" in host["ExecStart"][0]
    router = _unit(SYSTEMD / "lsctl-router.service")["Service"]
    assert "lsctl router" in router["ExecStart"][0]
    pipe = _unit(SYSTEMD / "lsctl-pipeline.service")["Service"]
    assert pipe["Type"] == ["oneshot"] and "pipeline run-once" in pipe["ExecStart"][0]
    timer = _unit(SYSTEMD / "lsctl-pipeline.timer")
    assert timer["Timer"]["Unit"] == ["lsctl-pipeline.service"]
    assert timer["Timer"]["OnUnitActiveSec"] and timer["Install"]["WantedBy"] == ["timers.target"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_units(tmp_path: Path):
    # ExecStart must exist for verify: point it at /bin/true; instantiate the template.
    names = []
    for unit in SYSTEMD.iterdir():
        text = unit.read_text().replace("/opt/lsctl/venv/bin/lsctl", "/bin/true")
        name = unit.name.replace("@.", "@stage1.")
        (tmp_path / name).write_text(text)
        names.append(f"./{name}")
    proc = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *names],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    complaints = [
        line
        for line in (proc.stdout + proc.stderr).splitlines()
        if str(tmp_path) in line or "Unknown" in line
    ]
    assert proc.returncode == 0 and not complaints, proc.stdout + proc.stderr


# --------------------------------------------------------------------------- example configs


@pytest.mark.parametrize("name", ["target.yaml", "target-routed.yaml"])
def test_example_target_configs_load(name: str):
    cfg = load_config(DEPLOY / "config" / name, {})
    assert cfg.kind == "target" and cfg.rate_hz == 1000 and not cfg.virtual_clock
    # /etc/lsctl/zenoh-<name>.json5 is deploy/zenoh/<name>.json5 installed (README)
    shipped = Path(str(cfg.zenoh_config)).name.removeprefix("zenoh-")
    assert (ZENOH / shipped).is_file()
    if name == "target-routed.yaml":
        assert cfg.listen == "" and cfg.connect == ["tcp/cell1-router:7447"]


def test_example_host_configs_load(monkeypatch: pytest.MonkeyPatch):
    for var in ("LSCTL_TOKEN", "LSCTL_CONFIG", "LSCTL_BIND_HOST", "LSCTL_ZENOH"):
        monkeypatch.delenv(var, raising=False)
    local = load_settings(DEPLOY / "config" / "host.yaml")
    assert local.bind_host == "127.0.0.1" and local.zenoh == ["tcp/127.0.0.1:7447"]
    assert local.host_id == "cell1-host"
    # the routed host listens on the LAN: refused without a token, accepted with one
    with pytest.raises(ValueError, match="token"):
        load_settings(DEPLOY / "config" / "host-routed.yaml")
    monkeypatch.setenv("LSCTL_TOKEN", "a-long-enough-token")
    routed = load_settings(DEPLOY / "config" / "host-routed.yaml")
    assert routed.bind_host == "0.0.0.0" and routed.zenoh == ["tcp/cell1-router:7447"]
