"""Token access control: off loopback every request and socket of the dashboard needs the token.

Rules (issue #5, "Access"):

* Bound to a loopback address (``127.0.0.0/8``, ``::1``, ``localhost``) no token is needed,
  unless one is set explicitly (``VIZLOC_TOKEN`` / ``--token``): then it is enforced too.
* Bound to any other address a token is always enforced; :func:`with_token` generates one
  (``secrets.token_urlsafe(32)``) when none was set, and ``vizloc serve`` prints it once.

A request proves the token in one of three ways:

``Authorization: Bearer <token>``   scripts, ``curl``, WebSocket clients
``Cookie: vizloc_token_<port>=…``   the browser, after a first page load with ``?token=``;
                                    taken only from a request of the dashboard's own origin
                                    (:func:`app.security.cookie_allowed`)
``?token=<token>``                  once, and only on a GET or HEAD of a page (not ``/api/``,
                                    not ``/viser``): 303 to the same URL without the token,
                                    setting the cookie (HttpOnly, SameSite=Strict)

The token is compared exactly (constant time): no surrounding space, one space after
``Bearer``. Cross-site requests and foreign ``Host`` headers are refused before this, by
:class:`app.security.RequestGuard`.

Everything else gets 401 with the reason as ``{"detail": …}`` (a WebSocket handshake too, via
the ASGI ``websocket.http.response`` extension). :class:`TokenAuth` is a plain ASGI middleware
in front of the whole app (API, pages, ``/docs``, the viser proxy), so no route can forget it.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import re
import secrets
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import parse_qsl, urlencode

from pydantic import SecretStr

from app.security import cookie_allowed, is_page_get
from app.settings import Settings

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

QUERY_KEY = "token"


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IPs; ``0.0.0.0``, ``::`` and LAN addresses are not."""
    if host.strip("[]").lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def with_token(settings: Settings) -> tuple[Settings, bool]:
    """``settings`` with the token to enforce, and whether it was generated just now.

    The token is ``settings.token`` when set; off loopback without one a fresh
    ``secrets.token_urlsafe(32)`` (43 characters, 256 bits); on loopback without one, none.
    """
    if settings.token is not None or is_loopback(settings.host):
        return settings, False
    return settings.model_copy(update={"token": SecretStr(secrets.token_urlsafe(32))}), True


def cookie_name(port: int) -> str:
    """Cookies ignore the port: two dashboards on one host each keep their own cookie."""
    return f"vizloc_token_{port}"


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return bytes(value).decode("latin-1")
    return None


class TokenAuth:
    """ASGI middleware: requests and WebSocket handshakes without the token get 401."""

    def __init__(self, app: ASGIApp, token: str, port: int) -> None:
        if not token:
            raise ValueError("the access token must not be empty")
        self.app = app
        self._token = token.encode()
        self.cookie = cookie_name(port)

    def _matches(self, candidate: str | None) -> bool:
        return candidate is not None and hmac.compare_digest(candidate.encode(), self._token)

    def check(self, scope: Scope) -> tuple[str | None, bool]:
        """``(reason, from_query)``: reason is None when the request carries the token."""
        query = parse_qsl(
            bytes(scope.get("query_string", b"")).decode("latin-1"), keep_blank_values=True
        )
        given = [v for k, v in query if k == QUERY_KEY]
        if given:
            if not is_page_get(scope):
                return (
                    "?token= is taken only on a GET of a page (it turns into a cookie): "
                    "send 'Authorization: Bearer <token>'",
                    True,
                )
            if self._matches(given[-1]):
                return None, True
            return "the token given as ?token= is wrong", True
        auth = _header(scope, b"authorization")
        if auth is not None:
            scheme, _, value = auth.partition(" ")
            if scheme.lower() != "bearer":
                return f"Authorization: expected 'Bearer <token>', got {scheme!r}", False
            if self._matches(value):
                return None, False
            return "the bearer token is wrong", False
        cookie = _cookie(_header(scope, b"cookie") or "", self.cookie)
        if cookie is not None:
            if not cookie_allowed(scope):
                return (
                    "the token cookie counts only for requests of the dashboard's own pages; "
                    "this one comes from another origin",
                    False,
                )
            if self._matches(cookie):
                return None, False
            return "the token cookie is stale (the server has a new token): open ?token=", False
        return (
            "this dashboard needs its access token: open the URL printed at start "
            "(…/?token=…) or send 'Authorization: Bearer <token>'",
            False,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        reason, from_query = self.check(scope)
        if reason is not None:
            if scope["type"] == "http":
                await _deny_http(send, reason)
            else:
                await _deny_websocket(scope, receive, send, reason)
            return
        if from_query and scope["type"] == "http" and scope["method"] in ("GET", "HEAD"):
            await self._redirect_with_cookie(scope, send)
            return
        await self.app(scope, receive, send)

    async def _redirect_with_cookie(self, scope: Scope, send: Send) -> None:
        """303 to the same URL without ``?token=`` (history and Referer never hold it)."""
        query = parse_qsl(bytes(scope.get("query_string", b"")).decode("latin-1"))
        rest = urlencode([(k, v) for k, v in query if k != QUERY_KEY])
        path = bytes(scope.get("raw_path") or scope["path"].encode()).decode("latin-1")
        location = path + (f"?{rest}" if rest else "")
        cookie = f"{self.cookie}={self._token.decode()}; Path=/; HttpOnly; SameSite=Strict" + (
            "; Secure" if scope.get("scheme") == "https" else ""
        )
        headers = [
            (b"location", location.encode("latin-1")),
            (b"set-cookie", cookie.encode("latin-1")),
            (b"cache-control", b"no-store"),
            (b"content-length", b"0"),
        ]
        await send({"type": "http.response.start", "status": 303, "headers": headers})
        await send({"type": "http.response.body", "body": b""})


def _cookie(header: str, name: str) -> str | None:
    """The value of cookie ``name`` exactly as sent (``a=1; b=2``: pairs split at ``"; "``),
    the last one when repeated; other apps' odd cookies on this host do not hide it."""
    value = None
    for pair in header.split(";"):
        key, sep, val = pair.lstrip(" ").partition("=")
        if sep and key == name:
            value = val
    return value


def _denial(reason: str) -> tuple[list[tuple[bytes, bytes]], bytes]:
    body = json.dumps({"detail": reason}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"www-authenticate", b'Bearer realm="vizloc"'),
        (b"cache-control", b"no-store"),
    ]
    return headers, body


async def _deny_http(send: Send, reason: str) -> None:
    headers, body = _denial(reason)
    await send({"type": "http.response.start", "status": 401, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def _deny_websocket(scope: Scope, receive: Receive, send: Send, reason: str) -> None:
    """Refuse the handshake: HTTP 401 with the reason, or close 1008 without the extension."""
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    if "websocket.http.response" in scope.get("extensions", {}):
        headers, body = _denial(reason)
        await send({"type": "websocket.http.response.start", "status": 401, "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})
    else:
        await send({"type": "websocket.close", "code": 1008, "reason": reason[:120]})


_TOKEN_IN_QUERY = re.compile(r"([?&]token=)[^&\s\"]*")


class RedactToken(logging.Filter):
    """Hides ``?token=…`` in uvicorn's access log lines (the token is printed once, not per hit)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(
                _TOKEN_IN_QUERY.sub(r"\1…", a) if isinstance(a, str) else a for a in record.args
            )
        return True


def document_token(app: Any) -> None:
    """Add the token to ``app``'s OpenAPI schema: the two schemes and a 401 on every operation."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:  # built once, like FastAPI's own
            cached: dict[str, Any] = app.openapi_schema
            return cached
        schema: dict[str, Any] = build()
        schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes["bearer"] = {"type": "http", "scheme": "bearer"}
        schemes["cookie"] = {
            "type": "apiKey",
            "in": "cookie",
            "name": "vizloc_token_<port>",
            "description": "set by opening any page once with ?token=<token> (303 + Set-Cookie)",
        }
        schema["security"] = [{"bearer": []}, {"cookie": []}]
        denied = {"description": "no token, or a wrong one (the reason is in `detail`)"}
        for item in schema.get("paths", {}).values():
            for op in item.values():
                if isinstance(op, dict) and "responses" in op:
                    op["responses"].setdefault("401", denied)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
