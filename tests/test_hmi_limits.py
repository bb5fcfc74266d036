"""The HMI against hostile clients, over raw sockets: oversized bodies answered 413 before they are sent,
oversized headers, unknown Host names, too many requests in flight from one address, the login lockout with
truncated log fields, logout, redirects only to the HMI's own pages, and the security headers on every
response (pages, static files, camera images, refusals)."""

from __future__ import annotations

import contextlib
import re
import socket
import time

import pytest
from log_capture import captured_logs
from served_cell import served_cell

from cell.auth import LoginThrottle, clip
from cell.hmi.security import own_path
from cell.servers import Listen

PAGES = ("overview", "cameras", "pallet", "parts", "alarms", "lot")


def _raw(base: str, request: bytes, *, timeout_s: float = 5.0, body: bytes = b"") -> tuple[int, dict, bytes]:
    """Send ``request`` (the request line and headers, nothing more) and read the reply: (status, headers,
    body). The body is never sent unless given."""
    host, port = base.split("//")[1].rstrip("/").split(":")
    with socket.create_connection((host, int(port)), timeout=timeout_s) as s:
        s.sendall(request + body)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        head, _, rest = data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers = {}
        for line in lines[1:]:
            k, _, v = line.partition(":")
            headers[k.strip().lower()] = v.strip()
        n = int(headers.get("content-length", "0"))
        while len(rest) < n:
            chunk = s.recv(65536)
            if not chunk:
                break
            rest += chunk
        return int(lines[0].split()[1]), headers, rest


def _req(method: str, path: str, host: str, *extra: str) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", f"Host: {host}", *extra, "", ""]
    return "\r\n".join(lines).encode()


def _login(base: str, host: str, user: str, password: str) -> tuple[int, dict]:
    body = f"user={user}&password={password}".encode()
    req = _req(
        "POST",
        "/login",
        host,
        "Content-Type: application/x-www-form-urlencoded",
        f"Content-Length: {len(body)}",
    )
    status, headers, _ = _raw(base, req, body=body)
    return status, headers


def _assert_secure(headers: dict) -> None:
    assert headers.get("x-content-type-options") == "nosniff", headers
    assert "default-src 'self'" in headers.get("content-security-policy", ""), headers
    assert headers.get("cache-control") == "no-store", headers


@pytest.fixture(scope="module")
def hmi(tmp_path_factory):
    with served_cell(tmp_path_factory.mktemp("hmi"), Listen(hmi="127.0.0.1:0"), autostart=False) as cell:
        base = cell.urls["hmi"]
        yield cell, base, base.split("//")[1].rstrip("/")


def test_an_oversized_body_is_answered_413_before_it_is_sent(hmi):
    _, base, host = hmi
    t0 = time.monotonic()
    status, headers, _ = _raw(base, _req("POST", "/login", host, "Content-Length: 200000000"))
    assert status == 413 and time.monotonic() - t0 < 1.0
    _assert_secure(headers)
    # without a Content-Length, counted as it streams in
    chunk = b"x" * 8192
    chunked = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(4)) + b"0\r\n\r\n"
    status, _, _ = _raw(base, _req("POST", "/login", host, "Transfer-Encoding: chunked"), body=chunked)
    assert status == 413
    # a body within the limit still reaches the app
    assert _login(base, host, "operator", "wrong")[0] == 401


def _upload(base: str, host: str, total: int, out: list) -> None:
    """POST ``total`` bytes to /login as fast as the server takes them, until it answers or closes:
    (status line, seconds to the answer, bytes the server took before it closed)."""
    h, port = host.split(":")
    s = socket.create_connection((h, int(port)), timeout=10)
    head = f"POST /login HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/x-www-form-urlencoded\r\n"
    s.sendall(f"{head}Content-Length: {total}\r\n\r\n".encode())
    s.setblocking(False)
    chunk, sent, reply, t0, answered = b"a" * (1 << 20), 0, b"", time.monotonic(), None
    while sent < total and time.monotonic() - t0 < 10:
        try:
            reply += s.recv(4096)
            if b"\r\n" in reply and answered is None:
                answered = time.monotonic() - t0
        except BlockingIOError:
            pass
        except OSError:
            break
        try:
            sent += s.send(chunk)
        except BlockingIOError:
            time.sleep(0.001)
        except OSError:
            break  # the server closed the connection: the rest of the body is never read
    # the answer may have arrived between the last read and the send the closed connection refused
    s.settimeout(1.0)
    with contextlib.suppress(OSError):
        while b"\r\n" not in reply and (more := s.recv(4096)):
            reply += more
            if b"\r\n" in reply and answered is None:
                answered = time.monotonic() - t0
    s.close()
    out.append((reply.split(b"\r\n")[0].decode(), answered, sent))


def test_three_parallel_200_mb_uploads_are_answered_413_and_not_read(hmi):
    """Each is answered 413 at once and the connection closed: the server takes a few socket buffers of
    each body, never the 200 MB (where the memory of such a flood would go)."""
    import threading

    _, base, host = hmi
    out: list = []
    uploads = [threading.Thread(target=_upload, args=(base, host, 200 * 1024 * 1024, out)) for _ in range(3)]
    for t in uploads:
        t.start()
    for t in uploads:
        t.join(30)
    assert len(out) == 3
    for status, answered_s, sent in out:
        assert status.startswith("HTTP/1.1 413") and answered_s is not None and answered_s < 1.0, out
        assert sent < 32 * 1024 * 1024, f"the server took {sent / 2**20:.0f} MiB of a refused body"


def test_oversized_headers_and_unknown_hosts_are_refused(hmi):
    _, base, host = hmi
    status, _, _ = _raw(base, _req("GET", "/login", host, "X-Big: " + "a" * 20000))
    assert status == 431
    status, headers, _ = _raw(base, _req("GET", "/login", "evil.example"))
    assert status == 421
    _assert_secure(headers)
    assert _raw(base, _req("GET", "/login", "localhost:" + host.split(":")[1]))[0] == 200


def test_every_response_carries_the_security_headers(hmi):
    _, base, host = hmi
    for path in ("/login", "/static/hmi.css", "/camera/feeder.jpg", "/api/packtags", "/nope"):
        status, headers, _ = _raw(base, _req("GET", path, host))
        assert status in (200, 303, 401, 404), (path, status)
        _assert_secure(headers)


def test_logout_ends_the_session_and_redirects_stay_on_the_hmi(hmi):
    _, base, host = hmi
    status, headers = _login(base, host, "operator", "operator")
    assert status == 303
    cookie = headers["set-cookie"].split(";")[0]
    assert _raw(base, _req("GET", "/api/packtags", host, f"Cookie: {cookie}"))[0] == 200
    # a plain form post with a hostile Referer goes back to an HMI page, never to another site
    referer = f"http://{host}//evil.example/x"
    body = b"cmd=Reset"  # no token: refused, and sent back
    req = _req(
        "POST", "/command", host, f"Cookie: {cookie}", f"Referer: {referer}", f"Content-Length: {len(body)}"
    )
    status, headers, _ = _raw(base, req, body=body)
    assert status == 303 and headers["location"].startswith("/?msg="), headers
    # logout without the form token still ends the session on the server
    req = _req("POST", "/logout", host, f"Cookie: {cookie}", "Content-Length: 0")
    status, headers, _ = _raw(base, req)
    assert status == 303 and headers["location"] == "/login"
    gone = headers["set-cookie"]  # the browser's cookie is dropped too, for every path of the HMI
    assert gone.startswith('cell_session="";') and "Path=/" in gone and "Max-Age=0" in gone, gone
    assert _raw(base, _req("GET", "/api/packtags", host, f"Cookie: {cookie}"))[0] == 401


def test_the_hmi_is_served_off_the_runner_s_loop(hmi):
    """Pages are parsed and rendered in the HMI's own thread: with the runner's loop busy for a second, the
    login page is still answered at once (and so, the other way round, no page load runs on that loop)."""
    import threading

    cell, base, host = hmi
    busy = threading.Thread(target=cell.call, args=(time.sleep, 1.0))
    busy.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    status, _, _ = _raw(base, _req("GET", "/login", host))
    assert status == 200 and time.monotonic() - t0 < 0.5 and busy.is_alive()
    busy.join()


def test_too_many_requests_in_flight_from_one_address(hmi):
    cell, base, host = hmi
    status, headers = _login(base, host, "viewer", "viewer")
    cookie = headers["set-cookie"].split(";")[0]
    hp = host.split(":")
    streams = []
    try:
        for _ in range(16):  # the config's default max_requests_per_client
            s = socket.create_connection((hp[0], int(hp[1])), timeout=5)
            s.sendall(_req("GET", "/events?page=overview", host, f"Cookie: {cookie}"))
            assert s.recv(12).startswith(b"HTTP/1.1 200")
            streams.append(s)
        assert _raw(base, _req("GET", "/login", host))[0] == 429
    finally:
        for s in streams:
            s.close()
    deadline = time.monotonic() + 5
    while _raw(base, _req("GET", "/login", host))[0] != 200:  # the streams end when their clients go
        assert time.monotonic() < deadline, "the closed streams were not let go"
        time.sleep(0.1)


def test_failed_logins_lock_the_address_out_and_are_logged_truncated(hmi):
    # last of the served tests: it leaves 127.0.0.1 locked out of logins for a minute
    _, base, host = hmi
    with captured_logs() as logs:
        # five names (each failing once: none is locked), one address (locked)
        answers = [_login(base, host, f"{i}" + "y" * 5000, "guess")[0] for i in range(5)]
        assert _login(base, host, "operator", "operator")[0] == 429  # locked: not even checked
    assert 401 in answers  # (an earlier test failed once from this address: the lock may come at the 5th)
    failed = [e for e in logs if e["event"] == "hmi.login_failed"]
    locked = [e for e in logs if e["event"] == "hmi.login_locked"]
    assert len(failed) == answers.count(401) and [e["key"] for e in locked] == ["addr:127.0.0.1"]
    assert all(len(e["user"]) < 64 for e in failed)


def test_login_throttle_windows_and_clipped_fields():
    now = [0.0]
    t = LoginThrottle(max_failures=3, window_s=10, lockout_s=30, clock=lambda: now[0])
    assert t.failed("op", "1.2.3.4") == [] and t.failed("op", "5.6.7.8") == []
    now[0] = 11.0  # the first two fell out of the window
    assert t.failed("op", "1.2.3.4") == [] and t.locked("op", "9.9.9.9") == 0
    t.failed("op", "9.9.9.9")
    assert t.failed("op", "9.9.9.9") == ["user:op"]  # three within 10 s: the name is locked
    assert t.locked("op", "1.1.1.1") == 30 and t.locked("other", "1.1.1.1") == 0
    now[0] = 42.0
    assert t.locked("op", "1.1.1.1") == 0
    assert clip("a" * 100) == "a" * 32 + "...(+68)" and clip("short") == "short"


@pytest.mark.parametrize(
    "referer, path",
    [
        ("http://127.0.0.1:8080//evil.example/x", "/"),
        ("http://127.0.0.1:8080/pallet?msg=x", "/pallet"),
        ("http://127.0.0.1:8080/parts/P-1", "/parts/P-1"),
        ("http://127.0.0.1:8080/parts/../../x", "/"),
        ("http://127.0.0.1:8080/\\evil.example", "/"),
        ("https://evil.example/overview", "/overview"),  # only the path is used
        (None, "/"),
        ("garbage", "/"),
    ],
)
def test_redirects_go_to_the_hmi_s_own_pages(referer, path):
    assert own_path(referer, PAGES) == path
    assert not re.match(r"^//|^/\\", own_path(referer, PAGES))


def test_opcua_logins_are_throttled_per_name_and_overall():
    from types import SimpleNamespace

    from cell.auth import Users, hash_password
    from cell.packtags.opcua_server import _Logins

    logins = _Logins(Users([SimpleNamespace(name="op", role="operator", password_hash=hash_password("pw"))]))
    assert logins.get_user(None, "op", "pw").name == "op"
    for _ in range(5):
        assert logins.get_user(None, "op", "guess") is None
    assert logins.get_user(None, "op", "pw") is None  # locked: the right password is not even checked
    assert logins.overall.max_failures == 30
    logins.overall = LoginThrottle(max_failures=3)  # the same rule, reached with fewer password checks
    for i in range(3):  # invented names do not buy unlimited checks: the server's logins lock as a whole
        assert logins.get_user(None, f"u{i}", "guess") is None
    assert logins.overall.locked("", None) > 0
    assert logins.get_user(None, "other", "pw") is None
