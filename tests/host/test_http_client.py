"""``host.http_client.tls_context``: one TLS context a process, and it still verifies."""

from __future__ import annotations

import ssl

from host.http_client import tls_context


def test_one_tls_context_a_process_that_verifies_peers():
    ctx = tls_context()
    assert tls_context() is ctx  # built once: loading the CA bundle costs ~25 ms of CPU
    assert ctx.verify_mode == ssl.CERT_REQUIRED
    assert ctx.check_hostname
