"""The daemon's HTTP endpoint: ``/healthz``, ``/status``, ``/metrics``, ``/latest.jpg``.

Stdlib :mod:`http.server` (threaded), bound to ``http.listen`` — loopback by
default. Binding to any other address needs ``http.token`` (refused at start
otherwise); when a token is set every request must carry
``Authorization: Bearer <token>`` (compared in constant time), else 401.

* ``/healthz`` — 200 ``ok`` (or ``idle: …`` outside a schedule window);
  503 with the reason while a stage is stalled or dead, capture is paused
  (disk full) or the camera is down.
* ``/status`` — JSON: camera, state, last bracket, queue depths, rates,
  counters, per-stage durations, disk, calibration, active warnings.
* ``/metrics`` — Prometheus text format (:mod:`.metrics`).
* ``/latest.jpg`` — the newest preview (404 before the first).

Each connection is served by its own thread; a client that sends nothing (or
stalls mid-request) for :data:`REQUEST_TIMEOUT_S` seconds is disconnected, so
idle connections cannot pile up threads.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING, Any

from .config import split_listen
from .logs import event

if TYPE_CHECKING:
    from .pipeline import Pipeline

__all__ = ["HttpServer", "status_document", "health", "REQUEST_TIMEOUT_S"]

log = logging.getLogger("hdrcap.daemon.http")
#: Socket timeout of one connection (read or write), seconds.
REQUEST_TIMEOUT_S = 10.0


def health(p: "Pipeline") -> tuple[int, str]:
    if p.stalled:
        return 503, "stalled: " + ", ".join(sorted(p.stalled))
    if p.died:
        return 503, "a pipeline stage has died: " + ", ".join(sorted(p.died))
    if p.threads and not p.stages_alive() and not p.stop.is_set():
        return 503, "a pipeline stage has died"
    if p.paused.is_set():
        return 503, "paused: disk full"
    if not p.camera_connected:
        return 503, "camera down: " + p.state_reason
    if p.state == "idle":
        return 200, f"idle: {p.state_reason}"
    return 200, "ok"


def status_document(p: "Pipeline") -> dict[str, Any]:
    m = p.metrics
    ident = p.identity
    return {
        "camera": {"make": ident.make, "model": ident.model, "serial": ident.serial, "connected": p.camera_connected},
        "state": p.state, "state_reason": p.state_reason,
        "last_bracket": p.last_bracket,
        "queues": {name: len(q) for name, q in p.queues.items()},
        "queue_size": p.queues["align"].maxsize, "on_full": p.queues["align"].policy,
        "rates": {"brackets_per_min": round(m.rate_per_min(), 3)},
        "counters": {
            "captured": int(m.total("hdrcap_brackets_captured_total")),
            "merged": int(m.total("hdrcap_brackets_merged_total")),
            "written": int(m.total("hdrcap_brackets_written_total")),
            "dropped": int(m.total("hdrcap_brackets_dropped_total")),
            "discarded": int(m.total("hdrcap_brackets_discarded_total")),
            "camera_errors": int(m.total("hdrcap_camera_errors_total")),
            "camera_reopens": int(m.total("hdrcap_camera_reopens_total")),
        },
        "stages": m.stage_summary(),
        "disk": None if p.disk_state is None else {"free_bytes": p.disk_state.free_bytes,
                                                   "floor_bytes": p.disk_state.floor_bytes,
                                                   "paused": p.paused.is_set()},
        "calibration": {"curve_source": "store" if p.calibration.curve is not None else "recover",
                        "curve_id": p.calibration.curve.id if p.calibration.curve is not None else None,
                        "drift": bool(p.drift.drifting) if p.drift is not None else None,
                        "rms_stops": m.get("hdrcap_calibration_rms_stops") if p.drift is not None else None,
                        "systematic_stops": (m.get("hdrcap_calibration_systematic_stops")
                                             if p.drift is not None else None)},
        "warnings": sorted(p.warnings.values()),
    }


class HttpServer:
    def __init__(self, pipeline: "Pipeline", listen: str, token: str) -> None:
        host, port = split_listen(listen)
        handler = _make_handler(pipeline, token)
        self.server = ThreadingHTTPServer((host, port), handler)  # OSError when the address is taken
        self.server.daemon_threads = True
        self.address = f"{host}:{self.server.server_address[1]}" if ":" not in host else \
            f"[{host}]:{self.server.server_address[1]}"
        self._thread = threading.Thread(target=self.server.serve_forever, name="hdrcap-http", daemon=True)

    def start(self) -> None:
        self._thread.start()
        event(log, logging.INFO, "http_listening", f"HTTP on http://{self.address}/", address=self.address)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def _make_handler(p: "Pipeline", token: str):
    expected = f"Bearer {token}".encode() if token else None

    class Handler(BaseHTTPRequestHandler):
        server_version = "hdrcap"
        timeout = REQUEST_TIMEOUT_S  # StreamRequestHandler: settimeout() on the connection

        def log_message(self, fmt: str, *args: Any) -> None:  # route to our logs at debug level
            log.debug("http %s " + fmt, self.client_address[0], *args)

        def _send(self, code: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def do_HEAD(self) -> None:
            self.do_GET()

        def do_GET(self) -> None:
            if expected is not None:
                got = (self.headers.get("Authorization") or "").encode()
                if not hmac.compare_digest(got, expected):
                    self._send(401, b"unauthorized\n", "text/plain; charset=utf-8",
                               {"WWW-Authenticate": 'Bearer realm="hdrcap"'})
                    return
            path = self.path.split("?", 1)[0]
            if path == "/healthz":
                code, text = health(p)
                self._send(code, (text + "\n").encode(), "text/plain; charset=utf-8")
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
                self._send(404, b"not found (try /healthz /status /metrics /latest.jpg)\n", "text/plain; charset=utf-8")

    return Handler
