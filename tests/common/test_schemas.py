"""File schemas and loading (common/schemas.py)."""

from __future__ import annotations

import pytest

from common.errors import SchemaVersionError, ValidationError
from common.schemas import (
    SCHEMA_VERSION,
    ControllerFile,
    ModeSpec,
    MoveRequest,
    PlantFile,
    ShaperFile,
    dump_yaml,
    load_document,
    load_documents,
)

# docs/cli.md#files-a-user-writes: the three documents verbatim.
DESIGN_FILES = """
kind: shaper
name: pickplace
modes:
  - {method: zv,  damped_freq_hz: 2.500, zeta: 0.0178}
  - {method: zvd, damped_freq_hz: 1.829, zeta: 0.0582}
---
kind: controller
name: seed-pd
sample_rate_hz: 1000
form: tf                  # z-domain, descending powers of z
num: [2750, -2612.5]
den: [1, 0]
output_limit_v: 10
---
kind: plant
name: table2
model: flexible-two-mass
params: {m_b: 12.8, m_t: 1.5, b_b: 45, k_t: 333, b_t: 3.2, k_m: 13}
"""


def test_design_documents_load():
    shaper, controller, plant = load_documents(DESIGN_FILES)
    assert isinstance(shaper, ShaperFile) and shaper.modes[1].damped_freq_hz == 1.829
    assert isinstance(controller, ControllerFile) and controller.num == [2750.0, -2612.5]
    assert isinstance(plant, PlantFile) and plant.params["k_t"] == 333.0


def test_dump_then_load_roundtrips():
    for doc in load_documents(DESIGN_FILES):
        assert load_document(dump_yaml(doc)) == doc


@pytest.mark.parametrize(
    "text, field_fragment",
    [
        ("kind: shaper\nname: a\nmodes: [{method: zv, freq_hz: 1, colour: red}]", "modes.0.colour"),
        (
            "kind: shaper\nname: a\nmodes: [{method: zv, freq_hz: 1, damped_freq_hz: 1}]",
            "exactly one",
        ),
        ("kind: shaper\nname: a\nmodes: [{method: zv, freq_hz: -1}]", "modes.0.freq_hz"),
        ("kind: shaper\nname: a\nmodes: [{method: zv, freq_hz: 1, zeta: 1.0}]", "modes.0.zeta"),
        ("kind: shaper\nname: a\nmodes: [{method: warp, freq_hz: 1}]", "modes.0.method"),
        ("kind: shaper\nname: a\nmodes: [{method: custom}]", "impulses"),
        ("kind: controller\nname: c\nnum: [1, .nan]\nden: [1]", "num.1"),
        ("kind: controller\nname: c\nnum: [1, 2, 3]\nden: [1, 0]", "improper"),
        ("kind: controller\nname: c\nnum: [1]\nden: [0, 1]", "den[0]"),
        ("kind: plant\nname: p\nparams: {m_b: 1}", "missing"),
        ("kind: plant\nname: p\nmodel: mass-damper\nparams: {m: 1, b: 1, k_m: 1, x: 2}", "unknown"),
        ("kind: plant\nname: p\nmodel: mass-damper\nparams: {m: -1, b: 1, k_m: 1}", "params.m"),
        ("kind: limits\nname: l\ntravel_min_m: 1\ntravel_max_m: 0", "travel_min_m"),
        ("kind: robot\nname: r", "kind"),
        ("kind: shaper\nname: ../etc\nmodes: [{method: zv, freq_hz: 1}]", "name"),
        ("- just\n- a list", "mapping"),
        ("{{{", "not valid YAML"),
        ("", "no document"),
    ],
)
def test_bad_files_name_the_field(text, field_fragment):
    with pytest.raises(ValidationError) as info:
        load_documents(text)
    assert field_fragment in str(info.value)


def test_newer_schema_version_names_both_versions():
    text = f"kind: plant\nschema_version: {SCHEMA_VERSION + 1}\nname: p\nparams: {{}}"
    with pytest.raises(SchemaVersionError) as info:
        load_document(text)
    assert str(SCHEMA_VERSION + 1) in str(info.value) and str(SCHEMA_VERSION) in str(info.value)


def test_damped_frequency_converts_to_natural():
    # f_n = f_d / sqrt(1 - zeta^2)
    mode = ModeSpec(method="zv", damped_freq_hz=1.829, zeta=0.0582)
    assert mode.natural_freq_hz == pytest.approx(1.829 / (1 - 0.0582**2) ** 0.5, rel=1e-12)


def test_expected_kind_is_enforced():
    with pytest.raises(ValidationError, match="expected kind 'plant'"):
        load_document(DESIGN_FILES.split("---")[0], expected_kind="plant")


def test_move_request_forbids_unknown_keys_and_nan():
    with pytest.raises(Exception, match="speed"):
        MoveRequest.model_validate({"position_m": 1.0, "speed": 3})
    with pytest.raises(Exception, match="finite"):
        MoveRequest.model_validate({"position_m": float("nan")})
