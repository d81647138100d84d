"""docs/schemas/*.json are what the wire payload models generate (docs/wire.md)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import jsonschema
import pytest

from common.wire_schemas import MODELS, json_schemas

SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"


def _generator():
    spec = importlib.util.spec_from_file_location("generate", SCHEMAS / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_checked_in_schemas_are_not_stale():
    render = _generator().render
    want = json_schemas()
    on_disk = {p.stem: p.read_text(encoding="utf-8") for p in SCHEMAS.glob("*.json")}
    assert set(on_disk) == set(want), "run: .venv/bin/python docs/schemas/generate.py"
    stale = [name for name, schema in want.items() if on_disk[name] != render(schema)]
    assert not stale, f"stale schemas {stale}; run: .venv/bin/python docs/schemas/generate.py"


def test_every_schema_is_a_valid_json_schema_and_every_model_is_documented():
    doc = (SCHEMAS.parent / "wire.md").read_text(encoding="utf-8")
    for name in MODELS:
        schema = json.loads((SCHEMAS / f"{name}.json").read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        assert f"schemas/{name}.json" in doc, f"docs/wire.md does not name {name}"


@pytest.mark.parametrize(
    ("name", "good", "bad"),
    [
        ("EmptyCommand", {}, []),
        ("AckCommand", {"run_id": "s1-20260101T000000-m1"}, {"run_id": "../x"}),
        ("RunChunkRequest", {"offset": 0, "length": 1024}, {"offset": 0, "length": 0}),
        ("RunChunkRequest", {"offset": 5}, {"offset": 0.5}),
        ("SimFaultCommand", {"kind": "nan", "counts": 3}, {"kind": "bogus"}),
        ("MoveCommand", {"move_id": "m1", "position_m": 0.1}, {"position_m": 0.1}),
        (
            "ErrorReply",
            {"ok": False, "error": {"type": "StateError", "message": "m", "field": "state"}},
            {"ok": False, "error": {"type": "Nope", "message": "m"}},
        ),
    ],
)
def test_schemas_accept_and_refuse_what_the_models_do(name, good, bad):
    schema = json.loads((SCHEMAS / f"{name}.json").read_text())
    jsonschema.validate(good, schema)
    MODELS[name].model_validate(good)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)
