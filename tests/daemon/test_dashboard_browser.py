"""The daemon's web page in a real browser: headless Chromium driven by Selenium (WebDriver, W3C).

The daemon is a real subprocess (``hdrcap daemon`` on the simulated camera, 96×64 frames) started
after a small prelude that (a) gives the camera a make full of markup, as a hostile or broken
device could report, and (b) fails the camera while a flag file exists: every capture raises
:class:`~capture.camera.CameraDisconnected` and every re-open :class:`~capture.camera.CameraError`,
as an unplugged USB camera does; deleting the file plugs it back in.

The login test configures ``http.token`` on the loopback address: with a token, the daemon asks
every request for it, loopback included (the API's rule), so no non-loopback interface is needed.

Needs ``chromium`` and ``chromium-driver`` (Debian) and the ``selenium`` package; skipped, with the
reason, where they are missing; ``HDRCAP_CHROMIUM`` and ``HDRCAP_CHROMEDRIVER`` name other binaries. A screenshot of the page is saved to ``$HDRCAP_TEST_ARTIFACTS``
(default: the test's temporary folder) as ``dashboard.png``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from daemon_harness import patience

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("HDRCAP_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = os.environ.get("HDRCAP_CHROMEDRIVER") or shutil.which("chromedriver") or "/usr/bin/chromedriver"
try:
    import selenium  # noqa: F401
    _missing = None if os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK) else \
        f"no headless browser ({CHROMIUM} and {CHROMEDRIVER}; apt-get install chromium chromium-driver)"
except ImportError:
    _missing = "the selenium package is not installed (pip install selenium)"
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(_missing is not None, reason=f"web page browser tests skipped: {_missing}")]

if _missing is None:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.common.exceptions import (JavascriptException, NoSuchElementException,
                                            StaleElementReferenceException)
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

TOKEN = "browser-test-token-0123456789"
MAKE = '<img src=x onerror="window.pwned=1"><b>Evil & Co'
WAIT_S = patience(60.0)  # upper bound only: every wait returns as soon as its condition holds

PRELUDE = """
    import os
    from capture.camera import CameraDisconnected, CameraError, CameraIdentity
    from capture.daemon import capture_stage  # where the capture loop re-opens the camera
    from capture.cameras.sim import camera as sim

    FLAG = os.environ["HDRCAP_TEST_CAMERA_FAULT"]
    MAKE = os.environ["HDRCAP_TEST_CAMERA_MAKE"]
    real_init, real_capture, real_open = sim.SimCamera.__init__, sim.SimCamera.capture, capture_stage.open_source

    def init(self, *a, **k):
        real_init(self, *a, **k)
        self.identity = CameraIdentity(MAKE, self.identity.model, self.identity.serial)

    def capture(self):
        if os.path.exists(FLAG):
            raise CameraDisconnected("unplugged (test flag file)")
        return real_capture(self)

    def reopen(uri):
        if os.path.exists(FLAG):
            raise CameraError("no such device (test flag file)")
        return real_open(uri)

    sim.SimCamera.__init__, sim.SimCamera.capture, capture_stage.open_source = init, capture, reopen
    import sys
    from capture.cli import main
    sys.exit(main(sys.argv[1:]))
"""


class Daemon:
    """``hdrcap daemon`` in a subprocess after :data:`PRELUDE`; its JSON log events are collected."""

    def __init__(self, tmp: Path, config: str = "") -> None:
        self.fault = tmp / "camera-unplugged"
        cfg = tmp / "hdrcap.toml"
        cfg.write_text("[camera]\nreopen_backoff_s = 0.2\nreopen_backoff_max_s = 0.5\n" + config)
        env = {**os.environ, "PYTHONPATH": str(ROOT), "HDRCAP_STORE": str(tmp / "no-store.sqlite"),
               "HDRCAP_TEST_CAMERA_FAULT": str(self.fault), "HDRCAP_TEST_CAMERA_MAKE": MAKE}
        cmd = [sys.executable, "-c", textwrap.dedent(PRELUDE), "daemon", "--camera", "sim://?width=96&height=64",
               "--frames", "3", "--interval", "1.5", "--out", str(tmp / "out"), "--listen", "127.0.0.1:0",
               "--log-json", "--config", str(cfg)]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True)
        self.events: list[dict] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()
        ev = self.wait_for(lambda: next((e for e in self.events if e.get("event") == "http_listening"), None), "HTTP")
        self.url = f"http://{ev['address']}"

    def _read(self) -> None:
        for line in self.proc.stderr:
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                ev = {"event": "raw", "msg": line.rstrip()}
            with self._lock:
                self.events.append(ev)

    def wait_for(self, pred, what: str):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            with self._lock:
                got = pred()
            if got:
                return got
            assert self.proc.poll() is None, f"daemon exited ({self.proc.returncode}) before {what}: {self.events[-5:]}"
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}; last events {self.events[-5:]}")

    def written(self) -> int:
        return sum(e.get("event") == "bracket_written" for e in self.events)

    def stop(self) -> None:
        self.fault.unlink(missing_ok=True)
        self.proc.terminate()
        try:
            self.proc.wait(timeout=patience(30))
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1280,1700",
              "--disable-extensions", "--no-first-run"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("dashboard"))
    yield d
    d.stop()


def _wait(driver, cond, what: str):
    """Until ``cond()`` holds. A form's POST navigates while the condition looks: an element found on the
    page being left goes stale, a script runs in a document being unloaded; the next poll sees the new page."""
    return WebDriverWait(driver, WAIT_S, poll_frequency=0.1,
                         ignored_exceptions=(NoSuchElementException, StaleElementReferenceException,
                                             JavascriptException)).until(lambda drv: cond(), message=what)


def _text(driver, element_id: str) -> str:
    """An element's text, read in one script call (the page re-renders its tables while we look)."""
    return driver.execute_script("const e = document.getElementById(arguments[0]); return e ? e.textContent : '';",
                                 element_id)


def _errors(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def _newest_row(driver) -> str:
    return driver.execute_script("const td = document.querySelector('#bracket-rows tr td:first-child');"
                                 "return td ? td.textContent : '';")


def test_page_loads_cleanly_and_follows_new_brackets(browser, daemon, tmp_path):
    daemon.wait_for(lambda: daemon.written() >= 1, "a first bracket")
    browser.get(daemon.url + "/")
    _errors(browser)  # start the log from this load
    _wait(browser, lambda: browser.find_element(By.ID, "preview").get_attribute("src") and _newest_row(browser)
          and "bracket" in _text(browser, "preview-caption"), "the first preview and row")
    src, row = browser.find_element(By.ID, "preview").get_attribute("src"), _newest_row(browser)
    seen = daemon.written()
    daemon.wait_for(lambda: daemon.written() > seen, "another bracket")
    _wait(browser, lambda: browser.find_element(By.ID, "preview").get_attribute("src") != src
          and _newest_row(browser) != row, "the page to show the new bracket")
    assert int(_newest_row(browser)) > int(row)
    # the preview really loaded (a broken image has naturalWidth 0), the plots and tables are filled in
    _wait(browser, lambda: browser.execute_script(
        "const i = document.getElementById('preview'); return i.complete && i.naturalWidth === 96;"), "the preview")
    assert "stops relative to the median" in _text(browser, "clipped")
    assert "nominal → true" in _text(browser, "plan") and "no bracket yet" not in _text(browser, "plan")
    assert _text(browser, "camera-state") == "connected" and _text(browser, "health") == "healthy"
    links = browser.execute_script("return [...document.querySelectorAll('#bracket-rows a')].map(a => a.textContent)")
    assert set(links) >= {"preview", "map"}
    out = Path(os.environ.get("HDRCAP_TEST_ARTIFACTS") or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    assert browser.save_screenshot(str(out / "dashboard.png"))
    print(f"screenshot: {out / 'dashboard.png'}")
    assert _errors(browser) == []


def test_a_camera_name_with_markup_is_shown_as_text(browser, daemon):
    browser.get(daemon.url + "/")
    _wait(browser, lambda: _text(browser, "camera").startswith("<img"), "the camera name")
    assert _text(browser, "camera") == f"{MAKE} SimCam SIM-0000"
    assert browser.execute_script("return document.querySelectorAll('#camera *, main img:not(#preview)').length") == 0
    assert browser.execute_script("return window.pwned === undefined")
    assert _errors(browser) == []


def test_the_page_fits_a_phone_screen(browser, daemon):
    size = browser.get_window_size()
    try:
        browser.set_window_size(390, 844)
        browser.get(daemon.url + "/")
        _wait(browser, lambda: _newest_row(browser) and "bracket" in _text(browser, "preview-caption"), "the page")
        width = browser.execute_script("return [document.documentElement.scrollWidth, window.innerWidth]")
        assert width[0] <= width[1], width  # nothing wider than the screen but the scrolling catalog table
        assert browser.execute_script("return document.getElementById('preview').getBoundingClientRect().width") \
            <= width[1]
    finally:
        browser.set_window_size(size["width"], size["height"])


def test_status_shows_the_camera_fault_and_the_recovery(browser, daemon):
    browser.get(daemon.url + "/")
    _wait(browser, lambda: _text(browser, "camera-state") == "connected", "a connected camera")
    daemon.fault.touch()
    try:
        _wait(browser, lambda: _text(browser, "camera-state").startswith("re-opening")
              and _text(browser, "health") == "unhealthy", "the fault on the page")
        assert "camera down" in _text(browser, "health-reason")
        errors = browser.execute_script("const dt = [...document.querySelectorAll('#counters dt')]"
                                        ".find(e => e.textContent === 'camera errors');"
                                        "return dt ? Number(dt.nextElementSibling.textContent) : -1;")
        assert errors >= 1
    finally:
        daemon.fault.unlink()
    seen = daemon.written()
    _wait(browser, lambda: _text(browser, "camera-state") == "connected" and _text(browser, "health") == "healthy",
          "the recovery on the page")
    daemon.wait_for(lambda: daemon.written() > seen, "a bracket after the recovery")
    assert _errors(browser) == []


def test_login_refuses_a_wrong_token_and_admits_the_right_one(browser, tmp_path):
    d = Daemon(tmp_path, config=f'[http]\ntoken = "{TOKEN}"\n')
    try:
        browser.delete_all_cookies()
        browser.get(d.url + "/")
        _wait(browser, lambda: browser.current_url.endswith("/ui/login"), "the redirect to the login form")
        browser.find_element(By.ID, "token").send_keys(TOKEN[:-1] + "X")
        browser.find_element(By.ID, "login").click()
        _wait(browser, lambda: browser.find_element(By.ID, "login-error").is_displayed(), "the refusal")
        assert browser.get_cookies() == []
        browser.get(d.url + "/")
        assert browser.current_url.endswith("/ui/login")
        browser.find_element(By.ID, "token").send_keys(TOKEN)
        browser.find_element(By.ID, "login").click()
        _wait(browser, lambda: browser.current_url == d.url + "/" and _text(browser, "camera").endswith("SIM-0000"),
              "the page after logging in")
        (cookie,) = browser.get_cookies()
        assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and TOKEN not in cookie["value"]
        assert browser.execute_script("return document.cookie") == ""  # no script can read it
        # the wrong token's 401 logged a console error on the login page; the page itself logs none
        browser.get_log("browser")
        browser.refresh()
        _wait(browser, lambda: _text(browser, "state") not in ("", "…"), "the state")
        assert _errors(browser) == []
    finally:
        browser.delete_all_cookies()
        d.stop()
