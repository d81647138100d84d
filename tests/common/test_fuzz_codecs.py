"""Property-based fuzzing of the YAML loaders and the wire codecs.

Every input either loads to a valid object or raises the project's error with a
message; nothing else escapes (issue 6, "Bad input").
"""

from __future__ import annotations

import json

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import wire
from common.errors import LsctlError
from common.schemas import FileModel, load_documents, parse_document

_json_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
_json = st.recursive(
    _json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=5)
    ),
    max_leaves=20,
)
_keys = st.sampled_from(
    [
        "kind",
        "name",
        "modes",
        "method",
        "freq_hz",
        "damped_freq_hz",
        "zeta",
        "num",
        "den",
        "params",
        "m_b",
        "schema_version",
        "model",
        "sim",
        "travel_min_m",
        "impulses",
        "v_tol",
    ]
)
_kinds = st.sampled_from(["shaper", "controller", "plant", "limits", "robot", None, 3])
_docs = st.fixed_dictionaries(
    {"kind": _kinds, "name": st.sampled_from(["ok", "../x", "", "a" * 70])},
    optional={k: _json for k in ["modes", "num", "den", "params", "schema_version", "model"]},
) | st.dictionaries(_keys, _json, max_size=6)

_settings = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _loads_or_lsctl_error(fn, arg) -> None:
    try:
        out = fn(arg)
    except LsctlError as err:
        assert err.message
        return
    assert out is not None


@_settings
@given(_docs)
def test_parse_document_only_raises_lsctl_errors(doc):
    def parse(d):
        out = parse_document(d)
        assert isinstance(out, FileModel)
        return out

    _loads_or_lsctl_error(parse, doc)


@_settings
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300), _docs.map(yaml.safe_dump)))
def test_load_documents_only_raises_lsctl_errors(text):
    _loads_or_lsctl_error(load_documents, text)


@_settings
@given(st.binary(max_size=400))
def test_decode_batch_only_raises_lsctl_errors(payload):
    _loads_or_lsctl_error(wire.decode_batch, payload)


@_settings
@given(st.integers(0, 20), st.integers(0, 2000), st.binary(max_size=8))
def test_truncated_or_padded_batches_are_refused(n, cut, junk):
    good = wire.encode_batch(_zero_samples(n))
    bad = good[: max(0, len(good) - 1 - cut)] + junk
    if len(bad) == len(good):
        return  # same length: a valid batch of other values
    try:
        wire.decode_batch(bad)
    except LsctlError:
        return
    raise AssertionError("a batch of the wrong length decoded")


@_settings
@given(st.one_of(st.binary(max_size=200), _json.map(lambda v: json.dumps(v).encode())))
def test_decode_reply_only_raises_lsctl_errors(payload):
    _loads_or_lsctl_error(wire.decode_reply, payload)


def _zero_samples(n: int):
    import numpy as np

    return np.zeros(n, dtype=wire.SAMPLE_DTYPE)
