"""A target + host for the security tests: virtual clock, the host logging at debug."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from host.stack import LocalStack
from tests.host.conftest import kill_stack, start_stack


@pytest.fixture(scope="module")
def sstack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    s = start_stack(
        tmp_path_factory.mktemp("sec"), virtual_clock=True, host_args=["--log-level", "debug"]
    )
    yield s
    kill_stack(s)
