"""Host, origin and header checks of :mod:`app.security` against real uvicorn servers.

A loopback server without a token (where these checks are the only defence) and one with a
token; requests are sent as a browser would send them (``Origin``, ``Sec-Fetch-*``) and as a
DNS-rebinding page would (``Host: evil.example``). The browser itself is in
``test_app_security_browser.py``.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets
from pydantic import ValidationError

from app.security import HostPolicy, request_site
from app.settings import Settings
from app.testing import LiveServer, free_port
from app.viser_proxy import PROXY_SECRET, SECRET_HEADER

TOKEN = "security-http-token-0123456789"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("security-data")
    settings = Settings(data_dir=data, viser_port=free_port(), allowed_hosts="dash.lan,.vpn.test")
    with LiveServer(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def token_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("security-token-data")
    with LiveServer(Settings(data_dir=data, viser=False, token=TOKEN)) as srv:
        yield srv


def _ws(server: LiveServer, path: str) -> str:
    return server.url.replace("http://", "ws://") + path


# -- Host ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("bound", "allowed", "host", "ok"),
    [
        ("127.0.0.1", (), "127.0.0.1:8000", True),
        ("127.0.0.1", (), "127.0.0.2", True),
        ("127.0.0.1", (), "[::1]:8000", True),
        ("127.0.0.1", (), "localhost:8000", True),
        ("127.0.0.1", (), "LOCALHOST.", True),
        ("127.0.0.1", (), "evil.example", False),
        ("127.0.0.1", (), "evil.example:8000", False),
        ("127.0.0.1", (), "localhost.evil.example", False),
        ("127.0.0.1", (), "10.0.0.5", False),
        ("127.0.0.1", (), "", False),
        ("127.0.0.1", (), "localhost:80x", False),
        ("127.0.0.1", ("dash.lan",), "dash.lan:8000", True),
        ("127.0.0.1", ("dash.lan",), "xdash.lan", False),
        ("127.0.0.1", (".vpn.test",), "a.b.vpn.test", True),
        ("127.0.0.1", (".vpn.test",), "vpn.test", False),
        ("127.0.0.1", (".vpn.test",), "evilvpn.test", False),
        ("192.168.1.7", (), "192.168.1.7:8000", True),
        ("192.168.1.7", (), "127.0.0.1", False),
        ("192.168.1.7", (), "localhost", False),
        ("192.168.1.7", (), "192.168.1.8", False),
        ("0.0.0.0", (), "192.168.1.8:8000", True),
        ("0.0.0.0", (), "localhost", True),
        ("0.0.0.0", (), "evil.example", False),
        ("dash.lan", (), "dash.lan", True),
        ("dash.lan", (), "evil.example", False),
    ],
)
def test_the_host_policy(bound: str, allowed: tuple[str, ...], host: str, ok: bool) -> None:
    assert HostPolicy(bound, allowed).allows(host) is ok


def test_bound_to_every_interface_the_printed_machine_name_passes() -> None:
    """``vizloc serve --host 0.0.0.0`` prints ``http://<host name>:<port>/``."""
    policy = HostPolicy("0.0.0.0")
    assert policy.allows(f"{socket.gethostname()}:8000")
    assert not policy.allows(f"{socket.gethostname()}.evil.example")


def test_vizloc_serve_takes_the_names_from_the_environment(tmp_path: Path) -> None:
    port = free_port()
    env = {**os.environ, "VIZLOC_VISER": "false", "VIZLOC_ALLOWED_HOSTS": "dash.lan"}
    cmd = [sys.executable, "-m", "vizloc.cli", "serve", "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--data-dir", str(tmp_path / "data")],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}/api/sources"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, "vizloc serve exited"
            try:
                first = httpx.get(url, headers={"Host": f"dash.lan:{port}"}, timeout=5)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "vizloc serve did not start"
                time.sleep(0.2)
        assert first.status_code == 200
        assert httpx.get(url, headers={"Host": "evil.example"}).status_code == 400
    finally:
        proc.terminate()
        proc.wait(30)


def test_allowed_hosts_come_from_the_environment_and_are_checked(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("VIZLOC_ALLOWED_HOSTS", " Dash.LAN, .vpn.test ,")
    assert Settings().allowed_hosts == ("dash.lan", ".vpn.test")
    for bad in ("dash.lan:8000", "*", "*.lan", "a b", "http://dash.lan", "."):
        with pytest.raises(ValidationError, match="is not a host name"):
            Settings(allowed_hosts=bad)


@pytest.mark.parametrize("path", ["/", "/run.html", "/api/sources", "/viser/", "/docs"])
def test_a_foreign_host_is_refused_on_every_path(server: LiveServer, path: str) -> None:
    r = httpx.get(server.url + path, headers={"Host": "evil.example"})
    assert r.status_code == 400, path
    assert "evil.example" in r.json()["detail"] and "VIZLOC_ALLOWED_HOSTS" in r.json()["detail"]
    assert r.headers["x-frame-options"] == "SAMEORIGIN"
    r = httpx.post(server.url + "/api/runs/run-x/cancel", headers={"Host": "evil.example:80"})
    assert r.status_code == 400


def test_configured_names_and_loopback_literals_pass(server: LiveServer) -> None:
    port = server.settings.port
    for host in (f"dash.lan:{port}", "a.vpn.test", f"localhost:{port}", f"127.0.0.1:{port}"):
        r = httpx.get(server.url + "/api/sources", headers={"Host": host})
        assert r.status_code == 200, host


def _handshake(
    server: LiveServer, path: str, hosts: list[str], upgrade: bool = True
) -> tuple[int, str]:
    """A raw request (a WebSocket handshake) with exactly these ``Host`` lines: (status, body)."""
    lines = [f"GET {path} HTTP/1.1", *(f"Host: {h}" for h in hosts)]
    lines += (
        [
            "Upgrade: websocket",
            "Connection: Upgrade",
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
            "Sec-WebSocket-Version: 13",
        ]
        if upgrade
        else ["Connection: close"]
    )
    with socket.create_connection(("127.0.0.1", server.settings.port), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data or not data.rstrip().endswith(b"}"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body.decode()


def test_a_foreign_host_cannot_open_either_socket(server: LiveServer) -> None:
    own = f"127.0.0.1:{server.settings.port}"
    for path in ("/viser", "/api/runs/run-x/live"):
        status, body = _handshake(server, path, ["evil.example"])
        assert status == 400 and "evil.example" in body, path
        status, body = _handshake(server, path, [own, "evil.example"])
        assert status == 400 and "more than one Host" in body, path


def test_two_host_headers_are_refused(server: LiveServer) -> None:
    own = f"127.0.0.1:{server.settings.port}"
    status, body = _handshake(server, "/api/sources", [own, "evil.example"], upgrade=False)
    assert status == 400 and "more than one Host" in body
    assert _handshake(server, "/api/sources", [own], upgrade=False)[0] == 200


# -- Origin and Fetch metadata ---------------------------------------------------------------
@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "http://evil.example"},
        {"Origin": "null"},
        {"Origin": "http://127.0.0.1:1"},  # another port of this host: same site, not same origin
        {"Sec-Fetch-Site": "cross-site"},
        {"Sec-Fetch-Site": "same-site"},
        {"Sec-Fetch-Site": "none"},  # a POST the user did not send from the dashboard
        {"Origin": "{own}", "Sec-Fetch-Site": "cross-site"},
    ],
)
@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("POST", "/api/runs/run-x/cancel"),
        ("POST", "/api/sources?filename=x.mp4"),
        ("PUT", "/api/views/view-000000000000/run"),
        ("DELETE", "/api/sources/src-x"),
        ("POST", "/api/maps"),
    ],
)
def test_state_changing_requests_from_another_origin_are_refused(
    server: LiveServer, method: str, path: str, headers: dict[str, str]
) -> None:
    sent = {k: v.replace("{own}", server.url) for k, v in headers.items()}
    r = httpx.request(
        method, server.url + path, headers={**sent, "Content-Type": "text/plain"}, content=b"x"
    )
    assert r.status_code == 403, (method, path, sent, r.text)
    assert "refused" in r.json()["detail"]


def test_the_dashboards_own_pages_and_scripts_get_through(server: LiveServer) -> None:
    own = {"Origin": server.url, "Sec-Fetch-Site": "same-origin"}
    for headers in (own, {"Origin": server.url}, {"Sec-Fetch-Site": "same-origin"}, {}):
        r = httpx.post(server.url + "/api/runs/run-x/cancel", headers=headers)
        assert r.status_code == 404, (headers, r.text)  # the route ran: the run is unknown


@pytest.mark.parametrize(
    ("headers", "status"),
    [
        ({"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "cors"}, 403),
        ({"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors"}, 403),
        ({"Sec-Fetch-Site": "same-site", "Sec-Fetch-Mode": "navigate"}, 403),  # to /api/
        ({"Origin": "http://evil.example"}, 403),
        ({"Sec-Fetch-Site": "none", "Sec-Fetch-Mode": "navigate"}, 200),
        ({"Sec-Fetch-Site": "same-origin", "Sec-Fetch-Mode": "cors"}, 200),
    ],
)
def test_reads_of_the_api_from_another_origin_are_refused(
    server: LiveServer, headers: dict[str, str], status: int
) -> None:
    assert httpx.get(server.url + "/api/sources", headers=headers).status_code == status


def test_a_link_from_another_site_still_opens_a_page(server: LiveServer) -> None:
    nav = {
        "Sec-Fetch-Site": "cross-site",
        "Sec-Fetch-Mode": "navigate",
        "Sec-Fetch-Dest": "document",
    }
    assert httpx.get(server.url + "/", headers=nav).status_code == 200
    framed = {**nav, "Sec-Fetch-Dest": "iframe"}
    assert httpx.get(server.url + "/", headers=framed).status_code == 403


def test_sockets_from_another_origin_are_refused(server: LiveServer) -> None:
    async def attempt(path: str, origin: str) -> int:
        try:
            async with websockets.connect(_ws(server, path), origin=origin, open_timeout=10):  # type: ignore[arg-type]
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    for path in ("/viser", "/api/runs/run-x/live"):
        assert asyncio.run(attempt(path, "http://evil.example")) == 403, path
        assert asyncio.run(attempt(path, "http://127.0.0.1:1")) == 403, path
    assert asyncio.run(attempt("/viser", server.url)) == 101  # the dashboard's own page


def test_request_site_reads_origin_and_fetch_metadata() -> None:
    def scope(*pairs: tuple[str, str]) -> dict[str, object]:
        headers = [(b"host", b"127.0.0.1:8000")]
        headers += [(k.encode(), v.encode()) for k, v in pairs]
        return {"type": "http", "scheme": "http", "headers": headers}

    assert request_site(scope()) == "unknown"
    assert request_site(scope(("origin", "http://127.0.0.1:8000"))) == "same-origin"
    assert request_site(scope(("origin", "https://127.0.0.1:8000"))) == "same-origin"  # TLS proxy
    assert request_site(scope(("origin", "http://127.0.0.1:8001"))) == "cross"
    assert request_site(scope(("origin", "http://127.0.0.1:8000/x"))) == "cross"
    assert request_site(scope(("origin", "ftp://127.0.0.1:8000"))) == "cross"
    assert request_site(scope(("sec-fetch-site", "none"))) == "none"
    assert request_site(scope(("sec-fetch-site", "same-site"))) == "cross"
    assert request_site(scope(("sec-fetch-site", "bogus"))) == "cross"


# -- the token cookie ------------------------------------------------------------------------
def test_the_token_cookie_counts_only_from_the_dashboards_own_origin(
    token_server: LiveServer,
) -> None:
    """A top-level navigation from a page on another port of this host carries the
    ``SameSite=Strict`` cookie (same site); it must not count."""
    cookie = {"Cookie": f"vizloc_token_{token_server.settings.port}={TOKEN}"}
    nav = {"Sec-Fetch-Mode": "navigate", "Sec-Fetch-Dest": "document"}
    r = httpx.get(token_server.url + "/", headers={**cookie, **nav, "Sec-Fetch-Site": "same-site"})
    assert r.status_code == 401 and "another origin" in r.json()["detail"]
    for site in ("same-origin", "none"):
        r = httpx.get(token_server.url + "/", headers={**cookie, **nav, "Sec-Fetch-Site": site})
        assert r.status_code == 200, site
    assert httpx.get(token_server.url + "/api/sources", headers=cookie).status_code == 200


# -- headers ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("path", "status"),
    [("/", 200), ("/api/sources", 200), ("/api/runs/run-x", 404), ("/run.html", 200)],
)
def test_every_response_has_the_security_headers(
    server: LiveServer, path: str, status: int
) -> None:
    r = httpx.get(server.url + path)
    assert r.status_code == status
    assert r.headers["x-frame-options"] == "SAMEORIGIN"
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "no-referrer"
    assert r.headers["cross-origin-resource-policy"] == "same-origin"
    csp = r.headers["content-security-policy"]
    assert "script-src 'self';" in csp and "frame-ancestors 'self'" in csp
    assert "unsafe-inline" not in csp.split("style-src")[0]  # no inline scripts on our pages


def test_refusals_have_them_too(token_server: LiveServer) -> None:
    for r in (
        httpx.get(token_server.url + "/api/sources"),  # 401
        httpx.get(token_server.url + "/", headers={"Host": "evil.example"}),  # 400
    ):
        assert r.status_code in (400, 401)
        assert r.headers["x-frame-options"] == "SAMEORIGIN"
        assert "frame-ancestors 'self'" in r.headers["content-security-policy"]


def test_the_viser_page_names_its_scripts_by_hash(server: LiveServer) -> None:
    r = httpx.get(server.url + "/viser/", headers={"Accept-Encoding": "identity"})
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert "'unsafe-inline'" not in csp.split("style-src")[0]
    assert "'unsafe-eval'" not in csp and "'wasm-unsafe-eval'" in csp
    loader = re.search(rb"<script data-p=[^>]*>(.*?)</script>", r.content, re.S)
    assert loader is not None
    digest = base64.b64encode(hashlib.sha256(loader.group(1)).digest()).decode()
    hashes = re.findall(r"'sha256-[^']+'", csp)
    assert f"'sha256-{digest}'" in hashes and len(hashes) == 2  # the loader and the app


def test_viser_404_is_json(server: LiveServer) -> None:
    r = httpx.get(server.url + "/viser/0")
    assert r.status_code == 404
    assert r.headers["content-type"] == "application/json"
    assert "not a file of the viser client" in r.json()["detail"]


def test_viser_port_refuses_what_does_not_come_through_the_proxy(server: LiveServer) -> None:
    port = httpx.get(server.url + "/api/config").json()["viser_port"]
    assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 403
    wrong = {SECRET_HEADER: PROXY_SECRET[:-1] + ("x" if PROXY_SECRET[-1] != "x" else "y")}
    assert httpx.get(f"http://127.0.0.1:{port}/", headers=wrong).status_code == 403
    ok = httpx.get(f"http://127.0.0.1:{port}/", headers={SECRET_HEADER: PROXY_SECRET})
    assert ok.status_code == 200

    async def socket(headers: dict[str, str]) -> int:
        try:
            async with websockets.connect(
                f"ws://127.0.0.1:{port}",
                subprotocols=[websockets.Subprotocol(f"viser-v{_viser_version()}")],
                additional_headers=headers,
                open_timeout=10,
            ):
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    assert asyncio.run(socket({})) == 403
    assert asyncio.run(socket({SECRET_HEADER: PROXY_SECRET})) == 101


def _viser_version() -> str:
    import viser

    return str(viser.__version__)
