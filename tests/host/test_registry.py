"""Registry: upload parsing, names that are safe paths, persistence across instances."""

from __future__ import annotations

import pytest

from common.errors import NotFoundError, ValidationError
from host.registry import Registry, parse_upload, validate_name
from tests.host.conftest import EXAMPLES


def test_put_get_list_and_persist(tmp_path):
    reg = Registry(tmp_path)
    doc = parse_upload((EXAMPLES / "pickplace.yaml").read_bytes(), "shaper")
    assert reg.put(doc) is True
    assert reg.put(doc) is False  # same name: replaced
    again = Registry(tmp_path)  # a restarted host
    assert again.names("shaper") == ["pickplace"]
    assert again.get("shaper", "pickplace") == doc
    assert [i["name"] for i in again.list("shaper")] == ["pickplace"]
    assert again.list("controller") == []


def test_json_upload_without_kind(tmp_path):
    doc = parse_upload(b'{"name": "c", "num": [1.0], "den": [1.0, 0.5]}', "controller")
    assert doc.kind == "controller" and list(doc.den) == [1.0, 0.5]


@pytest.mark.parametrize(
    ("body", "kind", "words"),
    [
        (b"name: [x", "plant", ["not valid YAML"]),
        (b"\xff\xfe", "plant", ["UTF-8"]),
        (b"", "plant", ["exactly one", "found 0"]),
        (b"- 1\n- 2\n", "plant", ["mapping"]),
        ((EXAMPLES / "seed-pd.yaml").read_bytes(), "shaper", ["kind"]),
        (b"kind: controller\nname: c\nnum: [1]\nden: [1]\nextra: 1\n", "controller", ["extra"]),
        (b"a: &x [1, 2]\nb: [*x, *x, *x]\n", "plant", ["aliases"]),  # "billion laughs"
        (b"[" * 5000 + b"]" * 5000, "plant", ["nested"]),
    ],
)
def test_bad_uploads(body, kind, words):
    with pytest.raises(ValidationError) as info:
        parse_upload(body, kind)
    for word in words:
        assert word in info.value.message


@pytest.mark.parametrize("name", ["../etc", "a/b", "..", "", ".hidden", "a..b", "x" * 64, "a b"])
def test_unsafe_names_are_refused(tmp_path, name):
    with pytest.raises(ValidationError, match="name"):
        validate_name(name)
    with pytest.raises(ValidationError):
        Registry(tmp_path).get("shaper", name)


def test_unknown_name_lists_the_known_ones(tmp_path):
    reg = Registry(tmp_path)
    reg.put(parse_upload((EXAMPLES / "table2.yaml").read_bytes(), "plant"))
    with pytest.raises(NotFoundError, match="known: table2"):
        reg.get("plant", "table3")


def test_an_invalid_file_edited_by_hand_is_not_listed(tmp_path):
    reg = Registry(tmp_path)
    reg.put(parse_upload((EXAMPLES / "table2.yaml").read_bytes(), "plant"))
    (tmp_path / "plants" / "broken.yaml").write_text("kind: plant\nname: broken\n")
    assert [i["name"] for i in reg.list("plant")] == ["table2"]
    with pytest.raises(ValidationError):
        reg.get("plant", "broken")
