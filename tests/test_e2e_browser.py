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
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from _support import wait_for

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
        wait_for(healthy, "flexrig serve to become healthy", START_TIMEOUT, 0.5)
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
    # the header shows the truth model from /api/config (issue 12; the default, linear)
    page.wait_for_function("() => document.getElementById('truth-model').textContent "
                           "=== 'linear'", timeout=10_000)
    assert page.locator("#truth-model").is_visible()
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

    s = wait_for(arrived, "the motion to end at (0.45, 0.78)", 30.0, 0.1)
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


# ----------------------------------------------------------------------------- issue 10


def _send(base: str, method: str, path: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _value(page, selector: str) -> str:
    return page.eval_on_selector(selector, "e => e.value")


def test_the_mode_selector_shows_the_servers_mode(page, server):
    """Never a stale default: the selector follows the server (its start mode, then a change
    made by another client), and the switch acts on that mode."""
    base, _ = server
    was = _get(base + "/api/state")[1]["controller"]
    try:
        _send(base, "POST", "/api/controller", {"enabled": False, "mode": "paper+damping"})
        page.wait_for_function(
            "() => { const s = document.querySelector('#controller-mode');"
            " return s.value === 'paper+damping' && !s.disabled; }", timeout=15_000)
        options = page.eval_on_selector("#controller-mode", "s => [...s.options].map(o => o.value)")
        assert "" not in options and {"paper", "damping", "paper+damping"} <= set(options)
        # another client changes the mode: the selector shows it
        _send(base, "POST", "/api/controller", {"enabled": False, "mode": "damping"})
        page.wait_for_function(
            "() => document.querySelector('#controller-mode').value === 'damping'",
            timeout=15_000)
        # the switch switches that mode on (it sends no mode of its own)
        page.click("#controller-toggle")
        page.wait_for_function(
            "() => document.querySelector('#controller-state').dataset.enabled === 'true'",
            timeout=15_000)
        c = _get(base + "/api/state")[1]["controller"]
        assert c["enabled"] is True and c["mode"] == "damping"
        assert _value(page, "#controller-mode") == "damping"
        page.click("#controller-toggle")
        page.wait_for_function(
            "() => document.querySelector('#controller-state').dataset.enabled === 'false'",
            timeout=15_000)
        # mode "off" (the old start state) is shown as such, not as a default of the page;
        # switching on then is the server's 422, and the switch shows "off" again
        _send(base, "POST", "/api/controller", {"enabled": False, "mode": "off"})
        page.wait_for_function(
            "() => document.querySelector('#controller-mode').value === 'off'", timeout=15_000)
        page.click("#controller-toggle")
        page.wait_for_function(
            "() => document.querySelector('#controller-error').textContent.includes('off')",
            timeout=15_000)
        assert "paper+damping" in page.inner_text("#controller-error")  # what to give
        assert not page.is_checked("#controller-toggle")
        assert _get(base + "/api/state")[1]["controller"]["enabled"] is False
    finally:
        _send(base, "POST", "/api/controller", {"enabled": False, "mode": "paper+damping"})
        if was["enabled"]:
            _send(base, "POST", "/api/controller", {"enabled": True})
    assert not page.errors, page.errors


def _slider_agrees(page, key: str) -> bool:
    return page.evaluate(
        f"() => Number(document.querySelector('#gain-{key}').value) === "
        f"Number(document.querySelector('#gain-{key}-slider').value)")


def test_a_rejected_gain_update_shows_each_error_at_its_field(page, server):
    from estimator_core.control.controller import K_BOUNDS, P_BOUNDS
    from estimator_core.tunables import box

    CORNER_BOUNDS_HZ = box("gauge_hz")

    base, _ = server
    before = _get(base + "/api/gains")[1]
    page.wait_for_function("() => document.querySelector('#gain-k').value !== ''",
                           timeout=15_000)
    for key in ("p", "d", "k"):
        assert _slider_agrees(page, key), key
    # a valid P, a K and a gauge corner beyond their bounds: the request is refused whole
    p_new = before["P"] + 1.0 if before["P"] + 1.0 <= P_BOUNDS[1] else before["P"] - 1.0
    page.fill("#gain-p", str(p_new))
    assert _slider_agrees(page, "p")
    page.fill("#gain-k", str(K_BOUNDS[1] + 5.0))
    assert _slider_agrees(page, "k")  # the slider widens to show the typed value
    if not page.eval_on_selector("#gain-corners", "d => d.open"):
        page.click("#gain-corners summary")
    page.fill("#gain-gauge-hz", str(CORNER_BOUNDS_HZ[1] + 1.0))
    page.click("#gains-apply")
    page.wait_for_function(
        "() => !document.querySelector('#gain-k-error').hidden"
        " && !document.querySelector('#gain-gauge-hz-error').hidden", timeout=15_000)
    k_error = page.inner_text("#gain-k-error")
    assert f"[{K_BOUNDS[0]:g}, {K_BOUNDS[1]:g}]" in k_error, k_error  # says what is allowed
    gauge_error = page.inner_text("#gain-gauge-hz-error")
    assert f"[{CORNER_BOUNDS_HZ[0]:g}, {CORNER_BOUNDS_HZ[1]:g}]" in gauge_error, gauge_error
    assert page.eval_on_selector("#gain-p-error", "e => e.hidden")  # P itself was fine
    assert "nothing changed" in page.inner_text("#gains-error")
    # nothing changed, and the fields show the gains in effect again, the rejected marked
    assert _get(base + "/api/gains")[1] == before
    for sel, key in (("#gain-p", "P"), ("#gain-k", "K"), ("#gain-gauge-hz", "gauge_hz")):
        assert float(_value(page, sel)) == pytest.approx(before[key], abs=1e-4), sel
    for key in ("p", "k"):
        assert _slider_agrees(page, key), key
    rejected = "e => e.classList.contains('rejected')"
    assert page.eval_on_selector("#gain-k", rejected)
    assert page.eval_on_selector("#gain-gauge-hz", rejected)
    assert not page.eval_on_selector("#gain-p", rejected)
    page.wait_for_timeout(1200)  # two state polls: the marks stay until the field is edited
    assert page.eval_on_selector("#gain-k", rejected)
    page.fill("#gain-k", str(before["K"]))
    assert not page.eval_on_selector("#gain-k", rejected)
    assert page.eval_on_selector("#gain-k-error", "e => e.hidden")
    assert page.eval_on_selector("#gain-gauge-hz", rejected)  # not edited: still marked
    # the slider drives its box too
    page.eval_on_selector("#gain-p-slider", "(s, v) => { s.value = String(v);"
                          " s.dispatchEvent(new Event('input', {bubbles: true})); }",
                          P_BOUNDS[0] + 0.5)
    assert float(_value(page, "#gain-p")) == pytest.approx(P_BOUNDS[0] + 0.5)
    assert _slider_agrees(page, "p")
    page.fill("#gain-p", str(before["P"]))
    page.fill("#gain-gauge-hz", str(before["gauge_hz"]))
    page.click("#gains-apply")
    page.wait_for_function(
        "() => document.querySelector('#gains-note').textContent === 'applied'", timeout=15_000)
    assert _get(base + "/api/gains")[1] == before
    assert not page.errors, page.errors


def test_the_controller_warning_is_shown_near_the_gains(page, server):
    from estimator_core.control.controller import D_BOUNDS

    base, _ = server
    before = _get(base + "/api/gains")[1]
    assert page.eval_on_selector("#gains-warning", "e => e.hidden")
    try:
        r = _send(base, "PUT", "/api/gains", {"D": D_BOUNDS[1] + 2.0, "allow_unstable": True})
        assert r["warning"]
        page.wait_for_function("() => !document.querySelector('#gains-warning').hidden",
                               timeout=15_000)
        assert r["warning"] in page.inner_text("#gains-warning")
        assert _slider_agrees(page, "d")  # a value outside the box: the slider still shows it
    finally:
        _send(base, "PUT", "/api/gains", {"D": before["D"]})
    page.wait_for_function("() => document.querySelector('#gains-warning').hidden",
                           timeout=15_000)


def test_the_3d_view_panel_maximises_and_shows_the_deflection_factor(page, server):
    base, _ = server
    view = _get(base + "/api/state")[1]["view"]
    assert view is not None and 1.0 <= view["exaggeration"] <= 100.0
    page.wait_for_function(
        "() => /^deflection ×[0-9.]+ (auto|manual)$/"
        ".test(document.querySelector('#viser-exaggeration').textContent)", timeout=15_000)
    # viser's desktop layout needs >= 600 px: a narrower cell shows the page scaled down
    frame = page.eval_on_selector(
        "#viser-frame", "f => [parseFloat(f.style.width), Number(f.dataset.scale),"
                        " f.parentElement.clientWidth]")
    assert frame[0] >= 600 and frame[1] == pytest.approx(min(1.0, frame[2] / 600), abs=2e-3)
    small = page.locator("#viser-panel").bounding_box()
    grid = page.locator("#chart-grid").bounding_box()
    page.click("#viser-maximize")
    page.wait_for_function(
        "() => document.querySelector('#viser-panel').classList.contains('maximized')")
    big = page.locator("#viser-panel").bounding_box()
    assert big["width"] * big["height"] > 4 * small["width"] * small["height"]
    assert big["width"] >= 0.95 * grid["width"] and big["height"] >= 0.95 * grid["height"]
    assert page.get_attribute("#viser-maximize", "aria-pressed") == "true"
    page.keyboard.press("Escape")
    page.wait_for_function(
        "() => !document.querySelector('#viser-panel').classList.contains('maximized')")
    assert page.locator("#viser-panel").bounding_box()["width"] == pytest.approx(small["width"])
    assert not page.errors, page.errors


# ----------------------------------------------------------------------------- issue 13


def test_the_estimator_health_panel_shows_a_detected_fault(page, server):
    """A stuck gauge injected through POST /api/faults shows on the estimator-health panel
    (the detectors' counts from the state); a reset's latch shows as LATCHED."""
    base, _ = server
    page.wait_for_function("() => document.getElementById('estimator-faults').textContent "
                           "!== '–'", timeout=15_000)
    t = _get(base + "/api/state")[1]["t"]
    _send(base, "POST", "/api/faults", {"kind": "gauge-stuck", "target": "gauge2",
                                        "t0": t + 0.2, "duration": 0.3})
    page.wait_for_function("() => document.getElementById('estimator-faults').textContent"
                           ".includes('gauge stuck')", timeout=20_000)
    _send(base, "POST", "/api/estimator/reset")
    page.wait_for_function("() => document.getElementById('estimator-faults').textContent"
                           ".includes('LATCHED')", timeout=20_000)
    assert page.locator("#estimator-faults").get_attribute("class") == "bad"
    _send(base, "DELETE", "/api/faults")
    _send(base, "POST", "/api/controller", {"enabled": False})
    assert not page.errors, page.errors
