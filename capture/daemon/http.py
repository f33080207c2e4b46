"""The daemon's HTTP endpoint: ``/healthz``, ``/status``, ``/metrics``, ``/latest.jpg``.

Stdlib :mod:`http.server` (threaded), bound to ``http.listen`` — loopback by
default. Binding to any other address needs ``http.token`` (refused at start
otherwise); when a token is set every request must carry
``Authorization: Bearer <token>`` (compared in constant time), else 401.

* ``/healthz`` — 200 ``ok`` (or ``idle: …`` outside a schedule window);
  503 with the reason while a stage is stalled or dead, the latest write
  failed (:class:`.write_health.WriteHealth`), capture is paused (disk full) or the
  camera is down. Header ``X-Hdrcap-Writes``: the number of the latest write the
  answer judged (checked against the log's ``writes_failing``/``writes_recovered``).
* ``/status`` — JSON: camera, state, last bracket, queue depths, rates,
  counters, per-stage durations, disk, calibration, active warnings.
* ``/metrics`` — Prometheus text format (:mod:`.metrics`).
* ``/latest.jpg`` — the newest preview (404 before the first).
* ``/`` and ``/ui/…`` — the web page (:mod:`.dashboard`); its login form's session
  cookie is accepted in place of the bearer header.

Connections are served by a fixed pool of threads with bounded request heads
(:mod:`.http_server`); a client whose request head is not complete within
:data:`REQUEST_TIMEOUT_S` seconds is disconnected, and a wrong token is refused
as soon as its header arrives.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
from typing import TYPE_CHECKING, Any

from . import dashboard
from .config import split_listen
from .http_server import BoundedHTTPServer, LimitedRequestHandler, send_body
from .logs import event
from .status import health, health_and_writes, status_document

if TYPE_CHECKING:
    from .pipeline import Pipeline

__all__ = ["HttpServer", "status_document", "health", "REQUEST_TIMEOUT_S"]

log = logging.getLogger("hdrcap.daemon.http")
#: Socket timeout of one connection (read or write), seconds.
REQUEST_TIMEOUT_S = 10.0
#: How often the serving thread looks for a shutdown request, seconds (``serve_forever``'s poll interval):
#: the daemon's stop waits up to this long for its HTTP thread.
SHUTDOWN_POLL_S = 0.1


class HttpServer:
    def __init__(self, pipeline: "Pipeline", listen: str, token: str) -> None:
        host, port = split_listen(listen)
        handler = _make_handler(pipeline, token)
        self.server = BoundedHTTPServer((host, port), handler)  # OSError when the address is taken
        self.address = f"{host}:{self.server.server_address[1]}" if ":" not in host else \
            f"[{host}]:{self.server.server_address[1]}"
        self._thread = threading.Thread(target=self.server.serve_forever, args=(SHUTDOWN_POLL_S,),
                                        name="hdrcap-http", daemon=True)

    def start(self) -> None:
        self._thread.start()
        event(log, logging.INFO, "http_listening", f"HTTP on http://{self.address}/", address=self.address)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def _make_handler(p: "Pipeline", token: str):
    expected = f"Bearer {token}".encode() if token else None

    class Handler(LimitedRequestHandler):
        server_version = "hdrcap"
        timeout = REQUEST_TIMEOUT_S  # the deadline of a request head, and settimeout() on the connection
        expected_authorization = expected

        def log_message(self, fmt: str, *args: Any) -> None:  # route to our logs at debug level
            log.debug("http %s " + fmt, self.client_address[0], *args)

        def _send(self, code: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
            send_body(self, code, body, ctype, extra)

        def do_HEAD(self) -> None:
            self.do_GET()

        def do_POST(self) -> None:  # only the web page's login form (dashboard)
            dashboard.handle_post(self, self.path.split("?", 1)[0], token)

        def do_GET(self) -> None:
            path, _, query = self.path.partition("?")
            authorized = expected is None or hmac.compare_digest(
                (self.headers.get("Authorization") or "").encode(), expected) or \
                dashboard.cookie_authorized(self.headers.get("Cookie"), token)  # the web page's login cookie
            if dashboard.owns(path):  # "/" and "/ui/...": the web page (it sends a login form, not a 401)
                dashboard.handle_get(self, p, path, query, authorized)
                return
            if not authorized:
                self._send(401, b"unauthorized\n", "text/plain; charset=utf-8",
                           {"WWW-Authenticate": 'Bearer realm="hdrcap"'})
                return
            if path == "/healthz":
                code, text, writes = health_and_writes(p)
                self._send(code, (text + "\n").encode(), "text/plain; charset=utf-8", {"X-Hdrcap-Writes": str(writes)})
            elif path == "/status":
                self._send(200, json.dumps(status_document(p), default=str).encode(), "application/json")
            elif path == "/metrics":
                self._send(200, p.metrics.render().encode(), "text/plain; version=0.0.4; charset=utf-8")
            elif path == "/latest.jpg":
                latest = p.latest_preview
                try:
                    data = latest.read_bytes() if latest is not None else None
                except OSError:
                    data = None
                if data is None:
                    self._send(404, b"no preview yet\n", "text/plain; charset=utf-8")
                else:
                    self._send(200, data, "image/jpeg")
            else:
                self._send(404, b"not found (try / /healthz /status /metrics /latest.jpg)\n", "text/plain; charset=utf-8")

    return Handler
