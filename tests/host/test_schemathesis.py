"""The REST API fuzzed against its own OpenAPI schema (schemathesis), with the token.

A real target (virtual clock) and a real uvicorn host (``host.stack.LocalStack``).
Every operation of ``/openapi.json`` gets up to ``MAX_EXAMPLES`` generated
requests (valid and invalid), bounded by ``TIME_LIMIT_S`` for the whole module:
the positive pass may use up to half of it, the negative pass the rest (on a loaded
machine the positive pass alone used to take the whole budget).
Checked on every response: no 5xx, and the response conforms to the schema
(status code documented, body matching its schema, content type).

A move the fuzz starts is stopped right away (a generated 1e-6 m/s ramp would run
for days), an E-stop is reset, so later requests still meet an ACTIVE target.
After the run, the deployment on the target (``GET /status`` ``active``) is one
that a successful request put there: the initial one, or the ``active`` of a 2xx
``POST /deploy`` or ``POST /moves`` reply — never a mix or a half-applied one.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import httpx
import pytest

from host.stack import LocalStack
from tests.host.conftest import TOKEN, kill_stack, start_stack

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {TOKEN}"}
MAX_EXAMPLES = 15
TIME_LIMIT_S = 150.0
#: Operations whose generated examples would only stream forever.
SKIP = {("GET", "/telemetry/stream")}

_state: dict = {"deadline": None, "deployed": [], "calls": 0, "by_status": {}}


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    s = start_stack(tmp_path_factory.mktemp("fuzz"), virtual_clock=True)
    yield s
    kill_stack(s)


ACTIVE_KEYS = ("controller", "shaper", "plant", "limits")


def _active(base_url: str) -> dict:
    st = httpx.get(f"{base_url}/status", timeout=10.0).json()
    return {k: st["active"].get(k) for k in ACTIVE_KEYS}


def _checks() -> list:
    """What the issue asks: no 5xx, and responses as the schema documents them.

    Not checked: ``positive_data_acceptance`` (the schema does not carry every
    bound the API enforces, e.g. the stage id pattern of ``?target=``, so a
    schema-valid request may rightly get 422) and ``negative_data_rejection``.
    """
    from schemathesis import checks

    return [
        checks.not_a_server_error,
        checks.status_code_conformance,
        checks.content_type_conformance,
        checks.response_schema_conformance,
        checks.response_headers_conformance,
    ]


def _operations(base_url: str):
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    return [r.ok() for r in schema.get_all_operations()]


def _tidy(base_url: str, method: str, path: str, response) -> None:
    """Stop a move the fuzz started, reset an E-stop; remember what was deployed."""
    ok = 200 <= response.status_code < 300
    if ok and method == "POST" and path == "/deploy":
        active = response.json().get("active") or {}
        _state["deployed"].append({k: active.get(k) for k in ACTIVE_KEYS})
    if ok and method == "POST" and path == "/moves":
        httpx.post(f"{base_url}/stop", headers=AUTH, timeout=10.0)
        # A move that deployed its shaper changed the deployment: record it too.
        _state["deployed"].append(_active(base_url))
    st = httpx.get(f"{base_url}/status", timeout=10.0).json()
    if st.get("state") == "FAULT":
        httpx.post(f"{base_url}/reset", headers=AUTH, timeout=10.0)


def _fuzz_operation(op, base_url: str, mode, failures: list) -> int:
    """Up to MAX_EXAMPLES generated requests of one operation; returns how many ran."""
    ran = 0
    if time.monotonic() > _state["deadline"]:
        return ran  # past the budget: not even generate (hypothesis alone took minutes at load 25)

    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
        phases=[Phase.explicit, Phase.generate],
    )
    @given(case=op.as_strategy(generation_mode=mode))
    def run(case):
        nonlocal ran
        if time.monotonic() > _state["deadline"]:
            return
        ran += 1
        label = f"{case.method.upper()} {case.path} ({mode.name.lower()})"
        try:
            response = case.call_and_validate(
                base_url=base_url, headers=AUTH, checks=_checks(), timeout=30.0
            )
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as err:  # failed checks (an exception group): report them all
            failures.append(f"{label}: {type(err).__name__}: {str(err)[:600]}")
            response = None
        if response is not None:
            code = response.status_code
            _state["by_status"][code] = _state["by_status"].get(code, 0) + 1
            if code >= 500:
                failures.append(f"{label}: {code} {response.text[:300]}")
            _tidy(base_url, case.method.upper(), case.path, response)

    with contextlib.suppress(Unsatisfiable):  # no invalid request exists (no inputs)
        run()
    return ran


def test_api_conforms_and_never_5xx_and_the_deployment_stays_valid(fuzz_stack):
    from schemathesis import GenerationMode

    base = fuzz_stack.base_url
    _state["deployed"].append(_active(base))
    t0 = time.monotonic()
    failures: list[str] = []
    total = 0
    ops = [op for op in _operations(base) if (op.method.upper(), op.path) not in SKIP]
    assert len(ops) >= 20
    reached: dict[str, int] = {}  # operations that ran at least one case, per mode
    for share, mode in ((0.5, GenerationMode.POSITIVE), (1.0, GenerationMode.NEGATIVE)):
        _state["deadline"] = t0 + share * TIME_LIMIT_S
        for op in ops:
            ran = _fuzz_operation(op, base, mode, failures)
            total += ran
            reached[mode.name.lower()] = reached.get(mode.name.lower(), 0) + (ran > 0)
    _state["calls"] = total
    assert total >= len(ops), total
    assert not failures, f"{len(failures)} failing cases of {total}:\n" + "\n".join(failures[:15])

    # Wait for a move the last case may have left stopping.
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if httpx.get(f"{base}/status", timeout=10.0).json().get("move") is None:
            break
        time.sleep(0.2)
    final = _active(base)
    by_status = sorted(_state["by_status"].items())
    print(f"schemathesis: {len(ops)} operations (reached {reached}), {total} requests {by_status}")
    assert final in _state["deployed"], (final, _state["deployed"][-5:])
