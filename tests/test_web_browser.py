"""The dashboard in a real browser: Debian's headless Chromium, driven by Selenium,
against a simulated workstation running a job behind a Zenoh router.

What a farmer would check: the page follows the workstation's state, a slot turns
planted, an e-stop shows as an alert, an action without the token is refused, and the
evidence pictures open on a click. Screenshots go to ``$CVFD_SCREENSHOTS`` (the README's
are made with ``CVFD_SCREENSHOTS=docs/images``), else to the test's temporary folder.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from workstation_fixtures import PANEL, SPEC, free_port

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
TOKEN = "browser-test-token-0123"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None or CHROMEDRIVER is None,
        reason="needs Debian's chromium and chromium-driver (scripts/test installs them)",
    ),
]


@pytest.fixture
def browser():
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # Selenium Manager must never fetch a browser or driver
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1360,1000",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def farm(make_cell):
    """A workstation (arm paced to the wall clock, so a person could watch) and the
    dashboard, both clients of one router."""
    from cvfd.bus.transport import open_router
    from cvfd.web import Dashboard, WebConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    try:
        cell = make_cell(bus=True, prefix="cvf/farm/ws0", save_captures=True, router=endpoint, real_time_factor=1.0)
        cell.client()
        config = WebConfig(port=0, connect=[endpoint], key=["cvf/farm/*"], token=TOKEN)
        with Dashboard(config) as dashboard:
            yield cell, dashboard
    finally:
        router.close()


def _until(driver, script: str, timeout_s: float = 30.0):
    """Poll ``script`` (JavaScript returning a value) in the page until it is truthy."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"the page never satisfied: {script}\n{driver.find_element('tag name', 'body').text[:2000]}")


def _shots() -> Path:
    return Path(os.environ.get("CVFD_SCREENSHOTS", "")) if os.environ.get("CVFD_SCREENSHOTS") else Path()


def test_the_farmer_sees_the_job_its_evidence_and_an_alert(farm, browser, tmp_path):
    cell, dashboard = farm
    shots = _shots() if os.environ.get("CVFD_SCREENSHOTS") else tmp_path
    shots.mkdir(parents=True, exist_ok=True)
    browser.get(dashboard.url)
    card = "document.querySelector('section.ws')"
    _until(browser, f"return {card} && {card}.querySelector('[data-testid=state]').textContent === 'idle'")
    assert "has no e-stop" in browser.find_element("css selector", "[data-testid=safety]").text
    # not logged in: the action buttons are off, and an action sent anyway is refused
    assert _until(browser, f"return [...{card}.querySelectorAll('[data-action]')].every(b => b.disabled)")
    status = browser.execute_async_script(
        "const done = arguments[0]; fetch('/api/action', {method: 'POST', headers: {'Content-Type': "
        "'application/json'}, body: JSON.stringify({workstation: 'cvf/farm/ws0', command: 'pause'})})"
        ".then(r => done(r.status));"
    )
    assert status == 401 and cell.ws.machine.state == "idle"
    # every state the page shows is recorded: the job must appear, then idle again
    browser.execute_script(
        "window.seen = []; setInterval(() => { const s = document.querySelector('[data-testid=state]')?.textContent;"
        " if (s && s !== window.seen[window.seen.length - 1]) window.seen.push(s); }, 50);"
    )
    cell.cmd("panel_arrival", panel_id=PANEL, spec=SPEC, job="transplant", slots=[[1, 1], [1, 2]])
    _until(browser, f"return {card}.querySelector('[data-slot=\"1,1\"]')?.dataset.state === 'planted'", 90.0)
    cell.wait_state("idle", timeout_s=90.0)
    seen = _until(
        browser, "return window.seen.length >= 3 && window.seen[window.seen.length - 1] === 'idle' && window.seen"
    )
    assert seen[0] == "idle" and any(s.startswith("job_") for s in seen), seen
    _until(browser, f"return {card}.querySelector('[data-slot=\"1,2\"]')?.dataset.state === 'planted'", 30.0)
    _until(browser, f"return {card}.querySelectorAll('[data-testid=history] tr').length >= 3")  # header + 2
    browser.save_screenshot(str(shots / "dashboard.png"))
    # logged in: the buttons come on; a click on a slot opens its pictures
    browser.find_element("id", "token").send_keys(TOKEN)
    browser.find_element("id", "login-button").click()
    _until(browser, "return document.getElementById('session-text').textContent === 'logged in'")
    _until(browser, f"return [...{card}.querySelectorAll('[data-action]')].every(b => !b.disabled)")
    browser.execute_script(
        f"{card}.querySelector('[data-slot=\"1,1\"]').dispatchEvent(new MouseEvent('click', {{bubbles: true}}))"
    )
    roles = _until(
        browser,
        f"const im = [...{card}.querySelectorAll('[data-testid=evidence] img')]; "
        "return im.length >= 2 && im.every(i => i.complete && i.naturalWidth > 0) && im.map(i => i.alt)",
    )
    assert roles[0] == "fit" and "after" in roles
    assert "seated" in browser.find_element("css selector", "section.ws .detail").text
    browser.save_screenshot(str(shots / "dashboard-evidence.png"))
    # a logged-in action goes through to the daemon, which answers (idle: pause refused)
    browser.find_element("css selector", "section.ws .actions [data-action=pause]").click()
    message = _until(
        browser, "const m = document.getElementById('message').textContent; return m.includes('pause') && m"
    )
    assert "pause refused (StateError)" in message
    # an e-stop at the cell: a prominent alert and the badge
    cell.cmd("estop", reason="door opened")
    alert = _until(
        browser, "return [...document.querySelectorAll('[data-testid=alert]')].map(a => a.textContent).join('|')"
    )
    assert "e-stopped (door opened)" in alert
    assert _until(browser, f"return {card}.querySelector('[data-testid=health]').textContent") == "ESTOP"
    browser.save_screenshot(str(shots / "dashboard-alert.png"))
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE" and "/api/action" not in e["message"]]
    assert not errors, json.dumps(errors)[:1000]
    cell.cmd("reset")
    cell.wait_state("idle", timeout_s=60.0)


def test_the_page_follows_cvfd_sim(browser, tmp_path):
    """``cvfd sim --web PORT``: the whole main job (the farmer teaching, the transplant, the
    harvest) as the dashboard shows it while it runs."""
    import subprocess
    import sys

    port = free_port()
    argv = [sys.executable, "-m", "cvfd", "sim", "--slots", "2", "--web", str(port), "--out", str(tmp_path)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        for line in proc.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if "the dashboard (read-only) is at" in line:
                break
        browser.get(f"http://127.0.0.1:{port}/")
        browser.execute_script(
            "window.seen = []; window.planted = 0; window.harvested = 0; setInterval(() => {"
            " const s = document.querySelector('[data-testid=state]')?.textContent;"
            " if (s && s !== window.seen[window.seen.length - 1]) window.seen.push(s);"
            " const n = (st) => document.querySelectorAll(`section.ws [data-state=${st}]`).length;"
            " window.planted = Math.max(window.planted, n('planted'));"
            " window.harvested = Math.max(window.harvested, n('harvested')); }, 50);"
        )
        _until(browser, "return window.harvested >= 1", 240.0)
        seen = browser.execute_script("return window.seen")
        planted = browser.execute_script("return window.planted")
        events = browser.execute_script("return document.querySelector('section.ws .events').textContent")
        lines += proc.stdout.readlines()  # type: ignore[union-attr]
        assert proc.wait(timeout=120) == 0, "".join(lines[-40:])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # the farmer's teaching: seen live, or at least in the events the dashboard kept
    assert ("teaching" in seen or "demonstration_saved" in events) and any(s.startswith("job_") for s in seen), seen
    assert planted >= 2, planted  # the farmer's slot and at least one of the job's
