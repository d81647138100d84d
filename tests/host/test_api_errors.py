"""Bad input on every endpoint gets a 4xx naming the field (never a 500); auth is enforced.

Table-driven against a real host and target: each row is one request and the
status and words its reply must have.
"""

from __future__ import annotations

import httpx
import pytest

from tests.host.conftest import EXAMPLES, TOKEN

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {TOKEN}"}
YAML = {**AUTH, "Content-Type": "application/yaml"}

CTRL = "kind: controller\nname: c1\nnum: [2750, -2612.5]\nden: [1, 0]\n"
SHAPER = "kind: shaper\nname: s1\nmodes:\n  - {method: zv, freq_hz: 2.5, zeta: 0.02}\n"

# (id, method, path, kwargs, status, words that must be in the message)
CASES = [
    (
        "ctrl-not-yaml",
        "POST",
        "/controllers",
        {"content": "kind: controller\nname: [x"},
        422,
        ["not valid YAML"],
    ),
    ("ctrl-not-utf8", "POST", "/controllers", {"content": b"\xff\xfe\x00"}, 422, ["UTF-8"]),
    ("ctrl-empty", "POST", "/controllers", {"content": ""}, 422, ["exactly one"]),
    (
        "ctrl-two-docs",
        "POST",
        "/controllers",
        {"content": CTRL + "---\n" + CTRL},
        422,
        ["exactly one"],
    ),
    (
        "ctrl-missing-num",
        "POST",
        "/controllers",
        {"content": "kind: controller\nname: c\nden: [1]\n"},
        422,
        ["num", "required"],
    ),
    (
        "ctrl-wrong-type",
        "POST",
        "/controllers",
        {"content": CTRL.replace("2750", "abc")},
        422,
        ["num.0"],
    ),
    (
        "ctrl-unknown-key",
        "POST",
        "/controllers",
        {"content": CTRL + "gain: 3\n"},
        422,
        ["gain", "unknown key"],
    ),
    (
        "ctrl-out-of-range",
        "POST",
        "/controllers",
        {"content": CTRL + "output_limit_v: -1\n"},
        422,
        ["output_limit_v", "greater than 0"],
    ),
    ("ctrl-wrong-kind", "POST", "/controllers", {"content": SHAPER}, 422, ["kind"]),
    (
        "ctrl-bad-name",
        "POST",
        "/controllers",
        {"content": CTRL.replace("c1", "../etc")},
        422,
        ["name"],
    ),
    ("ctrl-json-body", "POST", "/controllers", {"json": {"name": "c2", "num": "x"}}, 422, ["num"]),
    (
        "shaper-zeta",
        "POST",
        "/shapers",
        {"content": SHAPER.replace("0.02", "1.5")},
        422,
        ["modes.0.zeta", "less than 1"],
    ),
    (
        "shaper-two-freqs",
        "POST",
        "/shapers",
        {"content": SHAPER.replace("freq_hz: 2.5", "freq_hz: 2.5, damped_freq_hz: 2.4")},
        422,
        ["exactly one"],
    ),
    (
        "shaper-method",
        "POST",
        "/shapers",
        {"content": SHAPER.replace("zv", "foo")},
        422,
        ["modes.0.method"],
    ),
    (
        "shaper-no-modes",
        "POST",
        "/shapers",
        {"content": "kind: shaper\nname: s\nmodes: []\n"},
        422,
        ["modes"],
    ),
    (
        "plant-missing",
        "POST",
        "/plants",
        {
            "content": "kind: plant\nname: p\nparams: "
            "{m_t: 1.5, b_b: 45, k_t: 333, b_t: 3.2, k_m: 13}\n"
        },
        422,
        ["m_b"],
    ),
    (
        "plant-negative",
        "POST",
        "/plants",
        {"content": (EXAMPLES / "table2.yaml").read_text().replace("k_t: 333", "k_t: -3")},
        422,
        ["k_t"],
    ),
    (
        "plant-model",
        "POST",
        "/plants",
        {"content": "kind: plant\nname: p\nmodel: rigid\nparams: {}\n"},
        422,
        ["model"],
    ),
    ("get-unknown-ctrl", "GET", "/controllers/nope", {}, 404, ["nope"]),
    ("get-unknown-shaper", "GET", "/shapers/nope", {}, 404, ["nope"]),
    ("get-unknown-plant", "GET", "/plants/nope", {}, 404, ["nope"]),
    ("get-bad-name", "GET", "/shapers/a..b", {}, 422, ["name"]),
    ("deploy-empty", "POST", "/deploy", {"json": {}}, 422, ["controller"]),
    (
        "deploy-unknown-name",
        "POST",
        "/deploy",
        {"json": {"controller": "nope"}},
        404,
        ["controller", "nope"],
    ),
    ("deploy-wrong-type", "POST", "/deploy", {"json": {"controller": 5}}, 422, ["controller"]),
    (
        "deploy-unknown-key",
        "POST",
        "/deploy",
        {"json": {"shaper": "s1", "bogus": 1}},
        422,
        ["bogus", "unknown key"],
    ),
    (
        "deploy-unknown-target",
        "POST",
        "/deploy",
        {"json": {"target": "ghost", "shaper": "s1"}},
        404,
        ["ghost"],
    ),
    (
        "deploy-shaper-and-clear",
        "POST",
        "/deploy",
        {"json": {"shaper": "s1", "clear_shaper": True}},
        422,
        ["clear_shaper"],
    ),
    ("deploy-unstable", "POST", "/deploy", {"json": {"controller": "unstable"}}, 422, ["unstable"]),
    (
        "deploy-not-json",
        "POST",
        "/deploy",
        {"content": "{x", "headers": {"Content-Type": "application/json"}},
        422,
        ["JSON"],
    ),
    ("move-missing", "POST", "/moves", {"json": {}}, 422, ["position_m", "required"]),
    ("move-wrong-type", "POST", "/moves", {"json": {"position_m": "far"}}, 422, ["position_m"]),
    (
        "move-travel",
        "POST",
        "/moves",
        {"json": {"position_m": 5.0}},
        422,
        ["position_m", "travel_max_m"],
    ),
    (
        "move-velocity-limit",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "velocity_m_s": 5.0}},
        422,
        ["velocity_m_s", "1.25"],
    ),
    (
        "move-negative-velocity",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "velocity_m_s": -1}},
        422,
        ["velocity_m_s", "greater than 0"],
    ),
    (
        "move-profile",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "profile": "zigzag"}},
        422,
        ["profile"],
    ),
    (
        "move-jerk-for-ramp",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "jerk_m_s3": 100}},
        422,
        ["jerk_m_s3"],
    ),
    (
        "move-step-voltage",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "profile": "step", "step": {"voltage_v": 12}}},
        422,
        ["step.voltage_v", "output_limit_v 10"],
    ),
    (
        "move-step-direction",
        "POST",
        "/moves",
        {"json": {"position_m": -0.04, "profile": "step", "step": {"voltage_v": 2}}},
        422,
        ["position_m", "direction"],
    ),
    (
        "move-step-missing",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "profile": "step"}},
        422,
        ["step"],
    ),
    (
        "move-unknown-key",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "speed": 1}},
        422,
        ["speed", "unknown key"],
    ),
    (
        "move-unknown-shaper",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "shaper": "nope"}},
        404,
        ["nope"],
    ),
    (
        "move-unknown-target",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "target": "ghost"}},
        404,
        ["ghost"],
    ),
    (
        "move-bad-target",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "target": "a/b"}},
        422,
        ["target"],
    ),
    (
        "move-dwell-range",
        "POST",
        "/moves",
        {"json": {"position_m": 0.2, "dwell_s": 1e6}},
        422,
        ["dwell_s", "600"],
    ),
    (
        "move-nan",
        "POST",
        "/moves",
        {"content": '{"position_m": NaN}', "headers": {"Content-Type": "application/json"}},
        422,
        ["position_m"],
    ),
    (
        "move-deep-json",
        "POST",
        "/moves",
        {"content": "[" * 100_000, "headers": {"Content-Type": "application/json"}},
        400,
        ["parsing the body"],
    ),
    ("get-unknown-move", "GET", "/moves/nope", {}, 404, ["nope"]),
    ("unknown-path", "GET", "/nope", {}, 404, ["not found"]),
    ("wrong-method", "DELETE", "/moves", {}, 405, ["method not allowed"]),
    ("get-unknown-run", "GET", "/runs/nope", {}, 404, ["nope"]),
    ("get-bad-run-id", "GET", "/runs/..x", {}, 422, ["run id"]),
    ("get-unknown-mcap", "GET", "/runs/nope/mcap", {}, 404, ["nope"]),
    ("get-unknown-report", "GET", "/runs/nope/report", {}, 404, ["nope"]),
    ("get-unknown-report-json", "GET", "/runs/nope/report.json", {}, 404, ["nope"]),
    ("status-unknown-target", "GET", "/status?target=ghost", {}, 404, ["ghost"]),
    ("status-bad-target", "GET", "/status?target=a%20b", {}, 422, ["stage id"]),
    ("stop-unknown-target", "POST", "/stop", {"json": {"target": "ghost"}}, 404, ["ghost"]),
    ("stop-wrong-type", "POST", "/stop", {"json": {"target": 3}}, 422, ["target"]),
    ("reset-unknown-key", "POST", "/reset", {"json": {"tgt": "x"}}, 422, ["tgt"]),
    ("estop-unknown-target", "POST", "/estop", {"json": {"target": "ghost"}}, 404, ["ghost"]),
    ("stream-unknown-target", "GET", "/telemetry/stream?target=ghost", {}, 404, ["ghost"]),
    (
        "body-too-large",
        "POST",
        "/controllers",
        {"content": b"#" * (2 * 1024 * 1024)},
        413,
        ["max_body_bytes"],
    ),
]


@pytest.fixture(scope="module")
def prepared(stack, client):
    client.upload("shaper", SHAPER)
    # P-only gain far beyond the stable range of the Table 2 loop: unstable closed loop.
    client.upload("controller", "kind: controller\nname: unstable\nnum: [1.0e6]\nden: [1]\n")
    before = client.status()["active"]
    yield stack
    # Nothing of the refused requests reached the target: the active files are unchanged.
    assert client.status()["active"] == before


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gets_4xx_naming_the_field(prepared, case):
    _id, method, path, kwargs, want, words = case
    headers = {**YAML, **kwargs.pop("headers", {})} if "json" not in kwargs else AUTH
    kwargs = dict(kwargs)
    r = httpx.request(method, prepared.base_url + path, headers=headers, timeout=30, **kwargs)
    assert r.status_code == want, r.text
    detail = r.json()["detail"]
    for word in words:
        assert word.lower() in detail["message"].lower(), detail
    if want == 422 and _id == "deploy-unstable":
        assert detail["type"] == "UnstableError" and detail["poles"]


MUTATING = [
    ("POST", "/controllers", {"content": CTRL}),
    ("POST", "/shapers", {"content": SHAPER}),
    ("POST", "/plants", {"content": (EXAMPLES / "table2.yaml").read_text()}),
    ("POST", "/deploy", {"json": {"shaper": "s1"}}),
    ("POST", "/moves", {"json": {"position_m": 0.2}}),
    ("POST", "/stop", {"json": {}}),
    ("POST", "/reset", {"json": {}}),
]  # not /estop: it needs no token (docs/reliability.md; tests/host/test_console_api.py)
AUTH_CASES = [
    ("none", {}, 401),
    ("basic", {"Authorization": "Basic dXNlcjpwYXNz"}, 401),
    ("empty-bearer", {"Authorization": "Bearer"}, 401),
    ("two-words", {"Authorization": f"Bearer {TOKEN} extra"}, 401),
    ("wrong-token", {"Authorization": "Bearer not-the-token"}, 403),
    ("prefix-of-token", {"Authorization": f"Bearer {TOKEN[:-1]}"}, 403),
]


@pytest.mark.parametrize("auth", AUTH_CASES, ids=[a[0] for a in AUTH_CASES])
@pytest.mark.parametrize("call", MUTATING, ids=[c[1] for c in MUTATING])
def test_mutating_calls_need_the_token(stack, client, call, auth):
    method, path, kwargs = call
    _id, headers, want = auth
    before = client.status()
    r = httpx.request(method, stack.base_url + path, headers=headers, timeout=10, **kwargs)
    assert r.status_code == want, r.text
    assert r.json()["detail"]["field"] == "Authorization"
    if want == 401:
        assert r.headers["www-authenticate"] == "Bearer"
    after = client.status()
    assert after["state"] == before["state"] and after["move"] is None


def test_reads_need_no_token(stack):
    for path in (
        "/health",
        "/targets",
        "/status",
        "/controllers",
        "/shapers",
        "/plants",
        "/runs",
        "/moves",
    ):
        assert httpx.get(stack.base_url + path).status_code == 200, path


def test_chunked_body_over_the_limit_gets_413(stack):
    def body():
        for _ in range(40):  # 2.5 MiB without a Content-Length
            yield b"#" * 65536

    try:
        r = httpx.post(stack.base_url + "/controllers", content=body(), headers=YAML, timeout=10)
    except httpx.HTTPError:  # the server may close while the client still sends
        return_code = None
    else:
        return_code = r.status_code
        assert "max_body_bytes" in r.json()["detail"]["message"]
    assert return_code in (413, None)
    assert httpx.get(stack.base_url + "/health").status_code == 200


def test_tokens_are_never_logged(stack):
    httpx.post(stack.base_url + "/stop", headers={"Authorization": "Bearer wrong-token-xyz"})
    httpx.post(stack.base_url + "/controllers", content=CTRL, headers=YAML)
    log = (stack.config.data_dir / "logs" / "host.log").read_text()
    assert "wrong-token-xyz" not in log and TOKEN not in log
