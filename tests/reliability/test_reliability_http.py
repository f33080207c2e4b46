"""An HTTP endpoint strangers cannot exhaust (issue 16, case 3): bounded threads and sockets, bounded request
heads read before the token is checked, a deadline on the head, a backlog for bursts, client errors logged as
one structured event.

The server is the daemon's own :class:`~capture.daemon.http.HttpServer` in this process, so the test sees its
threads and allocations directly; what it answers without a pipeline (401, 404, 431) needs none.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
import tracemalloc
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import pytest

from capture.daemon import http as daemon_http
from capture.daemon.http import HttpServer
from capture.daemon.http_server import MAX_HEAD_LINES, PREAUTH_BYTES, WAITING, WORKERS
from capture.daemon.logs import setup_logging, teardown_logging
from daemon_harness import patience

TOKEN = "s3cret-token"


@pytest.fixture
def server(request):
    token = getattr(request, "param", TOKEN)
    s = HttpServer(SimpleNamespace(), "127.0.0.1:0", token)
    s.start()
    host, port = s.address.rsplit(":", 1)
    s.host_port = (host, int(port))
    try:
        yield s
    finally:
        s.close()


def _get(server, path: str, token: str | None = None) -> int:
    req = urllib.request.Request(f"http://{server.address}{path}")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=patience(30)) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        return exc.code


def _status_line(sock: socket.socket) -> bytes:
    data = b""
    while b"\r\n" not in data:
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\r\n", 1)[0]


def test_an_ordinary_client_with_the_token_is_served_and_without_it_refused(server):
    assert _get(server, "/nothing-here", TOKEN) == 404
    assert _get(server, "/nothing-here") == 401
    assert _get(server, "/nothing-here", "wrong") == 401


def test_a_wrong_token_is_refused_before_the_rest_of_the_head_is_read(server):
    with socket.create_connection(server.host_port, timeout=patience(30)) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer nope\r\n")  # head not finished
        assert _status_line(s).startswith(b"HTTP/1.0 401")


def test_huge_headers_before_the_token_cost_a_few_kilobytes(server):
    """60 connections each sending 98 header lines of 65 kB, unauthenticated: each is refused after a few kB."""
    line = b"X-Filler: " + b"a" * 65_000 + b"\r\n"

    def hostile() -> bytes:
        with socket.create_connection(server.host_port, timeout=patience(30)) as s:
            try:
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                for _ in range(98):
                    s.sendall(line)
            except OSError:  # the server hung up after answering
                pass
            return _status_line(s)

    tracemalloc.start()
    try:
        with ThreadPoolExecutor(60) as pool:
            answers = list(pool.map(lambda _: hostile(), range(60)))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert all(a.startswith(b"HTTP/1.0 401") or a == b"" for a in answers), set(answers)
    assert any(a.startswith(b"HTTP/1.0 401") for a in answers)
    assert peak < 8_000_000, peak  # the clients' own buffers included; stdlib's reader held 6.5 MB per connection
    assert PREAUTH_BYTES * WORKERS < 1_000_000


def test_too_many_header_lines_after_the_token_is_431(server):
    with socket.create_connection(server.host_port, timeout=patience(30)) as s:
        s.sendall(b"GET /x HTTP/1.1\r\nAuthorization: Bearer " + TOKEN.encode() + b"\r\n"
                  + b"X-A: b\r\n" * (MAX_HEAD_LINES + 1) + b"\r\n")
        assert _status_line(s).startswith(b"HTTP/1.0 431")


def test_idle_connections_hold_no_threads_and_never_block_a_real_request(server):
    before = threading.active_count()
    socks = [socket.create_connection(server.host_port, timeout=patience(30)) for _ in range(300)]
    try:
        deadline = time.monotonic() + patience(30)  # hang guard
        while server.server.waiting + server.server.evicted < 300 and time.monotonic() < deadline:
            time.sleep(0.05)  # the accept loop catches up with the connections
        assert server.server.waiting <= WAITING and server.server.evicted == 300 - WAITING
        assert threading.active_count() <= before  # silent connections wait without a thread
        with socket.create_connection(server.host_port, timeout=patience(30)) as s:  # while all of them stay open
            s.sendall(b"GET /x HTTP/1.0\r\nAuthorization: Bearer " + TOKEN.encode() + b"\r\n\r\n")
            assert _status_line(s).startswith(b"HTTP/1.0 404")
    finally:
        for s in socks:
            s.close()


def test_a_head_trickled_byte_by_byte_is_cut_off_at_the_deadline(monkeypatch):
    monkeypatch.setattr(daemon_http, "REQUEST_TIMEOUT_S", 0.5)
    server = HttpServer(SimpleNamespace(), "127.0.0.1:0", "")
    server.start()
    try:
        host, port = server.address.rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=patience(30)) as s:
            closed = False
            for _ in range(400):  # 400 × 0.05 s = 20 s of trickling if never cut off
                try:
                    s.sendall(b"G")
                except OSError:
                    closed = True
                    break
                s.settimeout(0.05)
                try:
                    if s.recv(1) == b"":
                        closed = True
                        break
                except socket.timeout:
                    pass
            assert closed
    finally:
        server.close()


def test_two_hundred_concurrent_clients_are_all_answered(server):
    with ThreadPoolExecutor(200) as pool:
        codes = list(pool.map(lambda _: _get(server, "/x", TOKEN), range(200)))
    assert codes == [404] * 200


@pytest.mark.parametrize("server", [""], indirect=True)
def test_a_handler_exception_is_one_json_event_and_no_traceback(server, capfd):
    setup_logging("json", "info")
    try:
        assert _get(server, "/nothing") == 404
        with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
            urllib.request.urlopen(f"http://{server.address}/status", timeout=patience(30))  # no pipeline: the handler fails
    finally:
        teardown_logging()
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    events = [json.loads(ln) for ln in lines]  # every line is JSON
    assert [e["event"] for e in events if e["event"] == "http_client_error"] == ["http_client_error"]
    assert "AttributeError" in next(e for e in events if e["event"] == "http_client_error")["error"]
    logging.getLogger("hdrcap").handlers.clear()
