"""Who may use the labelling page (services/labeler/web.py): Host and Origin checks, per-session tokens
against cross-site requests, a login token beyond loopback, Content-Length bounds.

Why each check:

* ``Host``: a page on another site can point its own DNS name at 127.0.0.1 (DNS rebinding) and then read
  and post as if it were same-origin; the Host header it sends still names that other site. On loopback
  only loopback names are answered; beyond loopback the login token (below) does that job.
* ``Origin`` + session token: a cross-site form or fetch is sent with the victim's cookies, but it cannot
  read our page, so it cannot know the token we put in it. The token is the HMAC of the session cookie under
  a key made at start, so the server keeps no session table; ``Origin`` (sent by every browser on a POST) is
  checked besides, for a clear refusal.
* login token: beyond loopback anyone who can reach the port could label; the token is asked once and kept
  in an HttpOnly, SameSite=Strict cookie (or sent as ``Authorization: Bearer``).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import secrets
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from typing import Any
from urllib.parse import urlparse

SESSION_COOKIE = "ws_session"
AUTH_COOKIE = "ws_auth"
TOKEN_HEADER = "X-Weaksight-Token"
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "[::1]"}


class Denied(Exception):
    """A request refused before it reaches a route; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, text: str):
        super().__init__(text)
        self.status = status


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _hostname(netloc: str) -> str:
    """'example.org:8765' -> 'example.org'; '[::1]:80' -> '::1'."""
    parsed = urlparse(f"//{netloc}")
    try:
        return (parsed.hostname or "").lower()
    except ValueError:
        return ""


class WebGuard:
    """The checks, for one server bound to ``host``; ``token`` is the login token (None on loopback: none)."""

    def __init__(self, host: str, token: str | None = None):
        self.loopback = is_loopback(host)
        self.generated = not self.loopback and not token
        self.token = token or (secrets.token_urlsafe(18) if self.generated else None)
        self._key = secrets.token_bytes(32)

    # --- sessions -----------------------------------------------------------------------------------
    def _session_token(self, session: str) -> str:
        return hmac.new(self._key, session.encode(), hashlib.sha256).hexdigest()

    def new_session(self) -> tuple[str, str]:
        """(Set-Cookie value, the token the page sends back with every POST)."""
        session = secrets.token_urlsafe(18)
        return _cookie(SESSION_COOKIE, session), self._session_token(session)

    def script_headers(self) -> dict[str, str]:
        """What a local script sends with a POST: a session cookie, its token and the login if any."""
        session = secrets.token_urlsafe(18)
        headers = {"Cookie": f"{SESSION_COOKIE}={session}", TOKEN_HEADER: self._session_token(session)}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        return headers

    # --- the checks -----------------------------------------------------------------------------------
    def check(self, method: str, path: str, query: dict[str, str], headers: Any) -> str | None:
        """Raise `Denied` unless the request may go on; returns a Set-Cookie value when it logs in."""
        host = headers.get("Host") or ""
        name = _hostname(host)
        if self.loopback and not is_loopback(name):
            raise Denied(HTTPStatus.FORBIDDEN, f"Host: {host!r} is not this server's loopback address")
        cookies = _cookies(headers.get("Cookie"))
        bearer = (headers.get("Authorization") or "").removeprefix("Bearer ").strip()
        if self.token is not None:
            given = query.get("token") if method == "GET" and path == "/" else None
            if given is not None and hmac.compare_digest(given, self.token):
                return _cookie(AUTH_COOKIE, self.token)
            if not any(
                hmac.compare_digest(t, self.token) for t in (cookies.get(AUTH_COOKIE, ""), bearer) if t
            ):
                raise Denied(
                    HTTPStatus.UNAUTHORIZED,
                    "login: open the page once as /?token=TOKEN (the token is labeler.web_token, or the one "
                    "the labeler logged at start) or send Authorization: Bearer TOKEN",
                )
        if method != "GET":
            origin = headers.get("Origin")
            if origin is not None and (origin == "null" or urlparse(origin).netloc.lower() != host.lower()):
                raise Denied(HTTPStatus.FORBIDDEN, f"Origin: {origin!r} is not this page ({host!r})")
            session, sent = cookies.get(SESSION_COOKIE, ""), headers.get(TOKEN_HEADER) or ""
            if not session or not hmac.compare_digest(sent, self._session_token(session)):
                raise Denied(
                    HTTPStatus.FORBIDDEN, f"{TOKEN_HEADER}: missing or wrong session token (reload the page)"
                )
        return None

    @staticmethod
    def content_length(value: str | None, limit: int) -> int:
        """The body length a request declares: 0 when absent; 400 when not a number or negative, 413 over."""
        if value is None or value.strip() == "":
            return 0
        try:
            n = int(value.strip())
        except ValueError:
            raise Denied(HTTPStatus.BAD_REQUEST, f"Content-Length: {value[:40]!r} is not a number") from None
        if n < 0:
            raise Denied(HTTPStatus.BAD_REQUEST, f"Content-Length: {n} is negative")
        if n > limit:
            raise Denied(
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"request body: {n} bytes is over the {limit}-byte limit"
            )
        return n


def _cookie(name: str, value: str) -> str:
    return f"{name}={value}; Path=/; HttpOnly; SameSite=Strict"


def _cookies(header: str | None) -> dict[str, str]:
    jar: SimpleCookie = SimpleCookie()
    try:
        jar.load(header or "")
    except CookieError:
        return {}
    return {k: m.value for k, m in jar.items()}
