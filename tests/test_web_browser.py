"""The operator's page in a real browser (headless Chromium from the distribution, driven by Playwright), served
by uvicorn on 127.0.0.1 on a free port, the simulated station behind it: the paper's T = 40 s procedure from the
serial typed (as a keyboard-wedge scanner does: the serial, then Enter) to PASS and the report; and an Abort
mid-spin that leaves the table at rest and disabled.

BENCHCTL_SCREENSHOTS=DIR writes a screenshot of every screen there (docs/screens/ holds the committed ones).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("starlette")
uvicorn = pytest.importorskip("uvicorn")
playwright_sync = pytest.importorskip("playwright.sync_api")

from benchctl.web.app import create_app  # noqa: E402
from benchctl.web.service import StationService  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
SHOTS = os.environ.get("BENCHCTL_SCREENSHOTS")

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium (apt-get install chromium)")


def shot(page, name):
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"{name}.png"), full_page=True)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """uvicorn in a thread on 127.0.0.1, on a port the OS chose."""
    runs = tmp_path_factory.mktemp("serve") / "runs"
    service = StationService(runs_dir=runs, procedures_dir=ROOT / "procedures")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    config = uvicorn.Config(create_app(service), log_level="warning", lifespan="on")
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not srv.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}", service
    srv.should_exit = True
    thread.join(30)
    sock.close()


@pytest.fixture(scope="module")
def browser():
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    yield page
    context.close()


def progress_percent(page) -> float:
    return float(re.match(r"([\d.]+)", page.locator("#progress-bar").get_attribute("style").split("width:")[1].strip()).group(1))


def start(page, base, serial, procedure="paper-T40"):
    page.goto(base + "/")
    page.locator("#screen-start").wait_for(state="visible")
    page.locator("label.choice", has_text=procedure).click()
    page.locator("#operator").fill("tester")
    page.locator("#dut").click()
    page.keyboard.type(serial)  # a scanner types the serial ...
    page.keyboard.press("Enter")  # ... and presses Enter


def test_paper_T40_through_the_page_to_pass_and_the_report(server, page):
    base, service = server
    page.goto(base + "/")
    page.locator("#screen-start").wait_for(state="visible")
    page.locator("label.choice", has_text="paper-T40").wait_for()
    shot(page, "01-start")
    start(page, base, "DUT-T40-0001")
    progress = []
    for mounting in (1, 2, 3):
        page.locator("#screen-prompt").wait_for(state="visible", timeout=30_000)
        page.wait_for_function(f"document.getElementById('prompt-title').textContent.startsWith('Mounting {mounting} of 3')",
                               timeout=30_000)
        assert page.locator("#prompt-drawing svg").count() == 1
        progress.append(progress_percent(page))
        if mounting == 1:
            shot(page, "02-mounting-prompt")
        page.locator("#confirm").click()
        page.locator("#screen-motion").wait_for(state="visible", timeout=10_000)
        if mounting == 2:  # mid-spin: the live signals, the step, the progress and the bench time left
            page.wait_for_function("document.getElementById('motion-step').textContent.includes('spin') && "
                                   "parseFloat(document.getElementById('rate').textContent) > 1.9", timeout=30_000)
            page.wait_for_timeout(150)  # 7 s of the simulated station's clock: the ramp and the spin in view
            progress.append(progress_percent(page))
            assert re.fullmatch(r"\d+:\d\d", page.locator("#bench-left").text_content())
            shot(page, "03-motion")
    page.locator("#screen-verdict").wait_for(state="visible", timeout=300_000)  # solve + report on a loaded host
    assert page.locator("#verdict").text_content() == "PASS"
    assert all(b > a for a, b in zip(progress, progress[1:])), progress  # the bar advanced at every look
    assert progress[0] < 5 and progress[-1] > 50
    assert "DUT-T40-0001" in page.locator("#verdict-dut").text_content()
    assert page.locator("#checks tbody tr").count() >= 6
    shot(page, "04-verdict")
    with page.context.expect_page() as new_page:
        page.locator("#report-link").click()
    report = new_page.value
    report.wait_for_load_state()
    assert "DUT-T40-0001" in report.locator("h1").text_content()
    assert report.locator("svg").count() >= 1
    shot(report, "05-report")
    run = next(iter(service.runs.values()))
    assert run.status == "complete" and run.verdict == "PASS" and run.table["at_rest"]


def test_abort_mid_spin_from_the_page_leaves_the_table_at_rest(server, page):
    base, service = server
    start(page, base, "DUT-ABORT-7")
    page.locator("#screen-prompt").wait_for(state="visible", timeout=30_000)
    page.locator("#confirm").click()
    page.wait_for_function("document.getElementById('motion-step').textContent.includes('spin')", timeout=30_000)
    page.wait_for_function("parseFloat(document.getElementById('rate').textContent) > 1.9", timeout=30_000)
    run = service.current
    assert any(e["event"] == "rate_reached" and e.get("rate_rad_s") for e in run.events)
    page.locator("#screen-motion button.abort").click()
    page.locator("#screen-ended").wait_for(state="visible", timeout=30_000)
    assert page.locator("#ended-title").text_content() == "ABORTED"
    assert page.locator("#ended-table").text_content() == "Table at rest, motor disabled."
    shot(page, "06-aborted")
    assert run.status == "aborted" and run.table["emulator"] == {"idle": True, "rate_rad_s": 0.0}
    names = [e["event"] for e in run.events]
    assert names.index("interrupt") < names.index("table_stopped") < names.index("abort")
    # back to the start screen: the station's recent runs, newest first
    page.locator("#screen-ended button.next").click()
    page.locator("#screen-start").wait_for(state="visible")
    page.wait_for_function("document.querySelectorAll('#recent tbody tr').length >= 2")
    rows = page.locator("#recent tbody tr")
    assert "DUT-ABORT-7" in rows.nth(0).text_content() and "ABORTED" in rows.nth(0).text_content()
    assert "DUT-T40-0001" in rows.nth(1).text_content() and "PASS" in rows.nth(1).text_content()
    shot(page, "07-recent-runs")
