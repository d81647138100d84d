"""The console's live plot renders the telemetry stream in headless Chromium.

Chromium (Debian's ``chromium``, no driver needed) loads ``/?target=sim1&events=N``
from a real host while a move runs on a real target; the page closes its stream after
N events so the virtual time budget can run out. The DOM must report the points it
received. The plot's pixels are checked in tests/host/test_console.py (Selenium).
"""

from __future__ import annotations

import shutil
import subprocess
import threading

import pytest

from tests.host.conftest import SHORT_MOVE

CHROMIUM = shutil.which("chromium")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="Debian's chromium is not installed "
        "(apt-get install chromium); the live page cannot be rendered",
    ),
]

EVENTS = 25  # stream events the page waits for (~20 ms of telemetry each)


def _chromium(tmp_path, url: str, *extra: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.iterdir()))}"
    args = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=5000",
        "--window-size=1100,700",
        *extra,
        url,
    ]
    return subprocess.run(args, capture_output=True, text=True, timeout=120)


def test_live_page_plots_the_stream(stack, client, tmp_path):
    pos = client.status()["position_m"]
    mover = threading.Thread(target=lambda: client.move(pos + 0.2, **SHORT_MOVE))
    mover.start()
    try:
        url = f"{stack.base_url}/?target=sim1&events={EVENTS}"
        dom = _chromium(tmp_path, url, "--dump-dom")
    finally:
        mover.join(60)
    html = dom.stdout
    assert f'data-events="{EVENTS}"' in html, html[-2000:]
    points = int(html.split('data-points="')[1].split('"')[0])
    # The first event is the host's short history; the other EVENTS-1 are live batches.
    assert points > EVENTS
    assert 'id="live-target">sim1<' in html


def test_index_and_script_are_served(stack):
    import re

    import httpx

    page = httpx.get(stack.base_url + "/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert '<script type="module" src="/static/app.js">' in page.text
    script = httpx.get(stack.base_url + "/static/app.js")
    assert script.status_code == 200 and "javascript" in script.headers["content-type"]
    live = httpx.get(stack.base_url + "/static/js/live.js")
    assert live.status_code == 200 and "EventSource" in live.text
    # No CDN: every script and style sheet comes from this host, uPlot with its licence.
    assert "://" not in page.text and "://" not in script.text and "://" not in live.text
    for ref in re.findall(r'(?:src|href)="([^"]+)"', page.text):
        assert ref.startswith(("/static/", "data:")), ref
    for asset in ("uPlot.iife.min.js", "uPlot.min.css", "LICENSE"):
        r = httpx.get(f"{stack.base_url}/static/vendor/uplot/{asset}")
        assert r.status_code == 200 and len(r.content) > 500, asset
