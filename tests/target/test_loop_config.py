"""Target configuration: YAML file, command-line overrides, refusals (target.config, target.app)."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.errors import ValidationError
from target.app import parse_args
from target.config import TargetConfig, load_config


def test_defaults_match_the_documented_command_line():
    cfg = load_config(None, {})
    assert cfg == TargetConfig()
    assert cfg.driver == "sim" and cfg.listen == "tcp/127.0.0.1:7447"
    assert cfg.rate_hz == 1000.0 and cfg.virtual_clock is False
    assert cfg.connect == [] and cfg.plant is None


def test_flags_override_the_file(tmp_path):
    path = tmp_path / "target.yaml"
    path.write_text("kind: target\nstage_id: fromfile\nrate_hz: 500\nrt_priority: 60\n")
    cfg = parse_args(
        ["--config", str(path), "--stage-id", "flag", "--virtual-clock",
         "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2",
         "--data-dir", str(tmp_path / "d")]
    )  # fmt: skip
    assert cfg.stage_id == "flag"  # flag beats file
    assert cfg.rate_hz == 500.0 and cfg.rt_priority == 60  # file beats default
    assert cfg.virtual_clock is True
    assert cfg.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert cfg.data_dir == Path(tmp_path / "d")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("stage_id: a\nrate: 1000\n", "rate: unknown key"),
        ("rate_hz: -5\n", "rate_hz"),
        ("stage_id: 'bad/id'\n", "stage_id"),
        ("kind: shaper\n", "kind"),
        ("- a\n- b\n", "mapping"),
        ("a: [1\n", "target config"),
    ],
)
def test_bad_files_are_refused_with_the_field(tmp_path, text, needle):
    path = tmp_path / "target.yaml"
    path.write_text(text)
    with pytest.raises(ValidationError, match=needle.replace("[", r"\[")):
        load_config(path, {})
