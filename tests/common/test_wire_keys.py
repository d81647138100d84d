"""The concrete-key rule of the command plane (docs/wire.md, "One queryable, concrete keys
only"), as pure functions of common.wire; the reference is Zenoh's own key-expression
matching (``zenoh.KeyExpr.intersects``)."""

from __future__ import annotations

import pytest

from common.errors import ValidationError
from common.wire import (
    CMD_VERBS,
    cmd_prefix,
    concrete_key,
    decode_status,
    encode_reply_ok,
    encode_status,
    is_concrete,
    verb_from_key,
)


@pytest.mark.parametrize("verb", CMD_VERBS)
def test_a_concrete_verb_key_names_its_verb(verb):
    assert verb_from_key("t1", f"lsctl/t1/cmd/{verb}") == verb


@pytest.mark.parametrize(
    ("key", "why"),
    [
        ("lsctl/t1/cmd/*", "not a concrete key"),
        ("lsctl/t1/cmd/**", "not a concrete key"),
        ("lsctl/*/cmd/estop", "not a concrete key"),
        ("lsctl/t1/cmd/res$*", "not a concrete key"),
        ("lsctl/**", "not a concrete key"),
        ("lsctl/t1/cmd/no-such-verb", "names no command verb"),
        ("lsctl/t1/cmd/status/extra", "names no command verb"),
        ("lsctl/t1/cmd", "names no command verb"),
        ("lsctl/t2/cmd/status", "names no command verb"),  # another stage's key
    ],
)
def test_anything_else_is_refused_naming_the_concrete_keys(key, why):
    with pytest.raises(ValidationError) as err:
        verb_from_key("t1", key)
    assert err.value.field == "key_expr"
    assert why in err.value.message and repr(key) in err.value.message
    for verb in CMD_VERBS:
        assert f"lsctl/t1/cmd/{verb}" in err.value.message


@pytest.mark.parametrize(
    "key",
    ["lsctl/t1/cmd/*", "lsctl/**", "lsctl/*/cmd/es$*p", "**", "a/**/b/*", "x$*y/z", "lsctl/t1"],
)
def test_concrete_key_is_concrete_and_matched_by_the_expression(key):
    import zenoh

    concrete = concrete_key(key)
    assert is_concrete(concrete)
    assert zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(concrete))


def test_cmd_prefix_reaches_every_verb_and_unknown_keys():
    import zenoh

    prefix = zenoh.KeyExpr(cmd_prefix("t1"))
    for key in [*(f"lsctl/t1/cmd/{v}" for v in CMD_VERBS), "lsctl/t1/cmd/x/y", "lsctl/t1/cmd"]:
        assert prefix.intersects(zenoh.KeyExpr(key)), key
    assert not prefix.intersects(zenoh.KeyExpr("lsctl/t1/runs/x"))


def test_status_publication_is_the_cmd_status_reply_envelope():
    status = {"stage_id": "t1", "state": "ACTIVE", "t_s": 1.5, "u_v": float("nan")}
    assert encode_status(status) == encode_reply_ok(status)
    assert decode_status(encode_status(status)) == {**status, "u_v": None}
