"""Connection handling of the daemon's HTTP endpoint: a bounded pool, a bounded request head, one deadline.

What a stranger on the network can cost the daemon before (and without) the
token, whatever they send:

* **Threads and descriptors.** :class:`BoundedHTTPServer` serves connections on
  :data:`WORKERS` threads. An accepted connection first waits, without a
  thread, until it sends something (one ``epoll`` for all of them); one
  silent for the handler's ``timeout`` is closed, and at :data:`WAITING`
  silent connections the oldest is closed for the new one (``http_busy``,
  logged at most once a minute). Connections that have sent their request
  queue for a worker (:data:`PENDING`; beyond it the server stops accepting
  and the kernel's listen backlog of :data:`BACKLOG` holds them). So the
  daemon holds at most ``WAITING + PENDING + WORKERS`` client sockets, far
  below ``LimitNOFILE``, and idle connections, however many, never keep a
  client with a request from being served.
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
import selectors
import socket
import sys
import threading
import time
from collections import OrderedDict
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

from .logs import event

__all__ = ["BoundedHTTPServer", "LimitedRequestHandler", "WORKERS", "PENDING", "WAITING", "BACKLOG", "MAX_LINE",
           "MAX_HEAD_LINES", "MAX_HEAD_BYTES", "PREAUTH_BYTES"]

log = logging.getLogger("hdrcap.daemon.http")
#: Threads serving connections.
WORKERS = 8
#: Connections with a request waiting for a worker.
PENDING = 64
#: Connections open without having sent anything; at this many the oldest is closed for a new one.
WAITING = 256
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


class _Prefixed:
    """A request body's stream: the bytes read with the head first, then the socket's."""

    def __init__(self, prefix: bytes, stream: io.BufferedIOBase) -> None:
        self._prefix = prefix
        self._stream = stream

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            data, self._prefix = self._prefix + self._stream.read(), b""
            return data
        data, self._prefix = self._prefix[:n], self._prefix[n:]
        return data + (self._stream.read(n - len(data)) if len(data) < n else b"")

    def readline(self, limit: int = -1) -> bytes:
        end = self._prefix.find(b"\n")
        if end >= 0 and (limit < 0 or end < limit):
            data, self._prefix = self._prefix[:end + 1], self._prefix[end + 1:]
            return data
        return self.read(limit) if limit >= 0 and len(self._prefix) >= limit else \
            self.read(len(self._prefix)) + self._stream.readline(-1 if limit < 0 else limit - len(self._prefix))

    def close(self) -> None:
        self._stream.close()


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
                 workers: int = WORKERS, pending: int = PENDING, waiting: int = WAITING) -> None:
        super().__init__(address, handler)
        self._pending: queue.Queue = queue.Queue(maxsize=pending)
        self._selector = selectors.DefaultSelector()
        self._waiting: OrderedDict[int, tuple[socket.socket, Any, float]] = OrderedDict()
        self._waiting_max = waiting
        self._lock = threading.Lock()
        self._last_busy_log = -1e18
        self._closing = False
        self.evicted = 0
        self._threads = [threading.Thread(target=self._work, name=f"hdrcap-http-{i}", daemon=True)
                         for i in range(workers)]
        self._threads.append(threading.Thread(target=self._watch, name="hdrcap-http-waiting", daemon=True))
        for t in self._threads:
            t.start()

    @property
    def waiting(self) -> int:
        """Connections accepted that have sent nothing yet."""
        with self._lock:
            return len(self._waiting)

    def process_request(self, request: socket.socket, client_address: Any) -> None:
        """Into the waiting room until the client sends something (the oldest is closed when it is full)."""
        evict = None
        with self._lock:
            if len(self._waiting) >= self._waiting_max:
                _, evict = self._waiting.popitem(last=False)
                self._selector.unregister(evict[0])
                self.evicted += 1
            self._waiting[request.fileno()] = (request, client_address, time.monotonic())
            self._selector.register(request, selectors.EVENT_READ)
        if evict is not None:
            self.shutdown_request(evict[0])
            now = time.monotonic()
            if now - self._last_busy_log >= _BUSY_LOG_INTERVAL_S:
                self._last_busy_log = now
                event(log, logging.WARNING, "http_busy", f"HTTP: {self._waiting_max} connections open without a "
                      f"request; closing the oldest ({self.evicted} so far)", evicted=self.evicted)

    def _watch(self) -> None:
        """Hand connections that have data to the workers; close those silent for the handler's timeout."""
        timeout = float(getattr(self.RequestHandlerClass, "timeout", None) or 10.0)
        while not self._closing:
            try:
                ready = self._selector.select(timeout=min(0.25, timeout))
            except (OSError, ValueError):  # closed meanwhile
                ready = []
            handed, expired = [], []
            now = time.monotonic()
            with self._lock:
                for key, _ in ready:
                    item = self._waiting.pop(key.fd, None)
                    if item is not None:
                        self._selector.unregister(item[0])
                        handed.append(item[:2])
                while self._waiting:
                    fd, item = next(iter(self._waiting.items()))
                    if now - item[2] < timeout:
                        break
                    del self._waiting[fd]
                    self._selector.unregister(item[0])
                    expired.append(item[0])
            for sock in expired:
                self.shutdown_request(sock)
            for item in handed:
                while not self._closing:  # back-pressure: only connections with a request wait here
                    try:
                        self._pending.put(item, timeout=0.5)
                        break
                    except queue.Full:
                        continue
                else:
                    self.shutdown_request(item[0])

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
        exc = sys.exc_info()[1]
        text = f"{type(exc).__name__}: {exc}" if exc is not None else "unknown error"
        event(log, logging.INFO, "http_client_error", f"HTTP client {client_address[0]}: {text}",
              client=str(client_address[0]), error=text)

    def server_close(self) -> None:
        self._closing = True
        super().server_close()
        with self._lock:
            waiting, self._waiting = list(self._waiting.values()), OrderedDict()
        for sock, _, _ in waiting:
            self.shutdown_request(sock)
        for _ in self._threads:
            try:
                self._pending.put_nowait(None)
            except queue.Full:
                break
        while True:  # connections still queued are closed
            try:
                item = self._pending.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                self.shutdown_request(item[0])


def send_body(h: BaseHTTPRequestHandler, code: int, body: bytes, ctype: str,
              headers: dict[str, str] | None = None) -> None:
    """One whole response: status, type, length, ``Cache-Control: no-store``, ``headers``, and the body
    (none for HEAD). The API's and the web page's answers alike."""
    h.send_response(code)
    h.send_header("Content-Type", ctype)
    h.send_header("Content-Length", str(len(body)))
    h.send_header("Cache-Control", "no-store")
    for k, v in (headers or {}).items():
        h.send_header(k, v)
    h.end_headers()
    if h.command != "HEAD":
        h.wfile.write(body)


class LimitedRequestHandler(BaseHTTPRequestHandler):
    """Reads the request head within the limits (see the module docstring) before :mod:`http.server` parses it.

    ``expected_authorization`` (the whole ``Authorization`` value, bytes) is set by the subclass when a token
    is required; the subclass still checks it on every request (this class only refuses early).
    """

    expected_authorization: bytes | None = None
    _body_start: bytes = b""  # what arrived after the head in the head's last read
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
            self.rfile = _Prefixed(self._body_start, real)  # a body sent with the head starts in the buffer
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
                    self._body_start = bytes(buf[end + 1:])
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
