"""TLS on the host–target link and Zenoh access control on the target's commands.

The deploy-ready configs ``deploy/zenoh/tls-target.json5``, ``tls-host.json5`` and
``acl-target.json5`` are used as shipped, with only their certificate directory
(``/etc/lsctl/tls/``) pointed at certificates made here (``trustme``): a CA, the
target's server certificate (subjectAltName 127.0.0.1), the host's client
certificate (common name ``lsctl-host``), a dashboard's (``lsctl-viewer``) and a
certificate of an unrelated CA. The target is a real ``python -m target`` process
listening on ``tls/127.0.0.1:PORT`` with ``--zenoh-config``; the peers are Zenoh
sessions in this process (and, in the last test, a real ``python -m host``).
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from common.errors import LsctlTimeoutError, StateError
from common.wire import alive_key, cmd_key, encode_json, run_key, status_key
from common.zenoh_config import zenoh_config
from tests._loop_procs import kill_loop_processes
from tests.target.conftest import (
    EXAMPLES,
    TargetClient,
    free_port,
    start_target_process,
    wait_alive,
)
from tests.target.test_zenoh_io import start_io_node, stop_io_node

trustme = pytest.importorskip("trustme")

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy" / "zenoh"
STAGE = "tls1"


@pytest.fixture
def pki(tmp_path: Path) -> Path:
    """``<tmp>/tls`` with ca.pem, target/host/viewer key+cert, and other-ca.pem."""
    d = tmp_path / "tls"
    d.mkdir()
    ca = trustme.CA()
    ca.cert_pem.write_to_path(str(d / "ca.pem"))
    certs = {
        "target": ca.issue_cert("127.0.0.1", "localhost", common_name="lsctl-target"),
        "host": ca.issue_cert("lsctl-host", common_name="lsctl-host"),
        "viewer": ca.issue_cert("lsctl-viewer", common_name="lsctl-viewer"),
    }
    for name, cert in certs.items():
        cert.private_key_pem.write_to_path(str(d / f"{name}.key"))
        cert.cert_chain_pems[0].write_to_path(str(d / f"{name}.pem"))
    other = trustme.CA()
    other.cert_pem.write_to_path(str(d / "other-ca.pem"))
    stranger = other.issue_cert("lsctl-host", common_name="lsctl-host")
    stranger.private_key_pem.write_to_path(str(d / "stranger.key"))
    stranger.cert_chain_pems[0].write_to_path(str(d / "stranger.pem"))
    return d


def render(name: str, tls_dir: Path, out_dir: Path, **renames: str) -> Path:
    """The shipped config ``name`` with its certificate paths under ``tls_dir``.

    ``renames`` replace certificate file names (``host="viewer"``: the viewer's
    key and certificate in place of the host's).
    """
    text = (DEPLOY / name).read_text()
    assert "/etc/lsctl/tls/" in text
    for old, new in renames.items():
        text = text.replace(f"/{old}.", f"/{new}.")
    text = text.replace("/etc/lsctl/tls/", f"{tls_dir}/")
    path = out_dir / f"{'-'.join(renames.values()) or 'as-shipped'}-{name}"
    path.write_text(text)
    return path


def peer_session(config_file: Path | None, endpoint: str):
    """A peer session from ``config_file`` (or none), multicast off, dialing ``endpoint``."""
    import zenoh

    return zenoh.open(
        zenoh_config(listen=[], connect=[endpoint], base_file=config_file, mode="peer")
    )


def start_tls_target(tmp_path: Path, target_config: Path):
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    tp = start_target_process(
        tmp_path / "target",
        stage_id=STAGE,
        extra=["--zenoh", endpoint, "--zenoh-config", str(target_config)],
    )
    return tp, endpoint


def replies(session, key: str, payload: bytes = b"{}", timeout_s: float = 2.0) -> list:
    return [
        r.ok.payload.to_bytes() if r.ok is not None else r.err.payload.to_bytes()
        for r in session.get(key, payload=payload, timeout=timeout_s)
    ]


def alive_seen(session, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(alive_key(STAGE), timeout=0.5)):
            return True
        time.sleep(0.05)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("target_file", ["tls-target.json5", "acl-target.json5"])
def test_host_with_the_ca_commands_a_tls_target(tmp_path, pki, target_file):
    tp, endpoint = start_tls_target(tmp_path, render(target_file, pki, tmp_path))
    session = peer_session(render("tls-host.json5", pki, tmp_path), endpoint)
    try:
        wait_alive(session, STAGE)
        client = TargetClient(session, STAGE)
        assert client.status()["state"] == "ACTIVE"
        # A move and the transfer of its run: query and reply both cross the TLS link.
        ack = client.call("move", {"move_id": "m1", "position_m": 0.05, "dwell_s": 0.1})
        last = client.wait_move("m1")
        assert last["state"] == "done"
        run = {r["run_id"]: r for r in client.call("runs")["runs"]}[ack["run_id"]]
        chunk = replies(
            session, run_key(STAGE, ack["run_id"]), encode_json({"offset": 0, "length": 8})
        )
        assert chunk == [b"\x89MCAP0\r\n"]  # the MCAP magic
        assert run["complete"] and run["sha256"]
    finally:
        session.close()
        tp.kill(signal.SIGTERM)


@pytest.mark.slow
def test_peers_without_the_ca_or_without_a_certificate_cannot_connect(tmp_path, pki):
    tp, endpoint = start_tls_target(tmp_path, render("tls-target.json5", pki, tmp_path))
    try:
        ok = peer_session(render("tls-host.json5", pki, tmp_path), endpoint)
        try:
            assert alive_seen(ok, 10.0)  # the control: the same target is reachable
        finally:
            ok.close()
        # A host that trusts another CA (and presents that CA's "lsctl-host"
        # certificate), a plain TCP peer on the TLS port, and a TLS peer with the
        # right CA but no client certificate (mTLS).
        other_ca = render("tls-host.json5", pki, tmp_path, ca="other-ca", host="stranger")
        no_cert = tmp_path / "no-cert.json5"
        tls = {"root_ca_certificate": str(pki / "ca.pem")}
        no_cert.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
        for name, conf, ep in (
            ("other CA", other_ca, endpoint),
            ("plain tcp", None, endpoint.replace("tls/", "tcp/")),
            ("no client certificate", no_cert, endpoint),
        ):
            s = peer_session(conf, ep)
            try:
                assert not alive_seen(s, 1.5), name
                assert list(s.info.peers_zid()) == [], name
                assert replies(s, cmd_key(STAGE, "status"), timeout_s=1.0) == [], name
            finally:
                s.close()
    finally:
        tp.kill(signal.SIGTERM)


@pytest.mark.slow
def test_acl_lets_only_the_host_command_the_target(tmp_path, pki):
    tp, endpoint = start_tls_target(tmp_path, render("acl-target.json5", pki, tmp_path))
    host = peer_session(render("tls-host.json5", pki, tmp_path), endpoint)
    viewer = peer_session(render("tls-host.json5", pki, tmp_path, host="viewer"), endpoint)
    try:
        wait_alive(host, STAGE)
        hc = TargetClient(host, STAGE)
        assert hc.status()["state"] == "ACTIVE"
        # The viewer is connected and sees the target (liveliness, published status) ...
        assert alive_seen(viewer, 5.0)
        seen: list[bytes] = []
        sub = viewer.declare_subscriber(status_key(STAGE), lambda s: seen.append(1))
        deadline = time.monotonic() + 5.0
        while not seen and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        assert seen, "the viewer gets the published status"
        # ... but every command and run-file query of it is dropped: no reply.
        for verb in ("status", "estop", "move", "deploy", "stop", "reset", "runs", "ack"):
            assert replies(viewer, cmd_key(STAGE, verb), timeout_s=0.5) == [], verb
        assert replies(viewer, run_key(STAGE, "x"), timeout_s=0.5) == []
        # The estop it tried did not happen; the host still commands the target.
        st = hc.status()
        assert st["state"] == "ACTIVE" and st["fault"] in (None, {}), st.get("fault")
        ack = hc.call("move", {"move_id": "m2", "position_m": 0.02, "dwell_s": 0.1})
        assert hc.wait_move("m2")["state"] == "done" and ack["run_id"]
    finally:
        viewer.close()
        host.close()
        tp.kill(signal.SIGTERM)


@pytest.mark.slow
def test_host_process_over_tls_with_acl(tmp_path, pki):
    """``python -m host --zenoh-config tls-host.json5`` against an ACL target: REST works."""
    from host.http_client import HostClient
    from host.stack import LocalStack, StackConfig

    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    stack = LocalStack(
        StackConfig(
            data_dir=tmp_path / "stack",
            token="tls-test-token-0123",
            virtual_clock=True,
            target_args=[
                "--zenoh",
                endpoint,
                "--zenoh-config",
                str(render("acl-target.json5", pki, tmp_path)),
            ],
            host_args=[
                "--zenoh",
                endpoint,
                "--zenoh-config",
                str(render("tls-host.json5", pki, tmp_path)),
            ],
        )
    )
    try:
        stack.start(timeout_s=60.0)
        with HostClient(stack.base_url, "tls-test-token-0123") as c:
            c.upload("controller", (EXAMPLES / "seed-pd.yaml").read_text())
            assert c.deploy(controller="seed-pd")["active"]["controller"] == "seed-pd"
            done = c.move(c.status()["position_m"] + 0.05, velocity_m_s=1.0, dwell_s=0.2)
            assert done["state"] == "done" and done["run_stored"], done
    except StateError as err:
        log = (tmp_path / "stack" / "logs" / "host.log").read_text()[-3000:]
        raise AssertionError(log) from err
    finally:
        for name in ("host", "target"):
            stack.kill(name, signal.SIGKILL)
        stack.stop()
        kill_loop_processes(tmp_path / "stack")  # it would wait 30 s for a new target


@pytest.mark.slow
def test_remote_io_link_takes_the_same_tls_files(tmp_path, pki):
    """The I/O link (``python -m target.io_node`` and the ``zenoh-io`` driver) starts
    from the shipped TLS files like the host-target link: the node with the target's
    server certificate, the driver with the host's client certificate is answered; a
    driver with another CA's certificate never reaches the node (mTLS refuses it)."""
    from target.drivers.zenoh_io import ZenohIODriver

    node_file = render("tls-target.json5", pki, tmp_path)
    proc, endpoint = start_io_node("io-tls", "tls", ["--zenoh-config", str(node_file)])
    try:
        host_file = render("tls-host.json5", pki, tmp_path)
        with ZenohIODriver(
            "io-tls", connect=[endpoint], deadline_s=0.05, zenoh_config=host_file
        ) as drv:
            drv.open(1000.0)
            for _ in range(3):
                assert drv.read().ok
                drv.write(0.0)
        stranger_file = render("tls-host.json5", pki, tmp_path, host="stranger")
        stranger = ZenohIODriver(
            "io-tls", connect=[endpoint], connect_timeout_s=1.0, zenoh_config=stranger_file
        )
        with pytest.raises(LsctlTimeoutError, match="io-tls"):
            stranger.open(1000.0)
        stranger.close()
    finally:
        stop_io_node(proc)
