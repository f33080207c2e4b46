"""The daemon's web page: ``/`` and the ``/ui/…`` routes it reads, served by :mod:`.http`'s server.

One page (``static/index.html`` + ``dashboard.js`` + ``dashboard.css``, no
library, nothing fetched from elsewhere) that polls ``/ui/state.json`` and,
when a new bracket is written, re-reads the others. Polling rather than
server-sent events: each poll is one short request, while an event stream
would hold one of the server's connection threads for as long as a page is
open.

Routes (GET/HEAD; the page is read-only, the login form is the only POST):

* ``/`` — the page; without access, a redirect to the login form.
* ``/ui/login`` — the form (GET) and the token check (POST, ``token=…``).
* ``/ui/static/<file>`` — the page's script, style and icon (no data; no access needed).
* ``/ui/state.json``, ``/ui/map.json``, ``/ui/curve.json``, ``/ui/drift.json``,
  ``/ui/brackets.json?before=ID&limit=N`` — :mod:`.dashboard_data`'s documents.
* ``/ui/file/<id>/preview``, ``/ui/file/<id>/map`` — a catalogued bracket's preview or
  radiance map (only files the catalog lists as a written bracket's outputs).

Access follows the API's rule (:mod:`.http`): with no ``http.token`` (loopback only)
everything is open; with one, a request needs ``Authorization: Bearer <token>`` or
the session cookie the login form sets — ``HttpOnly`` (no script reads it),
``SameSite=Strict`` (no other site's page sends it), its value an HMAC-SHA256 of
the token (RFC 2104), so the token itself is never stored in the browser.

Every response carries a Content-Security-Policy (W3C CSP Level 3) allowing only
this server's own script, style, images and fetches and no inline script, so
camera- or catalog-supplied text could not run as script even if it reached the
page as markup; the page itself only ever sets text (``textContent``).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import shutil
import sqlite3
from http.cookies import CookieError, SimpleCookie
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs

from . import dashboard_data as data
from .http_server import send_body

if TYPE_CHECKING:
    from http.server import BaseHTTPRequestHandler

    from .pipeline import Pipeline

__all__ = ["owns", "handle_get", "handle_post", "cookie_authorized", "session_value", "COOKIE", "CSP",
           "LOGIN_BODY_MAX"]

log = logging.getLogger("hdrcap.daemon.dashboard")
#: Name of the session cookie the login form sets.
COOKIE = "hdrcap_session"
#: Largest login form body accepted, bytes (a token is at most a few hundred characters).
LOGIN_BODY_MAX = 4096
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
       "form-action 'self'; base-uri 'none'; frame-ancestors 'none'")
_STATIC = {"index.html": "text/html; charset=utf-8", "login.html": "text/html; charset=utf-8",
           "dashboard.js": "text/javascript; charset=utf-8", "dashboard.css": "text/css; charset=utf-8",
           "icon.svg": "image/svg+xml"}
_FILE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".exr": "image/x-exr", ".hdr": "image/vnd.radiance",
               ".pfm": "application/octet-stream"}
_cache: dict[str, bytes] = {}


def owns(path: str) -> bool:
    """Whether ``path`` (without its query) is one of the page's routes."""
    return path == "/" or path.startswith("/ui/")


def session_value(token: str) -> str:
    """The cookie value that stands for ``token``: HMAC-SHA256(token, purpose), hex."""
    return hmac.new(token.encode(), b"hdrcap dashboard session", hashlib.sha256).hexdigest()


def cookie_authorized(cookie_header: str | None, token: str) -> bool:
    """Whether the request's ``Cookie`` header carries the session cookie of ``token`` (constant-time)."""
    if not token or not cookie_header:
        return False
    try:
        jar = SimpleCookie()
        jar.load(cookie_header)
    except CookieError:
        return False
    got = jar.get(COOKIE)
    return got is not None and hmac.compare_digest(got.value.encode(), session_value(token).encode())


def _static(name: str) -> bytes:
    if name not in _cache:
        _cache[name] = resources.files(__package__).joinpath("static", name).read_bytes()
    return _cache[name]


def _reply(h: "BaseHTTPRequestHandler", code: int, body: bytes, ctype: str,
           extra: dict[str, str] | None = None) -> None:
    send_body(h, code, body, ctype, {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
                                     "Referrer-Policy": "no-referrer", **(extra or {})})


def _text(h: "BaseHTTPRequestHandler", code: int, text: str, extra: dict[str, str] | None = None) -> None:
    _reply(h, code, (text + "\n").encode(), "text/plain; charset=utf-8", extra)


def _json(h: "BaseHTTPRequestHandler", doc: Any) -> None:
    _reply(h, 200, json.dumps(doc, default=str, allow_nan=False).encode(), "application/json")


def _login_page(failed: bool) -> bytes:
    page = _static("login.html")
    if failed:  # a fixed message: nothing from the request is echoed
        page = page.replace(b'<p id="login-error" hidden>', b'<p id="login-error">')
    return page


def _int_arg(query: dict[str, list[str]], name: str, default: int | None) -> int | None:
    v = query.get(name, [None])[-1]
    if v is None or v == "":
        return default
    if not v.isdigit() or len(v) > 18:
        raise ValueError(f"{name} must be a non-negative integer, got {v[:40]!r}")
    return int(v)


def _send_file(h: "BaseHTTPRequestHandler", path: Path, download: bool) -> None:
    try:
        f = path.open("rb")
    except OSError:
        _text(h, 404, "that bracket's file is gone")
        return
    with f:
        size = path.stat().st_size
        h.send_response(200)
        h.send_header("Content-Type", _FILE_TYPES.get(path.suffix.lower(), "application/octet-stream"))
        h.send_header("Content-Length", str(size))
        h.send_header("Cache-Control", "no-store")
        h.send_header("Content-Security-Policy", CSP)
        h.send_header("X-Content-Type-Options", "nosniff")
        if download:
            safe = "".join(c for c in path.name if c.isalnum() or c in "._-") or "map"
            h.send_header("Content-Disposition", f'attachment; filename="{safe}"')
        h.end_headers()
        if h.command != "HEAD":
            shutil.copyfileobj(f, h.wfile, 1 << 20)


def handle_get(h: "BaseHTTPRequestHandler", p: "Pipeline", path: str, query_string: str, authorized: bool) -> None:
    """Answer a GET/HEAD of one of the page's routes (:func:`owns`); ``authorized``: the request passed
    the API's access rule (no token configured, the bearer header, or the session cookie)."""
    if path == "/ui/login":
        _reply(h, 200, _login_page(False), _STATIC["login.html"])
        return
    if path.startswith("/ui/static/"):
        name = path[len("/ui/static/"):]
        if name in _STATIC and name.endswith((".js", ".css", ".svg")):
            _reply(h, 200, _static(name), _STATIC[name])
        else:
            _text(h, 404, "not found")
        return
    if not authorized:
        if path == "/":
            _reply(h, 303, b"", "text/plain; charset=utf-8", {"Location": "/ui/login"})
        else:
            _text(h, 401, "unauthorized: log in at /ui/login or send the bearer token")
        return
    query = parse_qs(query_string, keep_blank_values=True)
    try:
        _authorized_get(h, p, path, query)
    except ValueError as exc:
        _text(h, 400, f"bad request: {exc}")
    except sqlite3.Error as exc:  # the daemon goes on; the page says so and retries
        log.warning("dashboard: cannot read the catalog %s: %s", p.catalog.path, exc)
        _text(h, 503, f"cannot read the catalog {p.catalog.path}: {exc}")


def _authorized_get(h: "BaseHTTPRequestHandler", p: "Pipeline", path: str, query: dict[str, list[str]]) -> None:
    if path == "/":
        _reply(h, 200, _static("index.html"), _STATIC["index.html"])
    elif path == "/ui/state.json":
        _json(h, data.state_document(p))
    elif path == "/ui/map.json":
        _json(h, data.map_document(p))
    elif path == "/ui/curve.json":
        _json(h, data.curve_document(p))
    elif path == "/ui/drift.json":
        _json(h, data.drift_document(p))
    elif path == "/ui/brackets.json":
        _json(h, data.brackets_page(p.catalog.path, _int_arg(query, "before", None),
                                    _int_arg(query, "limit", 20) or 1))
    elif path.startswith("/ui/file/"):
        parts = path[len("/ui/file/"):].split("/")
        if len(parts) != 2 or not parts[0].isdigit() or len(parts[0]) > 18 or parts[1] not in ("map", "preview"):
            _text(h, 404, "not found (/ui/file/<id>/map or /ui/file/<id>/preview)")
            return
        f = data.output_path(p.catalog.path, int(parts[0]), parts[1])
        if f is None:
            _text(h, 404, f"bracket {parts[0]} has no {parts[1]} (not written, or pruned by retention)")
        else:
            _send_file(h, f, download=parts[1] == "map")
    else:
        _text(h, 404, "not found")


def handle_post(h: "BaseHTTPRequestHandler", path: str, token: str) -> None:
    """The login form's POST: a right token sets the session cookie and redirects to the page; a wrong
    one answers 401 with the form again. Any other POST is refused: the page is read-only."""
    if path != "/ui/login":
        _text(h, 405, "method not allowed: the page is read-only", {"Allow": "GET, HEAD"})
        return
    try:
        length = int(h.headers.get("Content-Length") or "")
    except ValueError:
        _text(h, 411, "the login form needs a Content-Length")
        return
    if length < 0 or length > LOGIN_BODY_MAX:
        _text(h, 413, f"login form body over {LOGIN_BODY_MAX} bytes", {"Connection": "close"})
        h.close_connection = True
        return
    body = h.rfile.read(length)
    try:
        got = parse_qs(body.decode("utf-8"), keep_blank_values=True).get("token", [""])[-1]
    except UnicodeDecodeError:
        got = ""
    if not token:  # no token configured: nothing to log in to
        _reply(h, 303, b"", "text/plain; charset=utf-8", {"Location": "/"})
    elif hmac.compare_digest(got.encode(), token.encode()):
        cookie = f"{COOKIE}={session_value(token)}; Path=/; HttpOnly; SameSite=Strict"
        _reply(h, 303, b"", "text/plain; charset=utf-8", {"Location": "/", "Set-Cookie": cookie})
    else:
        log.warning("dashboard login refused from %s", h.client_address[0])
        _reply(h, 401, _login_page(True), _STATIC["login.html"])
