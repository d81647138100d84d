"""Host settings: precedence flag > env > file > default, and the unsafe-bind refusal."""

from __future__ import annotations

import pytest

from common.errors import ValidationError
from host.core.config import Settings, is_loopback, load_settings


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for key in ("LSCTL_PORT", "LSCTL_TOKEN", "LSCTL_ZENOH", "LSCTL_BIND_HOST", "LSCTL_CONFIG"):
        monkeypatch.delenv(key, raising=False)


def test_defaults_bind_loopback_without_token():
    s = load_settings()
    assert s.bind_host == "127.0.0.1" and s.port == 8000 and s.token is None
    assert s.zenoh == ["tcp/127.0.0.1:7447"]


def test_precedence_flag_env_file_default(tmp_path, monkeypatch):
    cfg = tmp_path / "host.yaml"
    cfg.write_text("port: 7001\nmax_body_bytes: 4096\ncommand_timeout_s: 2.5\n")
    s = load_settings(cfg)
    assert (s.port, s.max_body_bytes, s.command_timeout_s) == (7001, 4096, 2.5)
    monkeypatch.setenv("LSCTL_PORT", "7002")
    monkeypatch.setenv("LSCTL_MAX_BODY_BYTES", "8192")
    s = load_settings(cfg)
    assert (s.port, s.max_body_bytes, s.command_timeout_s) == (7002, 8192, 2.5)
    s = load_settings(cfg, port=7003, max_body_bytes=None)  # None = flag not given
    assert (s.port, s.max_body_bytes) == (7003, 8192)
    monkeypatch.setenv("LSCTL_CONFIG", str(cfg))
    monkeypatch.delenv("LSCTL_PORT")
    assert load_settings().port == 7001


def test_zenoh_endpoints_from_env_are_comma_separated(monkeypatch):
    monkeypatch.setenv("LSCTL_ZENOH", "tcp/127.0.0.1:1234, tcp/127.0.0.1:1235")
    assert load_settings().zenoh == ["tcp/127.0.0.1:1234", "tcp/127.0.0.1:1235"]


@pytest.mark.parametrize("bind", ["0.0.0.0", "192.168.1.10", "::", "example.org"])
def test_non_loopback_bind_needs_a_token(bind, monkeypatch):
    with pytest.raises(ValidationError, match="not loopback"):
        load_settings(bind_host=bind)
    monkeypatch.setenv("LSCTL_TOKEN", "a-long-enough-token")
    s = load_settings(bind_host=bind)
    assert s.token.get_secret_value() == "a-long-enough-token"
    assert "a-long-enough-token" not in repr(s)  # never printed or logged


@pytest.mark.parametrize(
    ("file_text", "words"),
    [
        ("bogus: 1\n", ["bogus", "unknown key"]),
        ("port: 70000\n", ["port", "65535"]),
        ("port: abc\n", ["port"]),
        ("token: short\n", ["token", "8"]),
        ("zenoh: []\n", ["zenoh", "endpoint"]),
    ],
)
def test_bad_config_file_names_the_field(tmp_path, file_text, words):
    cfg = tmp_path / "host.yaml"
    cfg.write_text(file_text)
    with pytest.raises(ValidationError) as info:
        load_settings(cfg)
    for word in words:
        assert word in info.value.message


def test_missing_config_file(tmp_path):
    with pytest.raises(ValidationError, match="does not exist"):
        load_settings(tmp_path / "nope.yaml")


@pytest.mark.parametrize(
    ("addr", "loop"),
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("::1", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("10.0.0.1", False),
        ("myhost", False),
    ],
)
def test_is_loopback(addr, loop):
    assert is_loopback(addr) is loop


def test_settings_are_frozen():
    s = Settings()
    with pytest.raises(ValueError):
        s.port = 1  # type: ignore[misc]
