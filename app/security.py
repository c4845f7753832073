"""Cross-site and DNS-rebinding defence, and the security headers of every response.

:class:`RequestGuard` is the outermost ASGI middleware of the app (in front of
:class:`app.auth.TokenAuth`, on loopback too: a loopback dashboard without a token is exactly
what a rebinding page or a cross-site form would aim at). For every HTTP request and every
WebSocket handshake, in this order:

1. **Host.** The ``Host`` header must name this dashboard (:class:`HostPolicy`): an IP
   literal of the bound address (any loopback address when bound to loopback; any address
   when bound to ``0.0.0.0`` / ``::``), ``localhost`` when loopback is reachable, the bound
   name, this machine's host name when bound to every interface (``vizloc serve`` prints that
   URL), and the names of ``VIZLOC_ALLOWED_HOSTS``. A rebinding page is served under its own
   name, so its requests carry ``Host: evil.example`` and get 400 before any route runs.
   The port is not compared (a TLS proxy in front may publish another).
2. **Origin / Fetch metadata.** Browsers say where a request comes from: ``Origin`` on every
   request but a plain GET and on every WebSocket handshake, ``Sec-Fetch-Site`` on every
   request (Chromium, Firefox ≥ 90, Safari ≥ 16.4). :func:`request_site` turns them into
   ``same-origin`` (``Origin`` equal to ``<scheme>://<Host>``, or ``Sec-Fetch-Site:
   same-origin``), ``none`` (the user's own navigation: address bar, bookmark), ``cross``
   (any other origin, ``Origin: null``, ``Sec-Fetch-Site: same-site`` — another port of the
   same host is another origin) or ``unknown`` (neither header: a script, ``curl``; such a
   client needs the token like any other when one is set). Refused with 403:

   * any state-changing request (every method but GET, HEAD, OPTIONS) and every WebSocket
     handshake that is not ``same-origin`` or ``unknown``;
   * any other ``cross`` request, except a top-level navigation (``Sec-Fetch-Mode:
     navigate``, ``Sec-Fetch-Dest: document``) by GET to a page (not ``/api/…``): a link
     from elsewhere still opens the dashboard, nothing else gets in.

   :func:`cookie_allowed` (used by TokenAuth) refuses the token cookie on a ``cross``
   request: a page on another port of the same host is *same-site*, so a
   ``SameSite=Strict`` cookie alone would still travel with its navigations.
3. **Headers** on every HTTP response (also the 400/401/403 ones): ``Content-Security-Policy``
   (:data:`PAGE_CSP` for the pages and the API, :data:`DOCS_CSP` for ``/docs`` and ``/redoc``;
   ``/viser/`` sets its own, :func:`viser_csp`, unless it has one), ``X-Frame-Options:
   SAMEORIGIN`` (the run player embeds ``/viser/``, nothing else may frame the dashboard),
   ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer``,
   ``Cross-Origin-Opener-Policy: same-origin`` and ``Cross-Origin-Resource-Policy:
   same-origin`` (another origin cannot even embed a thumbnail).
"""

from __future__ import annotations

import base64
import hashlib
import html
import ipaddress
import json
import re
import socket
from collections.abc import Awaitable, Callable, MutableMapping
from functools import lru_cache
from typing import Any, Literal
from urllib.parse import urlsplit

from app.settings import Settings

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

Site = Literal["same-origin", "none", "cross", "unknown"]
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})

PAGE_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; frame-src 'self'; worker-src 'self'; object-src 'none'; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'self'"
)
# FastAPI's /docs and /redoc: an inline bootstrap script and Swagger UI / ReDoc from jsDelivr
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
    "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net https://fonts.googleapis.com; "
    "font-src 'self' https://fonts.gstatic.com; img-src 'self' data: https://fastapi.tiangolo.com; "
    "worker-src 'self' blob:; connect-src 'self'; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'self'"
)
SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
)


def header(scope: Scope, name: bytes) -> str | None:
    """The first ``name`` header of ``scope`` (lower-case bytes), or None."""
    for key, value in scope.get("headers", []):
        if key == name:
            return bytes(value).decode("latin-1")
    return None


def split_host(value: str) -> tuple[str, str | None]:
    """``"[::1]:8000"`` → ``("::1", "8000")``, ``"Name.lan."`` → ``("name.lan", None)``."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return value, None
        rest = value[end + 1 :]
        return value[1:end], (rest[1:] if rest.startswith(":") else None)
    if value.count(":") == 1:
        name, _, port = value.partition(":")
        return name.rstrip("."), port
    return value.rstrip("."), None


def _ip(name: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(name)
    except ValueError:
        return None


class HostPolicy:
    """Which ``Host`` headers this dashboard answers to (see the module docstring, 1.)."""

    def __init__(self, bound: str, allowed: tuple[str, ...] = ()) -> None:
        self.bound = split_host(bound)[0] if bound not in WILDCARD_HOSTS else bound
        self.wildcard = bound in WILDCARD_HOSTS
        bound_ip = _ip(self.bound)
        self.bound_ip = bound_ip
        self.loopback = (
            self.wildcard
            or self.bound == "localhost"
            or (bound_ip is not None and bound_ip.is_loopback)
        )
        names = {n for n in allowed if not n.startswith(".")}
        self.suffixes = tuple(n for n in allowed if n.startswith("."))
        if self.loopback:
            names.add("localhost")
        if bound_ip is None and not self.wildcard:
            names.add(self.bound)  # bound by name (it resolves to the address served)
        if self.wildcard:  # `vizloc serve` prints http://<this machine's name>:<port>/
            names.add(socket.gethostname().lower().rstrip("."))
        self.names = frozenset(names)

    @classmethod
    def from_settings(cls, settings: Settings) -> HostPolicy:
        return cls(settings.host, settings.allowed_hosts)

    def allows(self, host_header: str | None) -> bool:
        if not host_header:
            return False
        name, port = split_host(host_header)
        if port is not None and not port.isdigit():
            return False
        ip = _ip(name)
        if ip is not None:  # an IP literal cannot be rebound to another server
            if self.wildcard:
                return True
            return ip == self.bound_ip or (self.loopback and ip.is_loopback)
        return name in self.names or any(
            name.endswith(s) and len(name) > len(s) for s in self.suffixes
        )

    def describe(self) -> str:
        if self.wildcard:
            ips = "any IP address of this machine"
        elif self.loopback:
            ips = "a loopback address"
        else:
            ips = str(self.bound_ip or self.bound)
        names = ", ".join(sorted(self.names) + [f"*{s}" for s in self.suffixes])
        return ips + (f" or {names}" if names else "")


def _same_origin(origin: str, scope: Scope) -> bool:
    """``Origin`` names the origin this request was sent to (scheme + the Host header)."""
    host = header(scope, b"host")
    if host is None or origin == "null":
        return False
    parts = urlsplit(origin)
    if parts.scheme not in ("http", "https") or parts.path or parts.query:
        return False
    want = "https" if scope.get("scheme") in ("https", "wss") else "http"
    # behind a TLS proxy the app sees http while the browser's origin is https
    return parts.netloc.lower() == host.strip().lower() and parts.scheme in (want, "https")


def request_site(scope: Scope) -> Site:
    """Where a request comes from, from ``Origin`` and ``Sec-Fetch-Site`` (module docstring)."""
    origin = header(scope, b"origin")
    if origin is not None and not _same_origin(origin.strip(), scope):
        return "cross"
    fetch_site = header(scope, b"sec-fetch-site")
    if fetch_site is not None:
        fetch_site = fetch_site.strip().lower()
        if fetch_site == "same-origin":
            return "same-origin"
        if fetch_site == "none" and origin is None:
            return "none"
        return "cross"  # same-site (another port or subdomain), cross-site, anything else
    return "same-origin" if origin is not None else "unknown"


def cookie_allowed(scope: Scope) -> bool:
    """The token cookie counts only for requests of the dashboard's own origin: one whose
    ``Origin`` or ``Sec-Fetch-Site`` names another origin must carry the token itself.
    ``SameSite=Strict`` alone lets the cookie travel with a page on another port of this host
    (same site); a request without either header (``curl``, a browser older than Fetch
    metadata) can only be a GET then (browsers send ``Origin`` with every other method)."""
    return request_site(scope) != "cross"


def _is_page(path: str) -> bool:
    return not (path.startswith("/api/") or path == "/api")


def is_page_get(scope: Scope) -> bool:
    """A GET or HEAD of a page: anything but ``/api/…`` (``/viser/`` is viser's page)."""
    return (
        scope["type"] == "http"
        and scope["method"] in ("GET", "HEAD")
        and _is_page(scope.get("path", "/"))
    )


def cross_origin_refusal(scope: Scope) -> str | None:
    """Why this request from another origin is refused, or None (module docstring, 2.)."""
    site = request_site(scope)
    if site in ("same-origin", "unknown"):
        return None
    if scope["type"] == "websocket":
        return f"a WebSocket from another origin ({_from(scope)}) is refused"
    method = scope["method"]
    if method not in SAFE_METHODS:
        if site == "none":
            return f"{method} without an Origin of this dashboard is refused"
        return f"{method} from another origin ({_from(scope)}) is refused"
    if site == "none":
        return None
    navigation = (header(scope, b"sec-fetch-mode") or "").lower() == "navigate" and (
        header(scope, b"sec-fetch-dest") or "document"
    ).lower() == "document"
    if navigation and method in ("GET", "HEAD") and _is_page(scope.get("path", "/")):
        return None
    return (
        f"a request from another origin ({_from(scope)}) is refused: only a link to a page "
        "of the dashboard may come from elsewhere"
    )


def _from(scope: Scope) -> str:
    origin = header(scope, b"origin")
    if origin is not None:
        return f"Origin: {origin[:100]}"
    return f"Sec-Fetch-Site: {(header(scope, b'sec-fetch-site') or '?')[:40]}"


def _csp_for(path: str) -> bytes:
    if path in ("/docs", "/redoc", "/docs/oauth2-redirect"):
        return DOCS_CSP.encode()
    return PAGE_CSP.encode()


class RequestGuard:
    """ASGI middleware: Host and origin checks, then the security headers (module docstring)."""

    def __init__(self, app: ASGIApp, policy: HostPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        hosts = [bytes(v).decode("latin-1") for k, v in scope.get("headers", []) if k == b"host"]
        if len(hosts) > 1:  # which one would a proxy on the way have read?
            await refuse(scope, receive, send, 400, "more than one Host header")
            return
        host = hosts[0] if hosts else None
        if not self.policy.allows(host):
            shown = "no Host header" if host is None else f"Host {host[:100]!r}"
            reason = (
                f"{shown} is not this dashboard ({self.policy.describe()}): "
                "to reach it under another name, add the name to VIZLOC_ALLOWED_HOSTS"
            )
            await refuse(scope, receive, send, 400, reason)
            return
        refusal = cross_origin_refusal(scope)
        if refusal is not None:
            await refuse(scope, receive, send, 403, refusal)
            return
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return
        csp = _csp_for(scope.get("path", "/"))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {bytes(k).lower() for k, _ in headers}
                headers += [(k, v) for k, v in SECURITY_HEADERS if k not in present]
                if b"content-security-policy" not in present:
                    headers.append((b"content-security-policy", csp))
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _body(status: int, reason: str) -> tuple[list[tuple[bytes, bytes]], bytes]:
    body = json.dumps({"detail": reason}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        (b"cache-control", b"no-store"),
        *SECURITY_HEADERS,
        (b"content-security-policy", PAGE_CSP.encode()),
    ]
    return headers, body


async def refuse(scope: Scope, receive: Receive, send: Send, status: int, reason: str) -> None:
    """Answer ``status`` with ``{"detail": reason}``; a WebSocket handshake gets the same HTTP
    answer (ASGI ``websocket.http.response``), or a close 1008 without that extension."""
    headers, body = _body(status, reason)
    if scope["type"] == "http":
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
        return
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    if "websocket.http.response" in scope.get("extensions", {}):
        await send({"type": "websocket.http.response.start", "status": status, "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})
    else:
        await send({"type": "websocket.close", "code": 1008, "reason": reason[:120]})


# -- viser's client ------------------------------------------------------------------------------
_LOADER = re.compile(
    rb'<script data-p="([^"]*)" data-ss="(\d+)" data-cs="(\d+)">(.*?)</script>', re.S
)
_B88 = "!#$%()*+,-./0123456789:;=?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[\\]^_abcdefghijklmnopqrstuvwxyz{|}~"
_B88_VALUE = {c: i for i, c in enumerate(_B88)}


def _sha256(data: bytes) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(data).digest()).decode() + "'"


def _base88(text: str) -> bytes:
    """The inverse of viser's packer (``de`` in its loader script): 5 characters → 4 bytes."""
    n, r = divmod(len(text), 5)
    out = bytearray()
    for i in range(0, n * 5, 5):
        v = 0
        for ch in text[i : i + 5]:
            v = v * 88 + _B88_VALUE[ch]
        out += v.to_bytes(4, "big")
    if r:
        v = 0
        for ch in text[n * 5 :]:
            v = v * 88 + _B88_VALUE[ch]
        out += v.to_bytes(r - 1, "big")
    return bytes(out)


@lru_cache(maxsize=4)
def viser_script_hashes(page: bytes) -> tuple[str, ...]:
    """CSP hashes of the scripts viser's ``index.html`` runs.

    viser ships its client as one inline loader script carrying the app zstd-compressed in a
    ``data-p`` attribute; the loader decompresses it (WebAssembly) and inserts the code as an
    inline ``<script type="module">``. Both are inline scripts, so the CSP names both by hash:
    the loader's text as served, and the module's text, decompressed here the same way.
    A page of another shape (another viser version) gets the hashes of its plain inline
    scripts only: then the 3-D view stays blank rather than the CSP being loosened.
    """
    import zstandard  # a dependency of viser

    hashes = []
    for m in re.finditer(rb"<script(?:\s[^>]*)?>(.*?)</script>", page, re.S):
        if m.group(1).strip():
            hashes.append(_sha256(m.group(1)))
    loader = _LOADER.search(page)
    if loader is not None:
        packed = html.unescape(loader.group(1).decode("utf-8"))
        styles, code = int(loader.group(2)), int(loader.group(3))
        raw = zstandard.ZstdDecompressor().decompress(
            _base88(packed), max_output_size=styles + code
        )
        hashes.append(_sha256(raw[styles : styles + code]))
    return tuple(hashes)


def viser_csp(page: bytes | None) -> str:
    """The CSP of the proxied viser client: its own scripts by hash, WebAssembly (its zstd
    decoder), workers from blob URLs (its sorting workers), inline styles (the loader's
    ``<style>`` and the UI library's runtime styles), images and textures from data/blob URLs,
    and sockets and fetches to this origin only (``/viser`` and the recordings)."""
    scripts = " ".join(viser_script_hashes(page)) if page else ""
    return (
        f"default-src 'self'; script-src 'self' {scripts} 'wasm-unsafe-eval'; "
        "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
        "connect-src 'self' data: blob:; worker-src 'self' blob:; media-src 'self' data: blob:; "
        "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'self'"
    )


# -- error texts -------------------------------------------------------------------------------
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~:/-])/(?:[^\s/:'\"()]+/)+([^\s/:'\"()]+)")


def scrub_paths(text: str | None) -> str | None:
    """``text`` with every absolute path cut to its last part (``/srv/data/sources/src-1/
    drive.mp4: …`` → ``drive.mp4: …``): a job's error names the file, never where it is kept."""
    return None if text is None else _ABSOLUTE_PATH.sub(r"\1", text)


def document_guard(app: Any) -> None:
    """Add the guard's answers to ``app``'s OpenAPI schema: 400 (a Host that is not this
    dashboard) and 403 (a request from another origin) on every operation."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            cached: dict[str, Any] = app.openapi_schema
            return cached
        schema: dict[str, Any] = build()
        host = {"description": "the Host header is not this dashboard (VIZLOC_ALLOWED_HOSTS)"}
        cross = {"description": "sent by a page of another origin (Origin / Sec-Fetch-Site)"}
        for item in schema.get("paths", {}).values():
            for op in item.values():
                if isinstance(op, dict) and "responses" in op:
                    op["responses"].setdefault("400", host)
                    op["responses"].setdefault("403", cross)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
