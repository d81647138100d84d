"""The web console in a real browser: Debian's chromium driven by Selenium (chromedriver)
against a real host and a real simulated target on loopback (``LocalStack``). The
target runs on the wall clock: on its virtual clock it does not tick while idle, and
the target panel would have no loop timing to show; the moves are short (< 2 s).

Each test acts as a person would (clicks, typing) and checks the page and the host's
REST API agree. Screenshots are kept in the module's output directory under the
pytest basetemp (``console-shots*``); the path is printed.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from host.http_client import HostClient
from host.stack import LocalStack
from tests.host.conftest import EXAMPLES, TOKEN, kill_stack, start_stack

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
try:
    import selenium  # noqa: F401

    HAVE_SELENIUM = True
except ImportError:
    HAVE_SELENIUM = False

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None or CHROMEDRIVER is None,
        reason="Debian's chromium and chromium-driver are not installed "
        "(apt-get install chromium chromium-driver): the console cannot be driven",
    ),
    pytest.mark.skipif(
        not HAVE_SELENIUM, reason="selenium is not installed (pip install -e '.[dev]')"
    ),
]

VIEWPORT = (1280, 800)
TABLET = (768, 1024)


@pytest.fixture(scope="module")
def cstack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    """A target and a host of this module's own: the tests fault it, deploy on it, move it."""
    s = start_stack(tmp_path_factory.mktemp("console-stack"))
    yield s
    kill_stack(s)


@pytest.fixture(scope="module")
def api(cstack: LocalStack) -> Iterator[HostClient]:
    with HostClient(cstack.base_url, TOKEN, timeout_s=30.0) as c:
        yield c


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("console-shots")
    print(f"console screenshots: {out}")
    return out


@pytest.fixture(scope="module")
def browser(cstack: LocalStack):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-background-networking",
        "--disable-component-update",
        "--no-first-run",
        f"--window-size={VIEWPORT[0]},{VIEWPORT[1]}",
    ):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    _viewport(driver, *VIEWPORT)
    driver.get(cstack.base_url + "/")
    yield driver
    driver.quit()


def _viewport(driver, width: int, height: int) -> None:
    driver.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
    )


def _wait(driver, predicate, timeout_s: float = 20.0, what: str = ""):
    """Poll ``predicate(driver)`` until truthy; fail naming ``what`` and the page's log."""
    deadline = time.monotonic() + timeout_s
    last_err = None
    while time.monotonic() < deadline:
        try:
            value = predicate(driver)
            if value:
                return value
        except Exception as err:  # an element not there yet
            last_err = err
        time.sleep(0.1)
    messages = driver.find_element("id", "messages").text
    raise AssertionError(f"timed out waiting for {what}: {last_err!r}\npage messages:\n{messages}")


def _css(driver, selector: str):
    return driver.find_element("css selector", selector)


def _text(driver, selector: str) -> str:
    """The element's rendered text, read in one script call (the target cards are redrawn
    every second: an element found first and read later may be gone)."""
    text = driver.execute_script(
        "const n = document.querySelector(arguments[0]); return n ? n.innerText : null;", selector
    )
    if text is None:
        raise LookupError(f"no element {selector!r}")
    return text.strip()


def _shot(driver, shots: Path, name: str, full: bool = False) -> Path:
    path = shots / f"{name}.png"
    if full:
        height = driver.execute_script("return document.documentElement.scrollHeight")
        _viewport(driver, VIEWPORT[0], int(height))
        time.sleep(0.3)
    driver.save_screenshot(str(path))
    if full:
        _viewport(driver, *VIEWPORT)
    assert path.stat().st_size > 10_000
    return path


def _set_token(driver) -> None:
    if _css(driver, "#token-set").is_displayed():
        return
    _css(driver, "#token-input").send_keys(TOKEN)
    _css(driver, "#token-form button").click()
    _wait(driver, lambda d: _css(d, "#move-btn").is_enabled(), what="controls enabled")


def _fill(driver, form: str, name: str, value: str) -> None:
    field = _css(driver, f"{form} [name={name}]")
    field.clear()
    field.send_keys(value)


def _card(driver, role: str) -> str:
    return _text(driver, f"article.target[data-target=sim1] [data-role={role}]")


def test_target_panel_shows_state_and_timing(browser, shots):
    _wait(browser, lambda d: _card(d, "state") == "ACTIVE", what="sim1 ACTIVE on its card")
    lateness, tet = _card(browser, "lateness"), _card(browser, "tet")
    assert "p50" in lateness and "p99" in lateness and "µs" in lateness
    assert "p99" in tet
    ticks = int(_card(browser, "overruns").split(" of ")[1].split()[0])
    assert ticks > 0  # the loop has run: the numbers are the target's, not placeholders
    assert "controller" in _card(browser, "active")
    assert "at the host" in _card(browser, "telemetry-lost")
    assert _card(browser, "position").endswith("m")
    # No token yet: the controls say why they are disabled; E-stop stays enabled.
    move = _css(browser, "#move-btn")
    assert not move.is_enabled() and "token" in move.get_attribute("title")
    assert _css(browser, ".why-token").is_displayed()
    assert _css(browser, "#estop-btn").is_enabled()
    _shot(browser, shots, "01-targets-no-token")


def test_token_is_asked_once_per_tab(browser):
    _set_token(browser)
    browser.refresh()
    _wait(browser, lambda d: d.execute_script("return document.body.dataset.ready") == "1")
    assert _css(browser, "#token-set").is_displayed()
    _wait(browser, lambda d: _css(d, "#move-btn").is_enabled(), what="controls enabled again")


def test_a_move_from_the_form_runs_plots_and_lands_in_the_runs_table(browser, api, shots):
    _set_token(browser)
    _wait(browser, lambda d: _card(d, "state") == "ACTIVE", what="ACTIVE")
    points_before = int(browser.execute_script("return document.body.dataset.points"))
    runs_before = len(api.runs_list())
    start = api.status()["position_m"]
    _fill(browser, "#move-form", "position_m", f"{start + 0.2:.3f}")
    _fill(browser, "#move-form", "velocity_m_s", "1.0")
    _fill(browser, "#move-form", "dwell_s", "0.5")
    _fill(browser, "#move-form", "tag", "console-move")
    _css(browser, "#move-btn").click()
    _wait(
        browser,
        lambda d: _css(d, "#move-result").get_attribute("data-state") == "done",
        timeout_s=60,
        what="the move done",
    )
    assert "residual vibration" in _text(browser, "#move-result")
    points = int(browser.execute_script("return document.body.dataset.points"))
    assert points > points_before + 10, (points_before, points)
    plot = _css(browser, "#live-plot")
    browser.execute_script("arguments[0].scrollIntoView()", plot)
    time.sleep(0.5)
    png = plot.screenshot_as_png
    (shots / "02-live-plot.png").write_bytes(png)
    # Reference (red, dashed), base (blue) and tip deflection (green) are drawn: an empty
    # plot has none of these colours; a move's 0.2 m over a 10 s window draws long lines.
    for name, rgb in (("ref", (0xD6, 0x27, 0x28)), ("base", (0x1F, 0x77, 0xB4))):
        assert _colour_pixels(png, rgb) > 100, name
    assert _colour_pixels(png, (0x2C, 0xA0, 0x2C)) > 100, "defl"
    runs = api.runs_list()
    assert len(runs) == runs_before + 1 and runs[0]["tag"] == "console-move"
    row = _wait(
        browser,
        lambda d: _css(d, f"#runs-table tr[data-run='{runs[0]['run_id']}']"),
        timeout_s=15,
        what="the run's row",
    )
    assert "console-move" in row.text and "unshaped" in row.text
    assert row.find_element("link text", "MCAP").get_attribute("href").endswith("/mcap")
    _shot(browser, shots, "02-after-move", full=True)


def test_a_move_beyond_travel_shows_the_hosts_error_at_the_position_field(browser, api, shots):
    _set_token(browser)
    moves_before = len(httpx.get(f"{api.base_url}/moves").json())
    travel_max = api.status()["limits_file"]["travel_max_m"]
    _fill(browser, "#move-form", "position_m", str(travel_max + 3.0))
    slot = _css(browser, "#move-form [data-error-for=position_m]")
    # The page's own check says so as the number is typed ...
    _wait(browser, lambda d: "travel_max_m" in slot.text, what="the page's limit note")
    assert slot.get_attribute("data-source") == "page"
    _css(browser, "#move-btn").click()
    # ... and the host's refusal, naming the field and the bound, replaces it.
    _wait(browser, lambda d: slot.get_attribute("data-source") == "host", what="the host's error")
    assert "exceeds the limit travel_max_m" in slot.text and str(travel_max) in slot.text
    assert slot.is_displayed()
    assert "LimitError" in _text(browser, "#messages")
    assert len(httpx.get(f"{api.base_url}/moves").json()) == moves_before  # nothing started
    assert api.status()["move"] is None
    _shot(browser, shots, "03-bad-move")
    _fill(browser, "#move-form", "position_m", str(api.status()["position_m"]))


def test_estop_from_the_page_faults_the_target_and_reset_clears_it(browser, api, shots):
    # E-stop without the token: the host's security model allows it (docs/reliability.md).
    if _css(browser, "#token-set").is_displayed():
        _css(browser, "#token-forget").click()
    _wait(browser, lambda d: not _css(d, "#reset-btn").is_enabled(), what="controls disabled")
    estop = _css(browser, "#estop-btn")
    assert estop.is_enabled() and estop.is_displayed()
    estop.click()
    _wait(browser, lambda d: _card(d, "state") == "FAULT", what="FAULT on the card")
    assert "estop" in _card(browser, "fault")
    st = api.status()
    assert st["state"] == "FAULT" and st["fault"]["code"] == "estop"
    _shot(browser, shots, "04-estop")
    _set_token(browser)
    _wait(browser, lambda d: _css(d, "#reset-btn").is_enabled(), what="reset enabled")
    _css(browser, "#reset-btn").click()
    _wait(browser, lambda d: _card(d, "state") == "ACTIVE", what="ACTIVE after reset")
    assert api.status()["state"] == "ACTIVE"


def test_upload_then_deploy_from_the_page_changes_the_active_shaper(browser, api, shots):
    from selenium.webdriver.support.ui import Select

    _set_token(browser)
    _css(browser, "#upload-form").find_element("xpath", "..").click()  # open <details>
    _css(browser, "#upload-form [name=file]").send_keys(str(EXAMPLES / "pickplace.yaml"))
    _css(browser, "#upload-form button[type=submit]").click()
    _wait(browser, lambda d: "shaper pickplace" in _text(d, "#upload-result"), what="upload")
    assert "pickplace" in [i["name"] for i in api.list_items("shaper")]
    _wait(
        browser,
        lambda d: "pickplace" in [o.text for o in Select(_css(d, "#deploy-shaper")).options],
        what="the shaper in the deploy list",
    )
    Select(_css(browser, "#deploy-shaper")).select_by_value("pickplace")
    # The impulses and the sensitivity curve are shown before deploying.
    _wait(
        browser,
        lambda d: _css(d, "#shaper-preview").get_attribute("data-ready") == "pickplace",
        what="the shaper preview",
    )
    assert "6 impulses" in _text(browser, "#shaper-summary")
    for box in ("#shaper-impulses", "#shaper-sensitivity"):
        assert _css(browser, f"{box} canvas").size["width"] > 100
    assert api.status()["active"]["shaper"] != "pickplace"
    _shot(browser, shots, "05-shaper-preview")
    _css(browser, "#deploy-btn").click()
    _wait(browser, lambda d: _card(d, "active-shaper") == "pickplace", what="active shaper")
    assert api.status()["active"]["shaper"] == "pickplace"
    assert "shaper pickplace" in _text(browser, "#deploy-result")


def test_deploy_from_the_page_changes_the_active_limits(browser, api):
    from selenium.webdriver.support.ui import Select

    # The seed's travel (examples/limits.yaml) under another name: the later tests move.
    api.upload("limits", {"name": "console-limits", "travel_max_m": 1.45})
    _set_token(browser)
    _css(browser, "#deploy-reload").click()
    _wait(
        browser,
        lambda d: "console-limits" in [o.text for o in Select(_css(d, "#deploy-limits")).options],
        what="the limits in the deploy list",
    )
    for kind in ("controller", "shaper", "plant"):
        Select(_css(browser, f"#deploy-{kind}")).select_by_value("")
    Select(_css(browser, "#deploy-limits")).select_by_value("console-limits")
    _css(browser, "#deploy-btn").click()
    _wait(browser, lambda d: "limits console-limits" in _text(d, "#deploy-result"), what="deploy")
    assert api.status()["active"]["limits"] == "console-limits"


def _colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    import io

    import matplotlib.image
    import numpy as np

    image = matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3] * 255.0
    return int((np.abs(image - np.array(rgb)).max(axis=-1) < tol).sum())


def test_overlay_of_two_runs_renders(browser, api, shots):
    _set_token(browser)
    start = api.status()["position_m"]
    target = start - 0.2 if start > 0.5 else start + 0.2
    # Both ways over the same distance: unshaped there, with the pickplace shaper back.
    api.deploy(clear_shaper=True)
    unshaped = api.move(target, velocity_m_s=1.0, dwell_s=1.5, tag="overlay-unshaped")
    shaped = api.move(
        start, velocity_m_s=1.0, dwell_s=1.5, tag="overlay-shaped", shaper="pickplace"
    )
    assert unshaped["state"] == shaped["state"] == "done"
    ids = [unshaped["run_id"], shaped["run_id"]]
    _css(browser, "#runs-refresh").click()
    for run_id in ids:
        box = f"#runs-table tr[data-run='{run_id}'] input[type=checkbox]"
        _wait(browser, lambda d, b=box: _text(d, b) is not None, timeout_s=15, what=run_id)
        browser.execute_script("document.querySelector(arguments[0]).click()", box)
    # Reduction against the unshaped run of the same step length and tip mass.
    row = f"#runs-table tr[data-run='{shaped['run_id']}']"
    assert _text(browser, f"{row} td:nth-child(6)") == "pickplace"
    # A run is listed once pulled and gets its metrics a moment later: the table must redraw
    # when they come (the next refresh, at most 5 s on), not keep the first "–".
    reduction = _wait(
        browser,
        lambda d: (text := _text(d, f"{row} td:nth-child(9)")) != "–" and text,
        timeout_s=12,
        what="the shaped run's reduction",
    )
    assert float(reduction) > 50.0  # ZV⊗ZVD at the model's modes removes most of it
    button = _css(browser, "#overlay-btn")
    assert button.is_enabled()
    button.click()
    plot = _wait(
        browser,
        lambda d: (
            _css(d, "#overlay-plot").get_attribute("data-runs") == ",".join(ids)
            and _css(d, "#overlay-plot")
        ),
        what="the overlay",
    )
    assert "aligned at arrival" in _text(browser, "#overlay-note")
    legend = plot.text
    assert ids[0] in legend and ids[1] in legend and "unshaped" in legend
    browser.execute_script("arguments[0].scrollIntoView()", plot)
    time.sleep(0.3)
    png = plot.screenshot_as_png
    (shots / "06-overlay.png").write_bytes(png)
    # Both curves are drawn: the palette's first two colours (#1f77b4, #d62728).
    assert _colour_pixels(png, (0x1F, 0x77, 0xB4)) > 200
    assert _colour_pixels(png, (0xD6, 0x27, 0x28)) > 200
    _shot(browser, shots, "07-console-full", full=True)


def test_tune_from_the_page_follows_progress_and_shows_the_table(browser, api, shots):
    _set_token(browser)
    form = "#tune-form"
    _fill(browser, form, "verify_loads_kg", "1.481")
    _fill(browser, form, "distance_m", "0.2")
    _fill(browser, form, "dwell_s", "1.5")
    for name, want in (("table3", True), ("step_test", True), ("sysid", False)):
        box = _css(browser, f"{form} [name={name}]")
        if box.is_selected() != want:
            box.click()
    _css(browser, "#tune-btn").click()
    _wait(browser, lambda d: "running" in _text(d, "#tune-state"), what="the job running")
    _wait(browser, lambda d: "deploying controller" in _text(d, "#tune-log"), what="a line")
    _wait(
        browser,
        lambda d: (
            _css(d, "#tune-state").get_attribute("data-state") in ("done", "failed", "cancelled")
        ),
        timeout_s=180,
        what="the tune's end",
    )
    # A failure is shown to the person (and here): the job's error under the log.
    outcome = _text(browser, "#tune-state")
    assert outcome.endswith("done"), (outcome, _text(browser, "#tune-result"))
    table = _text(browser, "#tune-table")
    assert "1.481" in table and "reduction" in table
    links = [a.text for a in browser.find_elements("css selector", "#tune-result a")]
    assert "tune.json" in links and len(links) >= 4  # tune.json, the step's, two moves' runs
    assert api.status()["active"]["shaper"] == "tuned"
    _shot(browser, shots, "08-tune", full=True)


def test_the_console_fits_a_tablet(browser, shots):
    _viewport(browser, *TABLET)
    try:
        time.sleep(0.5)
        width = browser.execute_script("return document.documentElement.scrollWidth")
        assert width <= TABLET[0], f"the page is {width} px wide on a {TABLET[0]} px tablet"
        assert _css(browser, "#estop-btn").is_displayed()
        _shot(browser, shots, "09-tablet")
    finally:
        _viewport(browser, *VIEWPORT)
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    # The only failed requests are the ones the tests provoked on purpose (the host's 4xx).
    assert all(" 4" in e["message"] for e in errors), errors


def test_offline_target_and_unreachable_host_are_shown(browser, cstack, shots):
    """Last of the module: it kills the target, then the host."""
    _set_token(browser)
    cstack.kill("target")
    _wait(browser, lambda d: _card(d, "state") == "OFFLINE", timeout_s=20, what="OFFLINE")
    last_seen = _card(browser, "last-seen")
    assert last_seen.count(":") == 2, last_seen  # a wall-clock time, HH:MM:SS
    move = _css(browser, "#move-btn")
    _wait(browser, lambda d: not move.is_enabled(), what="move disabled")
    assert "offline" in move.get_attribute("title")
    assert _css(browser, "#estop-btn").is_enabled()
    _shot(browser, shots, "10-offline")
    cstack.kill("host")
    _wait(browser, lambda d: _css(d, "#conn").is_displayed(), timeout_s=20, what="the banner")
    assert "host not reachable" in _text(browser, "#conn")
    assert "host not reachable" in _text(browser, "#messages")
