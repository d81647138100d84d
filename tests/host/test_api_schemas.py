"""The routes' documented error replies (``error_responses``) and the refusal of
credentials (``auth_error``): one helper each."""

from __future__ import annotations

from host.api.main import create_app
from host.api.schemas import ErrorOut, error_responses
from host.core.config import Settings


def test_error_responses_maps_each_code_to_error_out_in_order():
    out = error_responses(401, 403, 409)
    assert list(out) == [401, 403, 409]
    assert all(v == {"model": ErrorOut} for v in out.values())


def test_state_commands_document_their_error_replies(tmp_path):
    spec = create_app(Settings(data_dir=tmp_path)).openapi()
    for path in ("/stop", "/reset", "/estop"):
        responses = spec["paths"][path]["post"]["responses"]
        for code in ("401", "403", "404", "409", "422"):
            ref = responses[code]["content"]["application/json"]["schema"]["$ref"]
            assert ref.endswith("/ErrorOut"), (path, code)


def test_auth_error_401_asks_for_a_bearer_token_403_does_not():
    from host.core.security import auth_error

    e401 = auth_error(401, "missing")
    assert e401.status_code == 401 and e401.headers == {"WWW-Authenticate": "Bearer"}
    assert e401.detail == {"type": "AuthError", "message": "missing", "field": "Authorization"}
    e403 = auth_error(403, "refused", field="Origin")
    assert e403.headers is None
    assert e403.detail == {"type": "AuthError", "message": "refused", "field": "Origin"}
