"""The command plane of a real target over Zenoh: concrete keys only, one reply per
queryable, every query finalised at once, encodings labelled (docs/wire.md).

The tests talk to ``python -m target`` (sim stage, virtual clock, ``LSCTL_SIM_FAULTS=1``
so the sim-fault queryable is declared too) from a plain Zenoh peer session in the
pytest process (multicast scouting off): the wildcard probe, which compares the event
list and runs with the target's start, on a target of its own; the others on one target
of the module, put back to its start-up deployment, ACTIVE and idle, before each.
Replies are checked against the checked-in JSON schemas of docs/schemas/ (``jsonschema``).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import jsonschema
import pytest

from common.wire import CMD_VERBS, ENCODING_BATCH, ENCODING_JSON, decode_json, encode_json
from tests.target.conftest import example_docs, reset_target, target_pool

STAGE = "t1"
SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"
#: The queryables a target with LSCTL_SIM_FAULTS=1 declares (docs/wire.md, "Key expressions").
QUERYABLES = (f"lsctl/{STAGE}/cmd/**", f"lsctl/{STAGE}/runs/**", f"lsctl/{STAGE}/sim/fault")
#: The wildcard probe of issue 16, and more: each must run nothing.
WILDCARDS = (
    f"lsctl/{STAGE}/cmd/*",
    f"lsctl/{STAGE}/cmd/**",
    "lsctl/**",
    "lsctl/*/cmd/estop",
    f"lsctl/{STAGE}/cmd/e$*p",
    f"lsctl/{STAGE}/*/estop",
    f"lsctl/{STAGE}/cmd/res$*",
    "lsctl/*/cmd/*",
    "**",
    f"lsctl/{STAGE}/runs/*",
    f"lsctl/{STAGE}/runs/**",
    f"lsctl/{STAGE}/sim/*",
    "lsctl/*/sim/fault",
)
#: A reply is followed by the end of its query within this [s] (issue 16).
FINALISE_S = 0.05
#: A refused (or any) command completes within this [s] with a 10 s caller timeout.
COMPLETE_S = 0.5
#: A ZV at 600 Hz: above the 500 Hz Nyquist frequency of the 1 kHz loop.
ZV_600 = {"kind": "shaper", "name": "zv600", "modes": [{"method": "zv", "freq_hz": 600.0}]}


def _schema(name: str) -> dict:
    return json.loads((SCHEMAS / f"{name}.json").read_text())


def _reached(key: str) -> list[str]:
    """The declared queryables a query on ``key`` intersects (Zenoh's own rule)."""
    import zenoh

    asked = zenoh.KeyExpr(key)
    return [q for q in QUERYABLES if asked.intersects(zenoh.KeyExpr(q))]


class _Timed:
    """Replies of one query with their arrival times, and the time the query ended."""

    def __init__(self) -> None:
        self.replies: list[tuple[float, str | None, str, bytes]] = []  # (t, key, enc, body)
        self.ended = threading.Event()
        self.end_s = 0.0

    def on_reply(self, reply) -> None:
        t = time.monotonic()
        if reply.ok is not None:
            s = reply.ok
            self.replies.append((t, str(s.key_expr), str(s.encoding), s.payload.to_bytes()))
        else:
            e = reply.err
            self.replies.append((t, None, str(e.encoding), e.payload.to_bytes()))

    def on_done(self) -> None:
        self.end_s = time.monotonic()
        self.ended.set()


def timed_get(session, key: str, payload: bytes = b"{}", timeout_s: float = 10.0, **kw):
    """``(replies, total_s, tail_s)``: every reply, the query's duration [s] and the time
    from its last reply to its end [s]."""
    import zenoh

    got = _Timed()
    t0 = time.monotonic()
    session.get(
        key,
        zenoh.handlers.Callback(got.on_reply, got.on_done),
        payload=payload,
        timeout=timeout_s,
        **kw,
    )
    assert got.ended.wait(timeout_s + 5.0), f"query on {key} never ended"
    last = max((r[0] for r in got.replies), default=got.end_s)
    return got.replies, got.end_s - t0, got.end_s - last


@pytest.fixture
def sim_target(target_factory, monkeypatch):
    monkeypatch.setenv("LSCTL_SIM_FAULTS", "1")
    return target_factory(name=STAGE)


@pytest.fixture(scope="module")
def module_sim_target(tmp_path_factory):
    """One target (as ``sim_target``) for the tests that read no event list or run from
    its start; ``shared_sim_target`` resets it before each."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LSCTL_SIM_FAULTS", "1")
        with target_pool(tmp_path_factory.mktemp("cmd")) as factory:
            tp, client = factory(name=STAGE)
            yield tp, client, client.status()["active"]


@pytest.fixture
def shared_sim_target(module_sim_target):
    """The module's target, idle, ACTIVE and back at its start-up deployment."""
    tp, client, startup_active = module_sim_target
    reset_target(client, startup_active)
    yield tp, client
    client.close()


def _snapshot(client) -> dict:
    st = client.status()
    return {
        "state": st["state"],
        "fault": st["fault"],
        "active": st["active"],
        "move": st["move"],
        "last_move": st["last_move"],
        "hold_m": st["hold_m"],
        "amp_enabled": st["amp_enabled"],
        "events": [e.get("type") for e in st["events"]],
        "runs": [r["run_id"] for r in client.call("runs")["runs"]],
    }


def test_wildcard_probe_runs_nothing_and_gets_one_error_per_queryable(sim_target):
    import zenoh

    _tp, client = sim_target
    client.call("deploy", example_docs("pickplace.yaml"))
    # the deploy's event reaches status through the publisher thread, a moment later
    client.wait_status(lambda st: [e.get("type") for e in st["events"]] == ["deploy"], 10.0)
    before = _snapshot(client)
    assert before["state"] == "ACTIVE" and before["active"]["shaper"] == "pickplace"
    error_schema = _schema("ErrorReply")
    payloads = (
        b"{}",
        encode_json({"move_id": "w1", "position_m": 0.5}),  # a valid move, on a wildcard
        encode_json({"kind": "nan"}),  # a valid fault, on a wildcard
    )
    for key in WILDCARDS:
        reached = _reached(key)
        assert reached, key
        for payload in payloads:
            for consolidation in (None, zenoh.ConsolidationMode.NONE):
                kw = {} if consolidation is None else {"consolidation": consolidation}
                replies, total_s, _tail = timed_get(client.session, key, payload, **kw)
                # ended, not timed out (the 0.5 s bound is the refusal test's; 78 queries
                # here on a machine shared with other test runs took up to 0.9 s once)
                assert total_s < 5.0, (key, total_s)
                assert len(replies) == len(reached), (key, reached, replies)
                keys = [r[1] for r in replies]
                for _t, reply_key, encoding, body in replies:
                    assert reply_key is not None and "*" not in reply_key, (key, reply_key)
                    assert zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(reply_key))
                    assert encoding == ENCODING_JSON
                    data = decode_json(body)
                    jsonschema.validate(data, error_schema)
                    err = data["error"]
                    assert err["type"] == "ValidationError" and err["field"] == "key_expr"
                    assert "not a concrete key" in err["message"] and key in err["message"]
                # one reply per queryable reached: each on a key of its own queryable
                for q in reached:
                    assert sum(zenoh.KeyExpr(q).intersects(zenoh.KeyExpr(k)) for k in keys) == 1
    cmd_replies, _, _ = timed_get(client.session, f"lsctl/{STAGE}/cmd/*")
    message = decode_json(cmd_replies[0][3])["error"]["message"]
    for verb in CMD_VERBS:  # the message names the concrete keys
        assert f"lsctl/{STAGE}/cmd/{verb}" in message
    time.sleep(0.3)  # anything queued on the loop has run by now
    assert _snapshot(client) == before  # no estop, reset, deploy, move, fault or ack


def test_unknown_verbs_get_one_error_reply_on_their_own_key(shared_sim_target):
    _tp, client = shared_sim_target
    for key in (
        f"lsctl/{STAGE}/cmd/no-such-verb",
        f"lsctl/{STAGE}/cmd/status/extra",
        f"lsctl/{STAGE}/cmd",
        f"lsctl/{STAGE}/cmd/STATUS",
    ):
        replies, total_s, tail_s = timed_get(client.session, key)
        assert len(replies) == 1, (key, replies)
        _t, reply_key, encoding, body = replies[0]
        assert reply_key == key and encoding == ENCODING_JSON
        err = decode_json(body)["error"]
        assert err["type"] == "ValidationError" and err["field"] == "key_expr", err
        assert "names no command verb" in err["message"]
        assert total_s < COMPLETE_S and tail_s < FINALISE_S, (key, total_s, tail_s)
    assert client.status()["state"] == "ACTIVE"


def _command(session, verb: str, payload) -> tuple[dict, float, float]:
    body = payload if isinstance(payload, bytes) else encode_json(payload)
    replies, total_s, tail_s = timed_get(session, f"lsctl/{STAGE}/cmd/{verb}", body)
    assert len(replies) == 1, (verb, replies)
    _t, key, encoding, raw = replies[0]
    assert key == f"lsctl/{STAGE}/cmd/{verb}" and encoding == ENCODING_JSON
    return decode_json(raw), total_s, tail_s


def test_every_verb_and_every_refusal_is_finalised_at_once(shared_sim_target):
    """Refusals (each verb's) and successes: one reply, the query's end within 50 ms of
    it, the whole query under 0.5 s with a caller timeout of 10 s (before issue 16 a
    refused reset took the full timeout)."""
    _tp, client = shared_sim_target
    s = client.session
    run_docs = example_docs("pickplace.yaml")
    steps = [
        # (verb, payload, expected error type or None, expected error field)
        ("status", b"[]", "ValidationError", None),
        ("status", {}, None, None),
        ("deploy", {"shaper": ZV_600}, "ValidationError", "shaper.modes.0.freq_hz"),
        ("deploy", {"controller": {"kind": "controller"}}, "ValidationError", "controller.name"),
        ("deploy", run_docs, None, None),
        ("move", {"move_id": "m1", "position_m": 99.0}, "LimitError", None),
        ("move", {"move_id": "m1", "position_m": 0.1, "shaper": "x"}, "NotFoundError", "shaper"),
        ("move", {"move_id": "m1", "position_m": 0.05, "dwell_s": 0.1}, None, None),
        ("stop", b"1", "ValidationError", None),
        ("stop", {}, None, None),
        ("reset", {}, "StateError", "state"),  # ACTIVE: refused inside Loop.call
        ("estop", b'"x"', "ValidationError", None),
        ("estop", {}, None, None),
        ("move", {"move_id": "m2", "position_m": 0.1}, "StateError", "state"),  # FAULT
        ("reset", {}, None, None),
        ("runs", b"[]", "ValidationError", None),
        ("runs", {}, None, None),
        ("ack", {"run_id": "no-such-run"}, "NotFoundError", None),
        ("ack", {}, "ValidationError", "run_id"),
    ]
    assert {v for v, *_ in steps} == set(CMD_VERBS)
    for verb, payload, want_type, want_field in steps:
        reply, total_s, tail_s = _command(s, verb, payload)
        if want_type is None:
            assert reply["ok"] is True, (verb, reply)
        else:
            assert reply["ok"] is False and reply["error"]["type"] == want_type, (verb, reply)
            if want_field is not None:
                assert reply["error"]["field"] == want_field, (verb, reply)
        assert total_s < COMPLETE_S, (verb, payload, total_s)
        assert tail_s < FINALISE_S, (verb, payload, tail_s)
        if verb == "move" and want_type is None:
            client.wait_move("m1")
    # sim fault: a refusal and an injection, then clear and reset
    for payload, ok in (({"kind": "bogus"}, False), ({"kind": "clear"}, True)):
        replies, total_s, tail_s = timed_get(s, f"lsctl/{STAGE}/sim/fault", encode_json(payload))
        assert len(replies) == 1 and decode_json(replies[0][3])["ok"] is ok
        assert total_s < COMPLETE_S and tail_s < FINALISE_S
    # the run-file queryable: a refused chunk is one error reply, finalised too
    replies, total_s, tail_s = timed_get(s, f"lsctl/{STAGE}/runs/no-such-run")
    assert len(replies) == 1 and replies[0][1] is None and replies[0][2] == ENCODING_JSON
    assert decode_json(replies[0][3])["error"]["type"] == "NotFoundError"
    assert total_s < COMPLETE_S and tail_s < FINALISE_S


def test_replies_and_publications_are_labelled_and_match_their_schemas(shared_sim_target):
    _tp, client = shared_sim_target
    s = client.session
    got: dict[str, list] = {"status": [], "telemetry": []}
    subs = [
        s.declare_subscriber(
            f"lsctl/{STAGE}/{name}",
            lambda sample, name=name: got[name].append(
                (str(sample.encoding), sample.payload.to_bytes())
            ),
        )
        for name in got
    ]
    try:
        time.sleep(0.5)
        for verb, payload, schema in (
            ("status", {}, "StatusReply"),
            ("deploy", example_docs("pickplace.yaml"), "DeployReply"),
            ("move", {"move_id": "e1", "position_m": 0.05, "dwell_s": 0.1}, "MoveReply"),
        ):
            reply, _, _ = _command(s, verb, payload)
            jsonschema.validate(reply, _schema(schema))
        client.wait_move("e1")
        for verb, schema in (("stop", "StopReply"), ("runs", "RunsReply")):
            jsonschema.validate(_command(s, verb, {})[0], _schema(schema))
        jsonschema.validate(_command(s, "estop", {})[0], _schema("StateReply"))
        jsonschema.validate(_command(s, "reset", {})[0], _schema("StateReply"))
        time.sleep(0.3)
    finally:
        for sub in subs:
            sub.undeclare()
    assert got["status"] and got["telemetry"]
    assert {enc for enc, _ in got["status"]} == {ENCODING_JSON}
    for _enc, body in got["status"]:  # the same envelope as the cmd/status reply
        jsonschema.validate(decode_json(body), _schema("StatusReply"))
    assert {enc for enc, _ in got["telemetry"]} == {ENCODING_BATCH}
