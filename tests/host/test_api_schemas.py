"""The routes' documented error replies come from one helper (``error_responses``)."""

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
