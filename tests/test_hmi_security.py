"""The HMI's login rules on their own: a session lives until its timeout and not a moment longer, logout ends
it, the CSRF token is the session's own, a POST's Origin (or Referer) must name this very host and port, and a
form post is sent back only to one of the HMI's pages."""

from __future__ import annotations

import pytest

from cell.auth import User
from cell.hmi.security import Sessions, csrf_ok, own_path, same_origin

PAGES = ("overview", "cameras", "pallet", "parts", "alarms", "lot")
HOST = "127.0.0.1:8080"


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_session_lives_until_its_timeout_and_is_forgotten_after_it():
    clock = Clock()
    sessions = Sessions(10.0, clock=clock)
    op, viewer = User("ann", "operator"), User("bob", "viewer")
    a, b = sessions.create(op), sessions.create(viewer)
    assert a != b and len(a) >= 32
    assert sessions.get(a).user == op and sessions.get(b).user == viewer
    assert sessions.get(a).csrf != sessions.get(b).csrf and len(sessions.get(a).csrf) >= 32
    clock.t += 10.0
    assert sessions.get(a) is not None, "valid up to its timeout"
    clock.t += 0.001
    assert sessions.get(a) is None and sessions.get(b) is None
    clock.t -= 5.0  # a clock read earlier again does not bring an expired session back
    assert sessions.get(a) is None
    assert sessions.get(None) is None and sessions.get("") is None and sessions.get("forged") is None


def test_logout_drops_only_that_session():
    sessions = Sessions(60.0)
    a, b = sessions.create(User("ann", "operator")), sessions.create(User("bob", "operator"))
    sessions.drop(a)
    assert sessions.get(a) is None and sessions.get(b) is not None
    sessions.drop(None)  # a logout without a cookie is harmless
    sessions.drop("unknown")
    assert sessions.get(b) is not None


def test_the_csrf_token_must_be_the_session_s_own():
    sessions = Sessions(60.0)
    a, b = sessions.create(User("ann", "operator")), sessions.create(User("bob", "operator"))
    sa, sb = sessions.get(a), sessions.get(b)
    assert csrf_ok(sa, sa.csrf)
    assert not csrf_ok(sa, sb.csrf), "another session's token"
    assert not csrf_ok(sa, None) and not csrf_ok(sa, "") and not csrf_ok(sa, sa.csrf + "x")
    assert not csrf_ok(None, sa.csrf) and not csrf_ok(None, None)


@pytest.mark.parametrize(
    "headers, ok",
    [
        ({"origin": f"http://{HOST}"}, True),
        ({"origin": f"http://{HOST}", "referer": "http://evil.example/x"}, True),  # the Origin decides
        ({"origin": "http://evil.example", "referer": f"http://{HOST}/"}, False),
        ({"origin": "", "referer": "http://evil.example/x"}, False),  # an empty Origin: the Referer decides
        ({"referer": f"http://{HOST}/pallet"}, True),
        ({"origin": "http://127.0.0.1:9090"}, False),  # another port is another origin
        ({"origin": "http://127.0.0.1"}, False),
        ({"origin": f"http://{HOST}@evil.example"}, False),
        ({"origin": f"http://{HOST}.evil.example"}, False),
        ({"origin": "null"}, False),  # a sandboxed frame or a redirect from another site
        ({}, True),  # no browser: the CSRF token still has to match
    ],
)
def test_a_post_must_come_from_this_host_and_port(headers, ok):
    assert same_origin(headers, HOST) is ok


def test_an_origin_never_matches_a_request_without_a_host():
    assert not same_origin({"origin": f"http://{HOST}"}, None)
    # an opaque origin has no host, so it would equal an empty Host header: it is refused by name
    assert not same_origin({"origin": "null"}, "")
    assert not same_origin({"origin": "null"}, None)


@pytest.mark.parametrize(
    "referer, path",
    [
        ("http://127.0.0.1:8080/", "/"),
        ("http://127.0.0.1:8080/lot", "/lot"),
        ("http://127.0.0.1:8080/alarms?x=1", "/alarms"),
        ("http://127.0.0.1:8080/lot/", "/"),  # not a page
        ("http://127.0.0.1:8080/login", "/"),
        ("http://127.0.0.1:8080/pallet/x", "/"),
        ("http://127.0.0.1:8080/parts/L-7", "/parts/L-7"),
        ("http://127.0.0.1:8080/parts/", "/"),
        ("http://127.0.0.1:8080/parts/.", "/"),
        ("http://127.0.0.1:8080/parts/..", "/"),
        ("http://127.0.0.1:8080/parts/a/b", "/"),
        ("http://127.0.0.1:8080/overview/parts/x", "/"),
        ("http://127.0.0.1:8080/parts/a\\b", "/"),
        ("http://127.0.0.1:8080//evil.example", "/"),
        ("", "/"),
    ],
)
def test_a_form_post_goes_back_only_to_an_hmi_page(referer, path):
    assert own_path(referer, PAGES) == path
