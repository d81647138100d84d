"""The REST API fuzzed against its own OpenAPI schema (schemathesis), with the token.

A real target (virtual clock) and a real uvicorn host (``host.stack.LocalStack``).
Every operation of ``/openapi.json`` gets up to ``MAX_EXAMPLES`` generated
requests (valid and invalid), bounded by ``TIME_LIMIT_S`` of wall time for the
whole module: the operations are fuzzed in ``PARTS`` parametrised tests (every
``PARTS``-th operation of the schema's list), each its own xdist group
(tests/conftest.py) so that both workers share the fuzz; a part gets its operations'
share of the budget times the number of workers that run parts at once (1 without
xdist); in a part the positive pass may use up to half of it, the negative pass the
rest (on a loaded machine the positive pass alone used to take the whole budget).
Checked on every response: no 5xx, and the response conforms to the schema
(status code documented, body matching its schema, content type).

A move the fuzz starts is stopped right away (a generated 1e-6 m/s ramp would run
for days), an E-stop is reset, so later requests still meet an ACTIVE target.
After each part, the deployment on the target (``GET /status`` ``active``) is one
that a successful request put there: the initial one, or the ``active`` of a 2xx
``POST /deploy`` or ``POST /moves`` reply — never a mix or a half-applied one.

The test's own requests (``/status`` after each case, ``/stop``, ``/reset``) go
through one keep-alive ``httpx.Client``: ``httpx.get`` builds a client per call,
whose TLS context loads the CA bundle (a profile of the one-test module: 20.4 s of
its 40.6 s in ``load_verify_locations``, 267 calls, for plain-HTTP loopback).
"""

from __future__ import annotations

import contextlib
import os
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
#: The module's operations are fuzzed in this many tests (xdist groups of their own).
PARTS = 4
#: Operations whose generated examples would only stream forever.
SKIP = {("GET", "/telemetry/stream")}

_state: dict = {"deadline": None, "by_status": {}}


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    s = start_stack(tmp_path_factory.mktemp("fuzz"), virtual_clock=True)
    yield s
    kill_stack(s)


@pytest.fixture(scope="module")
def http(fuzz_stack: LocalStack) -> Iterator[httpx.Client]:
    """The test's own requests to the fuzzed host (keep-alive, one TLS-free client)."""
    with httpx.Client(base_url=fuzz_stack.base_url, timeout=10.0) as c:
        yield c


@pytest.fixture(scope="module")
def operations(fuzz_stack: LocalStack) -> list:
    """The schema's operations but ``SKIP`` (read once a module's stack)."""
    return [
        op for op in _operations(fuzz_stack.base_url) if (op.method.upper(), op.path) not in SKIP
    ]


@pytest.fixture(scope="module")
def deployed(http: httpx.Client) -> list[dict]:
    """The deployments a successful request made on the module's stack: the initial one
    first (the parts that run on one stack share it)."""
    return [_active(http)]


ACTIVE_KEYS = ("controller", "shaper", "plant", "limits")


def _active(http: httpx.Client) -> dict:
    st = http.get("/status").json()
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


def _tidy(http: httpx.Client, deployed: list, method: str, path: str, response) -> None:
    """Stop a move the fuzz started, reset an E-stop; remember what was deployed."""
    ok = 200 <= response.status_code < 300
    if ok and method == "POST" and path == "/deploy":
        active = response.json().get("active") or {}
        deployed.append({k: active.get(k) for k in ACTIVE_KEYS})
    if ok and method == "POST" and path == "/moves":
        http.post("/stop", headers=AUTH)
        # A move that deployed its shaper changed the deployment: record it too.
        deployed.append(_active(http))
    st = http.get("/status").json()
    if st.get("state") == "FAULT":
        http.post("/reset", headers=AUTH)


def _fuzz_operation(
    op, base_url: str, http: httpx.Client, deployed: list, mode, failures: list
) -> int:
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
            _tidy(http, deployed, case.method.upper(), case.path, response)

    with contextlib.suppress(Unsatisfiable):  # no invalid request exists (no inputs)
        run()
    return ran


@pytest.mark.parametrize("part", range(PARTS), ids=lambda i: f"part{i + 1}of{PARTS}")
def test_api_conforms_and_never_5xx_and_the_deployment_stays_valid(
    part, fuzz_stack, http, deployed, operations
):
    from schemathesis import GenerationMode

    base = fuzz_stack.base_url
    t0 = time.monotonic()
    failures: list[str] = []
    total = 0
    every = operations
    assert len(every) >= 20
    ops = every[part::PARTS]
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))  # set by xdist
    budget_s = TIME_LIMIT_S * min(workers, PARTS) * len(ops) / len(every)
    reached: dict[str, int] = {}  # operations that ran at least one case, per mode
    for share, mode in ((0.5, GenerationMode.POSITIVE), (1.0, GenerationMode.NEGATIVE)):
        _state["deadline"] = t0 + share * budget_s
        for op in ops:
            ran = _fuzz_operation(op, base, http, deployed, mode, failures)
            total += ran
            reached[mode.name.lower()] = reached.get(mode.name.lower(), 0) + (ran > 0)
    assert total >= len(ops), total
    assert not failures, f"{len(failures)} failing cases of {total}:\n" + "\n".join(failures[:15])

    # Wait for a move the last case may have left stopping.
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if http.get("/status").json().get("move") is None:
            break
        time.sleep(0.2)
    final = _active(http)
    by_status = sorted(_state["by_status"].items())
    print(
        f"schemathesis part {part + 1}/{PARTS}: {len(ops)} of {len(every)} operations "
        f"(reached {reached}) in {time.monotonic() - t0:.1f} s, {total} requests; "
        f"so far in this process {by_status}"
    )
    assert final in deployed, (final, deployed[-5:])
