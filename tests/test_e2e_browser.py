"""End to end in a real browser: Debian's chromium, driven by Playwright, on the dashboard of a
real `flexrig serve` process. The test command installs chromium (scripts/install-chromium);
without it this test fails, it never skips. The screenshot is saved as a test artefact in
test-artifacts/dashboard.png."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
START_TIMEOUT = 600.0  # s: a cold numba cache compiles the closed loop first


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, json.loads(r.read())


def _wait(pred, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


@pytest.fixture(scope="module")
def server():
    assert Path(CHROMIUM).exists() or shutil.which("chromium"), (
        "Debian's chromium is missing: the test command installs it with "
        "scripts/install-chromium (apt-get install chromium)")
    port, viser_port = _free_port(), _free_port()
    log = (ARTIFACTS / "e2e-server.log")
    ARTIFACTS.mkdir(exist_ok=True)
    out = log.open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--host", "127.0.0.1", "--port",
         str(port), "--viser-port", str(viser_port)],
        cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=dict(os.environ))
    base = f"http://127.0.0.1:{port}"

    def healthy():
        if proc.poll() is not None:
            raise AssertionError(f"flexrig serve exited with {proc.returncode}:\n"
                                 f"{log.read_text()[-3000:]}")
        try:
            return _get(base + "/api/health", 2.0)[0] == 200
        except (urllib.error.URLError, OSError, ValueError):
            return False

    try:
        _wait(healthy, START_TIMEOUT, "flexrig serve to become healthy", 0.5)
        yield base, proc
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        out.close()


@pytest.fixture(scope="module")
def page(server):
    from playwright.sync_api import sync_playwright

    base, _ = server
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        pg = browser.new_page(viewport={"width": 1440, "height": 900})
        errors: list[str] = []
        pg.on("pageerror", lambda exc: errors.append(str(exc)))
        pg.goto(base + "/", wait_until="domcontentloaded")
        pg.errors = errors
        yield pg
        browser.close()


def _stats(pg) -> dict:
    return pg.evaluate("() => ({...window.__stats})")


def test_dashboard_streams_and_plots_update(page):
    page.wait_for_function("() => window.__stats && window.__stats.connected === true",
                           timeout=30_000)
    page.wait_for_function("() => window.__stats.frames > 20 && window.__stats.fps > 0",
                           timeout=30_000)
    s0 = _stats(page)
    page.wait_for_timeout(1500)
    s1 = _stats(page)
    assert s1["frames"] > s0["frames"] and s1["samples"] > s0["samples"]
    assert s1["lastK"] > s0["lastK"]
    for chart in ("chart-xy", "chart-error", "chart-curvature", "chart-drives", "chart-nis"):
        assert page.locator(f"#{chart} canvas").count() >= 1, chart
    assert page.locator("#connection-status").get_attribute("data-state") == "open"
    assert not page.errors, page.errors


def test_trajectory_from_the_form_and_a_server_422(page, server):
    base, _ = server
    st = _get(base + "/api/state")[1]
    assert st["mode"] == "idle"
    k_before = st["k"]
    page.select_option("#traj-type", "line")
    page.fill("#line-end-x", "0.45")
    page.fill("#line-end-y", "0.78")
    page.fill("#line-duration", "0.5")
    page.fill("#line-hold", "0")
    page.click("#traj-submit")
    page.wait_for_function(
        "() => document.querySelector('#trajectory-result').textContent.trim().length > 0",
        timeout=15_000)
    assert page.locator("#trajectory-error").inner_text().strip() == ""

    def arrived():
        s = _get(base + "/api/state")[1]
        return s["mode"] == "idle" and s["commanded_pose"] == [0.45, 0.78] and s

    s = _wait(arrived, 30.0, "the motion to end at (0.45, 0.78)")
    assert s["k"] > k_before
    # far too fast for the drives: the server's 422 message is shown, nothing moves
    page.fill("#line-end-x", "0.55")
    page.fill("#line-end-y", "0.70")
    page.fill("#line-duration", "0.02")
    page.click("#traj-submit")
    page.wait_for_function(
        "() => document.querySelector('#trajectory-error').textContent.trim().length > 0",
        timeout=15_000)
    message = page.locator("#trajectory-error").inner_text()
    assert "limit" in message, message
    after = _get(base + "/api/state")[1]
    assert after["mode"] == "idle" and after["commanded_pose"] == [0.45, 0.78]


def test_controller_toggle_shows_in_page_and_state(page, server):
    base, _ = server
    was = _get(base + "/api/state")[1]["controller"]["enabled"]
    page.click("#controller-toggle")
    want = "false" if was else "true"
    page.wait_for_function(
        f"() => document.querySelector('#controller-state').dataset.enabled === '{want}'",
        timeout=15_000)
    assert _get(base + "/api/state")[1]["controller"]["enabled"] is (not was)
    page.wait_for_timeout(1500)  # let the plots show the change before the picture
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "dashboard.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000
    stats = _stats(page)
    (ARTIFACTS / "dashboard-stats.json").write_text(json.dumps(stats, indent=2))
    assert not page.errors, page.errors
