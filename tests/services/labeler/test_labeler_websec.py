"""Who may use the labelling page (services/labeler/websec.py): cross-site requests refused, a login beyond
loopback, Content-Length checked, bad input a 400 and never a 500. Plain HTTP, no browser."""

from __future__ import annotations

import http.client
import json
import re
import socket

import pytest
from fixtures.labeler import fake_labeler

from services.labeler.store import LabelerError
from services.labeler.web import MAX_BODY, LabelerWeb
from services.labeler.websec import WebGuard, is_loopback


@pytest.fixture
def served(tmp_path):
    lab, _ = fake_labeler(tmp_path, sets=2, per_set=3)
    web = LabelerWeb(lab, "127.0.0.1", 0).start()
    yield lab, web
    web.stop()
    lab.close()


def request(web: LabelerWeb, method: str, path: str, body: bytes | None = None, **headers: str):
    host, port = web.httpd.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    conn.putrequest(method, path, skip_host="Host" in headers)
    for k, v in headers.items():
        conn.putheader(k.replace("_", "-"), v)
    if body is not None and "Content-Length" not in headers:
        conn.putheader("Content-Length", str(len(body)))
    conn.endheaders(body)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    return r.status, data, r


def label_body(lab) -> bytes:
    pid = lab.store.query(limit=1)[0].proposal_id
    return json.dumps({"ids": [pid], "label": "cans"}).encode()


def test_a_cross_site_post_is_refused_and_changes_nothing(served):
    lab, web = served
    body = label_body(lab)
    # no session token (a form on another site): refused
    code, data, _ = request(web, "POST", "/api/label", body, Content_Type="application/json")
    assert code == 403 and b"session token" in data
    # with the victim's cookie but from another origin: refused
    h = web.session_headers()
    code, data, _ = request(web, "POST", "/api/label", body, Origin="http://evil.example", **_h(h))
    assert code == 403 and b"Origin" in data
    assert lab.store.query(limit=1)[0].label is None
    # the page's own request (its cookie, its token, same origin) goes through
    host = "{}:{}".format(*web.httpd.server_address[:2])
    code, data, _ = request(web, "POST", "/api/label", body, Origin=f"http://{host}", **_h(h))
    assert code == 200 and lab.store.query(limit=1)[0].label == "cans"


def test_the_page_sets_a_session_whose_token_it_embeds(served):
    lab, web = served
    code, page, r = request(web, "GET", "/")
    assert code == 200
    cookie = r.getheader("Set-Cookie")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    token = re.search(rb'name="session-token" content="([0-9a-f]{64})"', page).group(1).decode()
    session = cookie.split(";")[0]
    code, _, _ = request(web, "POST", "/api/label", label_body(lab), Cookie=session, X_Weaksight_Token=token)
    assert code == 200
    code, _, _ = request(
        web, "POST", "/api/label", label_body(lab), Cookie=session, X_Weaksight_Token="0" * 64
    )
    assert code == 403


def test_dns_rebinding_host_is_refused_on_loopback(served):
    _, web = served
    code, data, _ = request(web, "GET", "/api/meta", Host="evil.example:8765")
    assert code == 403 and b"Host" in data
    assert request(web, "GET", "/api/meta", Host="localhost:1")[0] == 200


@pytest.mark.parametrize(
    "length,status",
    [("-1", 400), ("abc", 400), (str(MAX_BODY + 1), 413), (str(1_500_000_000), 413)],
)
def test_content_length_is_checked(served, length, status):
    lab, web = served
    h = _h(web.session_headers())
    code, data, _ = request(web, "POST", "/api/label", b"{}", Content_Length=length, **h)
    assert code == status and b"Content-Length" in data or b"limit" in data


@pytest.mark.parametrize(
    "path,body",
    [
        ("/api/propagate", {"tau": "abc"}),
        ("/api/enqueue", {"eta": [1]}),
        ("/api/label", {"ids": "x", "label": 3}),
        ("/api/undo", {"event_id": {"a": 1}}),
        ("/api/label", [1, 2]),
    ],
)
def test_bad_input_is_a_400_never_a_500(served, path, body):
    _, web = served
    code, data, _ = request(web, "POST", path, json.dumps(body).encode(), **_h(web.session_headers()))
    assert code == 400, data
    for get in (
        "/api/items?limit=1e99",
        "/api/items?offset=99999999999999999999999",
        "/api/thumb/%ff/rgb.png",
    ):
        code, data, _ = request(web, "GET", get)
        assert code in (400, 404), (get, code, data)


def test_beyond_loopback_a_login_is_required(tmp_path):
    lab, _ = fake_labeler(tmp_path, sets=1, per_set=2)
    web = LabelerWeb(lab, "0.0.0.0", 0).start()  # every interface: a token is made
    try:
        assert web.guard.generated and web.guard.token
        assert request(web, "GET", "/api/meta")[0] == 401
        code, _, r = request(web, "GET", f"/?token={web.guard.token}")
        assert code == 303 and r.getheader("Location") == "/"
        cookie = r.getheader("Set-Cookie").split(";")[0]
        assert request(web, "GET", "/api/meta", Cookie=cookie)[0] == 200
        assert request(web, "GET", "/api/meta", Authorization=f"Bearer {web.guard.token}")[0] == 200
        assert request(web, "GET", "/api/meta", Authorization="Bearer wrong")[0] == 401
        assert request(web, "GET", "/?token=wrong")[0] == 401
    finally:
        web.stop()
        lab.close()
    assert not WebGuard("127.0.0.1").token and WebGuard("10.0.0.5", "s3cret").token == "s3cret"
    assert is_loopback("::1") and is_loopback("127.0.0.2") and not is_loopback("10.0.0.5")


def test_a_bad_port_is_one_clear_error(tmp_path):
    lab, _ = fake_labeler(tmp_path, sets=1, per_set=1)
    with pytest.raises(LabelerError, match="99999 is not a TCP port"):
        LabelerWeb(lab, "127.0.0.1", 99999)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    with pytest.raises(LabelerError, match="cannot listen on"):
        LabelerWeb(lab, "127.0.0.1", s.getsockname()[1])
    s.close()
    lab.close()


def _h(headers: dict[str, str]) -> dict[str, str]:
    """Headers as keyword arguments of `request` (dashes as underscores)."""
    return {k.replace("-", "_"): v for k, v in headers.items()}
