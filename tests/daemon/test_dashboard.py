"""The daemon's web page without a browser: routes, JSON documents, paging, files, access rules, escaping.

A real :class:`~capture.daemon.pipeline.Pipeline` (96×64 simulated camera, stages not started) behind
the real :class:`~capture.daemon.http.HttpServer` on an ephemeral loopback port; catalog rows are
added through :class:`~capture.daemon.catalog.Catalog` as the daemon adds them. The browser tests
are in ``test_dashboard_browser.py``.
"""

from __future__ import annotations

import http.client
import json
import re
from pathlib import Path
from urllib.parse import urlencode

import numpy as np
import pytest

from capture.daemon import dashboard
from calib.camera_calibration import CameraCalibration
from calib.store import CameraKey
from capture.daemon.catalog import Catalog
from capture.daemon.config import load_config
from capture.daemon.dashboard_data import PAGE_MAX, histogram_stops
from capture.daemon.http import HttpServer
from capture.daemon.pipeline import Pipeline
from capture.cameras import open_source
from merge_cl.merge import CLIPPED_HIGH, CLIPPED_LOW

TOKEN = "s3cret-token-0123456789"
STATIC = Path(dashboard.__file__).parent / "static"
MARKUP = '<img src=x onerror="window.pwned=1">&amp;<script>alert(1)</script>'


@pytest.fixture
def pipe(tmp_path):
    cfg = load_config(None, {"camera.uri": "sim://?width=96&height=64", "output.dir": str(tmp_path / "out"),
                             "http.listen": ""})
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    p = Pipeline(cfg, open_source(cfg.camera_uri), CameraCalibration(CameraKey("sim", "", ""), None),
                 Catalog(cfg.catalog_file), False)
    yield p
    p.catalog.close()


def _serve(p: Pipeline, token: str = "") -> HttpServer:
    s = HttpServer(p, "127.0.0.1:0", token)
    s.start()
    return s


def _req(server: HttpServer, path: str, method: str = "GET", body: bytes | None = None,
         headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    host, port = server.address.rsplit(":", 1)
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    try:
        c.request(method, path, body=body, headers=headers or {})
        r = c.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        c.close()


def _add(cat: Catalog, n: int, status: str = "written", **extra) -> int:
    row = {"captured_at": f"2026-01-01T00:{n // 60:02d}:{n % 60:02d}+00:00", "camera": "hdrcap SimCam SIM-0000",
           "status": status, "nominal_s": [0.001, 0.004], "true_s": [0.001, 0.0039], "clipped_share": 0.01 * n,
           **extra}
    return cat.add(row)


def test_histogram_in_stops_and_clipped_shares_against_a_direct_count():
    """Luminances 2^k·m for known k: each lands in the bin k stops from the median; shares count flags."""
    rng = np.random.default_rng(4)
    stops = rng.choice(np.array([-3.0, -1.0, 0.0, 0.0, 0.0, 2.0, 5.0]), size=(40, 50))
    grey = 0.37 * np.exp2(stops)  # R = G = B: luminance equals the value (BT.709 weights sum to 1)
    radiance = np.repeat(grey[..., None], 3, axis=2).astype(np.float32)
    flags = np.zeros((40, 50), np.uint8)
    flags[:5] = CLIPPED_HIGH
    flags[5:7, :10] = CLIPPED_LOW
    flags[7, :3] = CLIPPED_HIGH | CLIPPED_LOW
    h = histogram_stops(radiance, flags, bin_stops=0.5)
    assert h["pixels"] == 2000
    assert h["clipped_high"] == pytest.approx((250 + 3) / 2000)
    assert h["clipped_low"] == pytest.approx((20 + 3) / 2000)
    counts = np.array(h["counts"])
    assert counts.sum() == 2000
    centres = h["start_stops"] + h["bin_stops"] * np.arange(counts.size)  # left edges
    for k in (-3.0, -1.0, 0.0, 2.0, 5.0):
        i = int(np.searchsorted(centres, k, side="right") - 1)
        assert counts[i] == np.count_nonzero(stops == k), k
    assert h["dynamic_range_stops"] == pytest.approx(8.0)


def test_page_first_load_is_small_self_contained_and_sets_text_only(pipe):
    s = _serve(pipe)
    try:
        code, hdr, page = _req(s, "/")
        assert code == 200 and hdr["content-type"].startswith("text/html")
        csp = hdr["content-security-policy"]
        assert "default-src 'none'" in csp and "script-src 'self'" in csp and "unsafe-inline" not in csp
        assert hdr["x-content-type-options"] == "nosniff"
        html = page.decode()
        refs = re.findall(r'(?:src|href)="([^"]+)"', html)
        assert refs and all(r.startswith("/ui/static/") for r in refs), refs  # nothing from elsewhere
        assert not re.search(r"<script(?![^>]*\bsrc=)", html)  # no inline script (the CSP would block it)
        total = len(page)
        for ref in refs:
            code, _, body = _req(s, ref)
            assert code == 200, ref
            total += len(body)
        assert total < 200_000
        js = (STATIC / "dashboard.js").read_text()
        for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"):
            assert sink not in js, sink
    finally:
        s.close()


def test_brackets_are_paged_newest_first_and_catalog_text_comes_back_verbatim(pipe):
    for n in range(1, 46):
        _add(pipe.catalog, n, **({"status": "discarded", "reason": MARKUP} if n == 40 else {}))
    s = _serve(pipe)
    try:
        seen, before = [], None
        while True:
            q = urlencode({"limit": 20, **({} if before is None else {"before": before})})
            code, hdr, body = _req(s, "/ui/brackets.json?" + q)
            assert code == 200 and hdr["content-type"] == "application/json"
            page = json.loads(body)
            seen.append([r["id"] for r in page["rows"]])
            before = page["next_before"]
            if before is None:
                break
        assert seen == [list(range(45, 25, -1)), list(range(25, 5, -1)), list(range(5, 0, -1))]
        _, _, body = _req(s, "/ui/brackets.json?limit=20")
        row40 = next(r for r in json.loads(body)["rows"] if r["id"] == 40)
        assert row40["reason"] == MARKUP and not row40["has_map"] and not row40["has_preview"]
        _, _, body = _req(s, "/ui/brackets.json?limit=100000")
        assert len(json.loads(body)["rows"]) == min(45, PAGE_MAX)
        code, _, body = _req(s, "/ui/brackets.json?before=-1")
        assert code == 400 and b"before" in body
        _, _, body = _req(s, "/ui/state.json")
        state = json.loads(body)
        assert state["last_failures"][0]["reason"] == MARKUP and state["health"]["ok"]
        assert set(state["retention"]) >= {"max_age_days", "pruned_brackets", "pruned_bytes"}
    finally:
        s.close()


def test_only_catalogued_outputs_of_written_unpruned_brackets_are_served(pipe, tmp_path):
    out = tmp_path / "out"
    prev, rad = out / "a.jpg", out / "a.exr"
    prev.write_bytes(b"\xff\xd8jpeg-bytes")
    rad.write_bytes(b"v/1\x01exr-bytes" * 1000)
    live = _add(pipe.catalog, 1, preview_path=str(prev), radiance_path=str(rad))
    gone = _add(pipe.catalog, 2, preview_path=str(out / "missing.jpg"), radiance_path=str(out / "missing.exr"))
    failed = _add(pipe.catalog, 3, status="failed", preview_path=str(prev), radiance_path=str(rad))
    pruned = _add(pipe.catalog, 4, preview_path=str(prev), radiance_path=str(rad))
    pipe.catalog.mark_pruned(pruned)
    s = _serve(pipe)
    try:
        code, hdr, body = _req(s, f"/ui/file/{live}/preview")
        assert (code, hdr["content-type"], body) == (200, "image/jpeg", prev.read_bytes())
        code, hdr, body = _req(s, f"/ui/file/{live}/map")
        assert code == 200 and body == rad.read_bytes() and hdr["content-disposition"] == 'attachment; filename="a.exr"'
        assert _req(s, f"/ui/file/{gone}/preview")[0] == 404
        for row in (failed, pruned, 999):
            assert _req(s, f"/ui/file/{row}/preview")[0] == 404
        for bad in ("/ui/file/1/../../etc/passwd", "/ui/file/x/map", f"/ui/file/{live}/frames"):
            assert _req(s, bad)[0] == 404, bad
    finally:
        s.close()


def test_with_a_token_the_login_form_sets_an_httponly_strict_cookie(pipe):
    s = _serve(pipe, TOKEN)
    try:
        code, hdr, _ = _req(s, "/")
        assert code == 303 and hdr["location"] == "/ui/login"
        assert _req(s, "/ui/state.json")[0] == 401 and _req(s, "/status")[0] == 401
        assert _req(s, "/ui/static/dashboard.js")[0] == 200  # no data in it: the login page needs its style
        code, _, form = _req(s, "/ui/login")
        assert code == 200 and b'name="token"' in form
        form_hdr = {"Content-Type": "application/x-www-form-urlencoded"}
        code, hdr, page = _req(s, "/ui/login", "POST", urlencode({"token": TOKEN + "x"}).encode(), form_hdr)
        assert code == 401 and "set-cookie" not in hdr and b'<p id="login-error">' in page
        code, hdr, _ = _req(s, "/ui/login", "POST", urlencode({"token": TOKEN}).encode(), form_hdr)
        assert code == 303 and hdr["location"] == "/"
        cookie = hdr["set-cookie"]
        attrs = [a.strip() for a in cookie.split(";")]
        assert "HttpOnly" in attrs and "SameSite=Strict" in attrs and "Path=/" in attrs
        name, value = attrs[0].split("=", 1)
        assert name == dashboard.COOKIE and TOKEN not in value
        jar = {"Cookie": f"{name}={value}"}
        assert _req(s, "/", headers=jar)[0] == 200
        assert _req(s, "/ui/state.json", headers=jar)[0] == 200
        assert _req(s, "/status", headers=jar)[0] == 200  # the API accepts the session too
        assert _req(s, "/ui/state.json", headers={"Cookie": f"{name}={value[:-1]}0"})[0] == 401
        assert _req(s, "/ui/state.json", headers={"Authorization": f"Bearer {TOKEN}"})[0] == 200
    finally:
        s.close()


def test_the_page_is_read_only_and_bounds_the_login_body(pipe):
    s = _serve(pipe, TOKEN)
    try:
        assert _req(s, "/status", "POST", b"x", {"Content-Length": "1"})[0] == 405
        code, _, body = _req(s, "/ui/login", "POST", b"t" * (dashboard.LOGIN_BODY_MAX + 1))
        assert code == 413 and str(dashboard.LOGIN_BODY_MAX).encode() in body
    finally:
        s.close()


def test_without_a_token_loopback_needs_no_login(pipe):
    s = _serve(pipe)
    try:
        assert _req(s, "/")[0] == 200
        code, _, body = _req(s, "/ui/state.json")
        doc = json.loads(body)
        assert code == 200 and doc["camera"]["model"] == "SimCam" and doc["health"]["reason"]
        for path in ("/ui/map.json", "/ui/curve.json", "/ui/drift.json"):
            code, _, body = _req(s, path)
            assert code == 200 and json.loads(body), path
        assert json.loads(_req(s, "/ui/map.json")[2])["histogram"] is None  # nothing merged yet
    finally:
        s.close()


def test_an_unreadable_catalog_is_a_503_naming_the_file_and_the_server_goes_on(pipe, tmp_path):
    pipe.catalog.path = tmp_path / "gone" / "catalog.sqlite"  # the daemon's own connection stays open
    s = _serve(pipe)
    try:
        for path in ("/ui/state.json", "/ui/brackets.json", "/ui/drift.json", "/ui/file/1/map"):
            code, _, body = _req(s, path)
            assert code == 503 and str(pipe.catalog.path).encode() in body and body.count(b"\n") == 1, path
        assert _req(s, "/healthz")[0] == 200 and _req(s, "/ui/map.json")[0] == 200
    finally:
        s.close()
