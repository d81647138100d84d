"""The live page renders and plots the telemetry stream in headless Chromium.

Chromium (Debian's ``chromium``) loads ``/?events=N`` from a real host while a move
runs on a real target; the page closes its stream after N events so the virtual
time budget can run out. The DOM must report the points it received, and the
screenshot must show the three series in their colours.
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

#: Series colours of host/static/app.js, told apart by their dominant channel (the lines
#: are anti-aliased, so a pixel is a blend with white or a neighbouring line).
COLOURS = {
    "ref_m": lambda r, g, b: (r > 150) & (g < 120) & (b < 120),  # d62728 red, dashed
    "base_m": lambda r, g, b: (b > 140) & (r < 120) & (b > g + 20),  # 1f77b4 blue
    "defl_m": lambda r, g, b: (g > 120) & (r < 120) & (b < 120),  # 2ca02c green
}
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
    return subprocess.run(args, capture_output=True, text=True, timeout=60)


def test_live_page_plots_the_stream(stack, client, tmp_path):
    pos = client.status()["position_m"]
    mover = threading.Thread(target=lambda: client.move(pos + 0.2, **SHORT_MOVE))
    mover.start()
    try:
        dom = _chromium(tmp_path, f"{stack.base_url}/?events={EVENTS}", "--dump-dom")
        shot = tmp_path / "page.png"
        _chromium(tmp_path, f"{stack.base_url}/?events={EVENTS}", f"--screenshot={shot}")
    finally:
        mover.join(60)
    html = dom.stdout
    assert f'data-events="{EVENTS}"' in html, html[-2000:]
    points = int(html.split('data-points="')[1].split('"')[0])
    # The first event is the host's short history; the other EVENTS-1 are live batches.
    assert points > EVENTS
    assert 'id="target">sim1<' in html

    import matplotlib.image

    image = matplotlib.image.imread(shot)[..., :3] * 255.0
    plot = image[100:, :]  # below the title and the coloured legend: the canvas
    r, g, b = plot[..., 0], plot[..., 1], plot[..., 2]
    for name, is_colour in COLOURS.items():
        count = int(is_colour(r, g, b).sum())
        # An empty canvas has none of these colours; ~2.5 s of data draws lines ~220 px long.
        assert count > 60, f"{name}: {count} pixels of its colour in the plot"


def test_index_and_script_are_served(stack):
    import httpx

    page = httpx.get(stack.base_url + "/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert '<script src="/static/app.js">' in page.text
    script = httpx.get(stack.base_url + "/static/app.js")
    assert script.status_code == 200 and "EventSource" in script.text
    # No CDN: nothing is loaded from another origin.
    assert "://" not in page.text and "://" not in script.text
