"""Connection handling of the daemon's HTTP endpoint: a bounded pool, a bounded request head, one deadline.

What a stranger on the network can cost the daemon before (and without) the
token, whatever they send:

* **Threads and descriptors.** :class:`BoundedHTTPServer` serves connections on
  :data:`WORKERS` threads; accepted connections wait in a queue of
  :data:`PENDING`, and while it is full no more are accepted (they wait in the
  kernel's listen backlog of :data:`BACKLOG`, enough for a few hundred clients
  connecting at once; ``http_busy`` is logged at most once a minute). So the
  daemon holds at most ``WORKERS + PENDING`` client sockets, far below
  ``LimitNOFILE``, however many connect.
* **Memory.** :class:`LimitedRequestHandler` reads the request head itself,
  from the socket, before :mod:`http.server` sees it: at most
  :data:`MAX_HEAD_LINES` lines of at most :data:`MAX_LINE` bytes, and while a
  token is required and its ``Authorization`` header has not yet arrived, at
  most :data:`PREAUTH_BYTES` in all. A wrong token is answered 401 as soon as
  its header line is complete, before anything after it is read. So the
  worst case is ``WORKERS × MAX_HEAD_BYTES`` (authenticated) or
  ``WORKERS × PREAUTH_BYTES`` (not): well under a few MB in all
  (:mod:`http.server` alone allows 100 header lines of 64 KiB per connection).
* **Time.** The whole head must arrive within the handler's ``timeout``
  seconds (a deadline, not a per-read timeout: a client trickling one byte
  at a time is cut off too).

A client's exception (a reset connection, a broken pipe) is logged once as a
structured ``http_client_error`` event instead of :mod:`socketserver`'s
traceback on stderr, so ``--log-json`` stays one JSON object per line.

Limits follow RFC 9110 §15.5.20 / RFC 6585 §5 (431 Request Header Fields Too Large).
"""

from __future__ import annotations

import hmac
import io
import logging
import queue
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

from .logs import event

__all__ = ["BoundedHTTPServer", "LimitedRequestHandler", "WORKERS", "PENDING", "BACKLOG", "MAX_LINE",
           "MAX_HEAD_LINES", "MAX_HEAD_BYTES", "PREAUTH_BYTES"]

log = logging.getLogger("hdrcap.daemon.http")
#: Threads serving connections.
WORKERS = 8
#: Accepted connections waiting for a worker; more are closed at once.
PENDING = 64
#: The listen backlog (``listen(2)``): connections the kernel holds before they are accepted.
BACKLOG = 256
#: Longest request line or header line, bytes.
MAX_LINE = 8192
#: Most lines in a request head (request line included).
MAX_HEAD_LINES = 64
#: Most bytes of a request head.
MAX_HEAD_BYTES = 32768
#: Most bytes of a request head read before a required token's header has arrived.
PREAUTH_BYTES = 4096
_BUSY_LOG_INTERVAL_S = 60.0


class _Refused(Exception):
    """The request head breaks a limit: answered with ``code`` and closed."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


class BoundedHTTPServer(HTTPServer):
    """:class:`http.server.HTTPServer` served by a fixed pool of worker threads (see the module docstring)."""

    request_queue_size = BACKLOG
    daemon_threads = True

    def __init__(self, address: tuple[str, int], handler: type[BaseHTTPRequestHandler],
                 workers: int = WORKERS, pending: int = PENDING) -> None:
        super().__init__(address, handler)
        self._pending: queue.Queue = queue.Queue(maxsize=pending)
        self._last_busy_log = -1e18
        self._closing = False
        self.busy = 0
        self._workers = [threading.Thread(target=self._work, name=f"hdrcap-http-{i}", daemon=True)
                         for i in range(workers)]
        for t in self._workers:
            t.start()

    def process_request(self, request: socket.socket, client_address: Any) -> None:
        try:
            self._pending.put_nowait((request, client_address))
            return
        except queue.Full:
            pass
        self.busy += 1
        now = time.monotonic()
        if now - self._last_busy_log >= _BUSY_LOG_INTERVAL_S:
            self._last_busy_log = now
            event(log, logging.WARNING, "http_busy", f"HTTP: {self._pending.maxsize} connections waiting for "
                  f"{len(self._workers)} workers; accepting no more until one is served ({self.busy} times so far)",
                  busy=self.busy)
        while not self._closing:  # back-pressure: the kernel's backlog holds the next ones
            try:
                self._pending.put((request, client_address), timeout=0.5)
                return
            except queue.Full:
                continue
        self.shutdown_request(request)

    def _work(self) -> None:
        while True:
            item = self._pending.get()
            if item is None:
                return
            request, client_address = item
            try:
                self.finish_request(request, client_address)
            except Exception:
                self.handle_error(request, client_address)
            finally:
                self.shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        import sys

        exc = sys.exc_info()[1]
        text = f"{type(exc).__name__}: {exc}" if exc is not None else "unknown error"
        event(log, logging.INFO, "http_client_error", f"HTTP client {client_address[0]}: {text}",
              client=str(client_address[0]), error=text)

    def shutdown(self) -> None:
        self._closing = True  # an accept waiting for room gives up, so serve_forever can return
        super().shutdown()

    def server_close(self) -> None:
        self._closing = True
        super().server_close()
        for _ in self._workers:
            try:
                self._pending.put_nowait(None)
            except queue.Full:
                break
        while True:  # connections still waiting are closed
            try:
                item = self._pending.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                self.shutdown_request(item[0])


class LimitedRequestHandler(BaseHTTPRequestHandler):
    """Reads the request head within the limits (see the module docstring) before :mod:`http.server` parses it.

    ``expected_authorization`` (the whole ``Authorization`` value, bytes) is set by the subclass when a token
    is required; the subclass still checks it on every request (this class only refuses early).
    """

    expected_authorization: bytes | None = None
    timeout = 10.0

    def handle_one_request(self) -> None:
        self.close_connection = True  # one request per connection (HTTP/1.0): nothing left over to read
        try:
            head = self._read_head()
        except _Refused as exc:
            self.connection.settimeout(float(self.timeout))
            self._refuse(exc.code, str(exc))
            return
        except (TimeoutError, socket.timeout):
            return
        self.connection.settimeout(float(self.timeout))  # the answer gets the whole timeout again
        if head is None:
            return
        line, _, rest = head.partition(b"\n")
        self.raw_requestline = line + b"\n"
        real, self.rfile = self.rfile, io.BytesIO(rest)
        try:
            ok = self.parse_request()
        finally:
            self.rfile = real
        if not ok:
            return
        method = getattr(self, "do_" + self.command, None)
        if method is None:
            self.send_error(501, f"Unsupported method ({self.command!r})")
            return
        method()
        self.wfile.flush()

    def _read_head(self) -> bytes | None:
        """The request head up to its blank line (None when the client closed first), read within the limits."""
        sock: socket.socket = self.connection
        deadline = time.monotonic() + float(self.timeout)
        buf = bytearray()
        authed = self.expected_authorization is None
        checked = 0  # bytes of buf whose complete lines were checked
        lines = 0
        while True:
            end = buf.find(b"\n", checked)
            while end >= 0:  # check each complete line as it arrives
                line = bytes(buf[checked:end]).rstrip(b"\r")
                lines += 1
                if not line and lines > 1:
                    return bytes(buf[:end + 1])
                if len(line) > MAX_LINE:
                    raise _Refused(431 if lines > 1 else 414, "line too long")
                if lines > MAX_HEAD_LINES:
                    raise _Refused(431, "too many header lines")
                if not authed and lines > 1 and line[:14].lower() == b"authorization:":
                    got = line[14:].strip()
                    if not hmac.compare_digest(got, self.expected_authorization or b""):
                        raise _Refused(401, "unauthorized")
                    authed = True
                checked = end + 1
                end = buf.find(b"\n", checked)
            if len(buf) - checked > MAX_LINE:
                raise _Refused(431 if lines else 414, "line too long")
            if len(buf) > (MAX_HEAD_BYTES if authed else PREAUTH_BYTES):
                raise _Refused(431 if authed else 401, "request head too large" if authed else "unauthorized")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError("request head not complete before the deadline")
            sock.settimeout(remaining)
            chunk = sock.recv(4096)
            if not chunk:
                return None
            buf += chunk

    def _refuse(self, code: int, message: str) -> None:
        self.request_version = "HTTP/1.0"
        self.command = "GET"
        self.requestline = ""
        body = (message + "\n").encode()
        try:
            self.send_response(code)
            self.send_header("Content-Type", "text/plain; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Connection", "close")
            if code == 401:
                self.send_header("WWW-Authenticate", 'Bearer realm="hdrcap"')
            self.end_headers()
            self.wfile.write(body)
            self.wfile.flush()
        except OSError:
            pass
