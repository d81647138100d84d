"""Bearer-token checks of the REST API: on every mutating operation of the host's own
OpenAPI schema, 401 (no or malformed ``Authorization``, with ``WWW-Authenticate``)
versus 403 (well-formed, wrong token); the comparison is constant-time; the token
never reaches the log, even at debug level, nor an error body.

tests/host/test_api_errors.py covers a fixed list of calls; here the list is the
schema, so a route added later without the check fails this test.
"""

from __future__ import annotations

import ast
import inspect
import textwrap

import httpx
import pytest

from host.core import security
from tests.host.conftest import TOKEN

pytestmark = pytest.mark.slow


def _mutating_operations(base_url: str) -> list[tuple[str, str]]:
    spec = httpx.get(f"{base_url}/openapi.json").json()
    out = []
    for path, ops in spec["paths"].items():
        for method in ops:
            if method.upper() in ("POST", "PUT", "PATCH", "DELETE"):
                out.append((method.upper(), path))
    return out


def test_every_mutating_operation_answers_401_or_403_as_it_should(sstack):
    # POST /estop needs no token (docs/reliability.md, "E-stop without the token"; tested in
    # tests/host/test_console_api.py).
    ops = [op for op in _mutating_operations(sstack.base_url) if op != ("POST", "/estop")]
    # stop, reset, controllers, shapers, plants, limits, deploy, moves, design
    assert len(ops) >= 9 and ("POST", "/limits") in ops
    cases = {
        None: 401,
        "": 401,
        "Bearer": 401,
        f"Basic {TOKEN}": 401,
        f"Bearer {TOKEN} extra": 401,
        "Bearer wrong-token-0123456789": 403,
        f"Bearer {TOKEN}x": 403,
        f"Bearer {TOKEN[:-1]}": 403,
        f"bearer {TOKEN.upper()}": 403,
    }
    with httpx.Client(base_url=sstack.base_url, timeout=10.0) as http:
        for method, path in ops:
            url = path.replace("{name}", "x")
            for header, want in cases.items():
                headers = {} if header is None else {"Authorization": header}
                r = http.request(method, url, headers=headers, json={})
                assert r.status_code == want, (method, path, header, r.status_code, r.text)
                detail = r.json()["detail"]
                assert detail["field"] == "Authorization" and detail["message"]
                assert TOKEN not in r.text
                if want == 401:
                    assert r.headers.get("www-authenticate") == "Bearer"
            # The right token gets past the check (whatever the body's fate: 2xx/4xx).
            r = http.request(method, url, headers={"Authorization": f"Bearer {TOKEN}"}, json={})
            assert r.status_code not in (401, 403) and r.status_code < 500, (path, r.text)


def test_token_is_compared_in_constant_time():
    """The only comparison of the given token is ``hmac.compare_digest`` (read from the code)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(security.check_bearer)))
    calls = [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Attribute)
        and n.func.attr == "compare_digest"
        and isinstance(n.func.value, ast.Name)
        and n.func.value.id == "hmac"
    ]
    assert len(calls) == 1
    equality_operands = {
        getattr(side, "id", None)
        for n in ast.walk(tree)
        if isinstance(n, ast.Compare) and any(isinstance(op, ast.Eq | ast.NotEq) for op in n.ops)
        for side in (n.left, *n.comparators)
    }
    # ``given`` and ``expected`` (the secrets) appear in no == / != (early-exit) comparison.
    assert not equality_operands & {"given", "expected"}, equality_operands


def test_token_never_in_the_debug_log(sstack):
    base = sstack.base_url
    wrong = "Bearer not-the-token-4242"
    malformed = f"Bearer {TOKEN} {TOKEN}"  # the real token inside a malformed header
    with httpx.Client(base_url=base, timeout=10.0) as http:
        for header in (wrong, malformed, f"Basic {TOKEN}"):
            r = http.post("/stop", headers={"Authorization": header})
            assert r.status_code in (401, 403) and TOKEN not in r.text
        r = http.post("/stop", headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code in (200, 409), r.text
        r = http.get("/status", headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200
    log = (sstack.config.data_dir / "logs" / "host.log").read_text()
    assert "startup complete" in log  # the log is the host's, written during the session
    assert TOKEN not in log and "not-the-token-4242" not in log
