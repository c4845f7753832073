"""Access control against a real uvicorn server (127.0.0.1, explicit token) and the viser proxy.

Every route of the OpenAPI schema, the pages, ``/docs`` and both WebSockets answer 401 with a
reason without the token and pass with it; ``?token=`` trades for an HttpOnly cookie; the
``/viser/`` proxy serves viser's client and relays its socket (checked by decoding viser's own
wire format); paths chosen by a client never reach a file.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import msgspec
import pytest
import viser
import websockets
import zstandard
from pydantic import SecretStr, ValidationError

from app.auth import RedactToken, TokenAuth, cookie_name, is_loopback, with_token
from app.main import create_app
from app.serve import access_message
from app.settings import Settings
from app.testing import LiveServer, free_port, viser_camera_message
from app.viser_proxy import PROXY_SECRET, SECRET_HEADER

TOKEN = "test-token-0123456789abcdef"
BEARER = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("auth-data")
    settings = Settings(data_dir=data, viser_port=free_port(), token=TOKEN)
    with LiveServer(settings) as srv:
        yield srv


@pytest.fixture()
def anon(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


@pytest.fixture()
def api(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30, headers=BEARER) as c:
        yield c


def _ws_url(server: LiveServer, path: str) -> str:
    return server.url.replace("http://", "ws://") + path


def _refusal(exc: pytest.ExceptionInfo[websockets.InvalidStatus]) -> tuple[int, str]:
    response = exc.value.response
    return response.status_code, bytes(response.body or b"").decode()


def _concrete(path: str) -> str:
    """An OpenAPI path with every ``{param}`` filled with an id that does not exist."""
    return re.sub(r"\{[^}]+\}", "0", path)


# -- when a token is needed --------------------------------------------------------------------
@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"])
def test_loopback_hosts_need_no_token_unless_one_is_set(host: str) -> None:
    assert is_loopback(host)
    settings, generated = with_token(Settings(host=host))
    assert settings.token is None and not generated
    explicit, generated = with_token(Settings(host=host, token=TOKEN))
    assert explicit.token is not None and explicit.token.get_secret_value() == TOKEN
    assert not generated


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "10.0.0.5", "dashboard.lan"])
def test_off_loopback_a_token_is_generated_once_per_start(host: str) -> None:
    assert not is_loopback(host)
    a, gen_a = with_token(Settings(host=host))
    b, gen_b = with_token(Settings(host=host))
    assert gen_a and gen_b and a.token is not None and b.token is not None
    token_a = a.token.get_secret_value()
    assert len(token_a) == 43 and re.fullmatch(r"[A-Za-z0-9_-]+", token_a)
    assert token_a != b.token.get_secret_value()
    assert TOKEN not in repr(a)  # a SecretStr: never in a log line by accident
    kept, gen = with_token(Settings(host=host, token=TOKEN))
    assert not gen and kept.token == SecretStr(TOKEN)
    line = access_message(a, gen_a)
    assert f"?token={token_a}" in line
    assert TOKEN not in access_message(kept, False) and "?token=" in access_message(kept, False)


@pytest.mark.parametrize("host", ["localhost.", "LocalHost", "LOCALHOST.", "[127.0.0.1]", "[::1]"])
def test_loopback_names_in_any_case_and_bracketed_addresses_are_loopback(host: str) -> None:
    assert is_loopback(host)


@pytest.mark.parametrize(
    "host", ["Xlocalhost", "localhostX", " localhost", "localhost.lan", "127.0.0.1X", "X::1"]
)
def test_a_host_that_only_resembles_loopback_is_not(host: str) -> None:
    """Taking one for loopback would serve it without a token."""
    assert not is_loopback(host)
    assert with_token(Settings(host=host))[1]  # a token is generated for it


def test_the_schema_documents_both_token_schemes_and_a_401_on_every_operation(
    tmp_path: Path,
) -> None:
    app = create_app(Settings(data_dir=tmp_path, token=TOKEN, viser=False))
    schema = app.openapi()
    assert app.openapi() is schema  # built once
    assert schema["components"]["securitySchemes"] == {
        "bearer": {"type": "http", "scheme": "bearer"},
        "cookie": {
            "type": "apiKey",
            "in": "cookie",
            "name": "vizloc_token_<port>",
            "description": "set by opening any page once with ?token=<token> (303 + Set-Cookie)",
        },
    }
    assert schema["security"] == [{"bearer": []}, {"cookie": []}]
    ops = [op for item in schema["paths"].values() for op in item.values()]
    assert len(ops) >= 30
    denied = {"description": "no token, or a wrong one (the reason is in `detail`)"}
    assert all(op["responses"]["401"] == denied for op in ops)


def test_the_token_schemes_are_added_to_a_bare_app_once() -> None:
    """On its own (the dashboard wraps it again): no components yet, the schema built once."""
    from fastapi import FastAPI

    from app.auth import document_token

    bare = FastAPI()

    @bare.get("/ping")
    def ping() -> str:
        return "pong"

    document_token(bare)
    schema = bare.openapi()
    assert bare.openapi() is schema and bare.openapi_schema is schema
    assert set(schema["components"]["securitySchemes"]) == {"bearer", "cookie"}
    assert schema["paths"]["/ping"]["get"]["responses"]["401"]["description"].startswith("no token")


def test_an_app_off_loopback_without_a_token_is_refused() -> None:
    with pytest.raises(ValueError, match="not a loopback address: a token is required"):
        create_app(Settings(host="0.0.0.0"))


@pytest.mark.parametrize("bad", ["short", "has space in it xxxxxxxxx", "semi;colon-xxxxxxxxxxxxx"])
def test_a_weak_or_unsafe_token_is_refused_at_start(bad: str) -> None:
    with pytest.raises(ValidationError, match="at least 16 characters"):
        Settings(token=bad)


def test_loopback_without_a_token_serves_without_one(tmp_path: Path) -> None:
    with LiveServer(Settings(data_dir=tmp_path, viser=False)) as srv:
        assert httpx.get(srv.url + "/api/sources").json() == []
        assert httpx.get(srv.url + "/").status_code == 200


# -- every route ---------------------------------------------------------------------------------
def test_every_route_of_the_openapi_schema_needs_the_token(
    anon: httpx.Client, api: httpx.Client
) -> None:
    schema = api.get("/openapi.json").json()
    operations = [
        (method.upper(), path)
        for path, item in schema["paths"].items()
        for method in item
        if method in ("get", "post", "put", "delete", "patch")
    ]
    assert len(operations) >= 30, operations
    assert ("GET", "/viser/{path}") in operations
    assert schema["components"]["securitySchemes"]["bearer"] == {"type": "http", "scheme": "bearer"}
    assert all(
        "401" in op["responses"] for item in schema["paths"].values() for op in item.values()
    )
    for method, path in operations:
        url = _concrete(path)
        r = anon.request(method, url)
        assert r.status_code == 401, (method, path, r.status_code)
        assert "access token" in r.json()["detail"]
        assert r.headers["www-authenticate"].startswith("Bearer")
        wrong = anon.request(method, url, headers={"Authorization": "Bearer " + "x" * 26})
        assert wrong.status_code == 401 and wrong.json()["detail"] == "the bearer token is wrong"
        ok = api.request(method, url)  # unknown ids and empty bodies: 404 / 409 / 422, not 401
        assert ok.status_code != 401 and ok.status_code < 500, (method, path, ok.text)


@pytest.mark.parametrize(
    "path", ["/", "/index.html", "/run.html", "/js/api.js", "/style.css", "/docs", "/openapi.json"]
)
def test_pages_and_docs_need_the_token(anon: httpx.Client, api: httpx.Client, path: str) -> None:
    assert anon.get(path).status_code == 401
    assert api.get(path).status_code == 200


def test_a_query_token_becomes_an_http_only_strict_cookie(anon: httpx.Client) -> None:
    r = anon.get("/run.html", params={"run": "run-x", "token": TOKEN, "step": "4"})
    assert r.status_code == 303
    assert r.headers["location"] == "/run.html?run=run-x&step=4"  # the token leaves the URL
    cookie = r.headers["set-cookie"]
    name = cookie_name(int(anon.base_url.port or 0))
    assert cookie.startswith(f"{name}={TOKEN};")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
    # the client keeps the cookie: the page and the API answer without a header now
    assert anon.get("/run.html").status_code == 200
    assert anon.get("/api/sources").json() == []


@pytest.mark.parametrize(
    ("how", "reason"),
    [
        ({"params": {"token": "y" * 26}}, "the token given as ?token= is wrong"),
        ({"headers": {"Authorization": f"Basic {TOKEN}"}}, "expected 'Bearer <token>'"),
        ({"headers": {"Cookie": "vizloc_token_1=" + TOKEN}}, "needs its access token"),
    ],
)
def test_wrong_credentials_get_401_with_the_reason(
    server: LiveServer, how: dict[str, Any], reason: str
) -> None:
    r = httpx.get(server.url + "/run.html", **how)
    assert r.status_code == 401 and reason in r.json()["detail"]


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/api/sources"),
        ("POST", "/api/runs/run-x/cancel"),
        ("POST", "/run.html"),
        ("DELETE", "/api/sources/src-x"),
    ],
)
def test_a_query_token_counts_only_on_a_get_of_a_page(
    server: LiveServer, method: str, path: str
) -> None:
    """``?token=`` is how a person opens the printed link; an API call or a POST carrying it
    (a link planted in a page, a token left in a log) is refused even when it is right."""
    r = httpx.request(method, server.url + path, params={"token": TOKEN})
    assert r.status_code == 401, (method, path, r.text)
    assert "only on a GET of a page" in r.json()["detail"]
    assert "set-cookie" not in r.headers


@pytest.mark.parametrize(
    "authorization",
    # (a trailing space never arrives: HTTP parsers strip it from every header value)
    [f"Bearer  {TOKEN}", f"Bearer {TOKEN} x", f"Bearer \t{TOKEN}", f"Bearer {TOKEN[:-1]}"],
)
def test_a_bearer_token_with_extra_spaces_is_refused(
    server: LiveServer, authorization: str
) -> None:
    r = httpx.get(server.url + "/api/sources", headers={"Authorization": authorization})
    assert r.status_code == 401, authorization
    assert r.json()["detail"] == "the bearer token is wrong"


def test_a_token_cookie_with_a_trailing_space_is_refused(server: LiveServer) -> None:
    """The value as sent: ``name=<token> ; other=1`` is not the token."""
    name = cookie_name(server.settings.port)
    r = httpx.get(server.url + "/api/sources", headers={"Cookie": f"{name}={TOKEN} ; last=1"})
    assert r.status_code == 401 and "stale" in r.json()["detail"]
    r = httpx.get(server.url + "/api/sources", headers={"Cookie": f"{name}={TOKEN}; last=1"})
    assert r.status_code == 200


def test_the_cookie_is_found_beside_other_apps_odd_cookies(server: LiveServer) -> None:
    name = cookie_name(server.settings.port)
    odd = 'prefs={"theme": "dark"}; _xsrf=2|ab|cd; ' + f"{name}={TOKEN}; last=1"
    r = httpx.get(server.url + "/api/sources", headers={"Cookie": odd})
    assert r.status_code == 200, r.text


def test_the_redirect_keeps_the_path_as_sent(anon: httpx.Client) -> None:
    r = anon.get("/run.html?run=a%20b&token=" + TOKEN)
    assert r.status_code == 303 and r.headers["location"] == "/run.html?run=a+b"
    r = anon.get(f"/viser/?token={TOKEN}")
    assert r.status_code == 303 and r.headers["location"] == "/viser/"


def _through_auth(scope: dict[str, Any], incoming: list[dict[str, Any]] | None = None) -> list:
    """The ASGI messages :class:`TokenAuth` sends for ``scope`` (the app behind it answers 204)."""
    sent: list[dict[str, Any]] = []

    async def app(scope: Any, receive: Any, send: Any) -> None:
        await send({"type": "http.response.start", "status": 204, "headers": []})

    async def receive() -> dict[str, Any]:
        return (incoming or []).pop(0)

    async def send(message: Any) -> None:
        sent.append(message)

    asyncio.run(TokenAuth(app, TOKEN, 8123)(scope, receive, send))
    return sent


def _page_get(**scope: Any) -> dict[str, Any]:
    base = {"type": "http", "method": "GET", "path": "/run.html", "headers": [], "scheme": "http"}
    return {**base, **scope}


@pytest.mark.parametrize(
    ("scope", "location", "secure"),
    [
        # the path as the client sent it (percent-encoded), the other parameters kept
        (
            {"path": "/a b.html", "raw_path": b"/a%20b.html", "query_string": b"x=1&token=T&y=2"},
            b"/a%20b.html?x=1&y=2",
            False,
        ),
        ({"path": "/p", "query_string": b"token=T"}, b"/p", False),  # no raw_path: the path
        ({"path": "/p", "raw_path": None, "query_string": b"token=T"}, b"/p", False),
        ({"path": "/p", "query_string": b"token=T", "scheme": "https"}, b"/p", True),
    ],
)
def test_a_query_token_is_answered_with_exactly_this_redirect(
    scope: dict[str, Any], location: bytes, secure: bool
) -> None:
    scope["query_string"] = scope["query_string"].replace(b"token=T", f"token={TOKEN}".encode())
    cookie = f"vizloc_token_8123={TOKEN}; Path=/; HttpOnly; SameSite=Strict"
    assert _through_auth(_page_get(**scope)) == [
        {
            "type": "http.response.start",
            "status": 303,
            "headers": [
                (b"location", location),
                (b"set-cookie", (cookie + ("; Secure" if secure else "")).encode()),
                (b"cache-control", b"no-store"),
                (b"content-length", b"0"),
            ],
        },
        {"type": "http.response.body", "body": b""},
    ]


def test_an_empty_token_and_a_request_without_headers_are_refused() -> None:
    with pytest.raises(ValueError, match=r"^the access token must not be empty$"):
        TokenAuth(lambda *a: None, "", 1)  # type: ignore[arg-type, return-value]
    (start, body) = _through_auth({"type": "http", "method": "GET", "path": "/"})
    assert start["status"] == 401 and b"needs its access token" in body["body"]
    assert start["headers"] == [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body["body"])).encode()),
        (b"www-authenticate", b'Bearer realm="vizloc"'),
        (b"cache-control", b"no-store"),
    ]


def test_an_empty_query_token_is_a_wrong_one_even_beside_a_right_bearer() -> None:
    bearer = [(b"authorization", f"Bearer {TOKEN}".encode())]
    (start, body) = _through_auth(_page_get(query_string=b"token=", headers=bearer))
    assert start["status"] == 401
    assert json.loads(body["body"])["detail"] == "the token given as ?token= is wrong"
    api = _page_get(path="/api/sources", query_string=b"token=", headers=bearer)
    (start, body) = _through_auth(api)
    assert start["status"] == 401
    assert json.loads(body["body"])["detail"] == (
        "?token= is taken only on a GET of a page (it turns into a cookie): "
        "send 'Authorization: Bearer <token>'"
    )
    assert _through_auth(_page_get(headers=bearer))[0]["status"] == 204  # passed to the app


@pytest.mark.parametrize(
    ("header", "value"),
    [
        ("a=1; vizloc_token_1=v; b=2", "v"),
        ("vizloc_token_1=old; vizloc_token_1=new", "new"),  # the last one
        ("vizloc_token_1=a=b", "a=b"),  # a value may hold "="
        ("Xvizloc_token_1=v", None),  # another cookie whose name ends like it
        ("a=1;\tvizloc_token_1=v", None),  # pairs are split at "; " only
        ("vizloc_token_1", None),
        ("", None),
    ],
)
def test_the_token_cookie_is_read_exactly_as_sent(header: str, value: str | None) -> None:
    from app.auth import _cookie

    assert _cookie(header, "vizloc_token_1") == value


@pytest.mark.parametrize(
    ("headers", "detail"),
    [
        (
            [],
            "this dashboard needs its access token: open the URL printed at start "
            "(…/?token=…) or send 'Authorization: Bearer <token>'",
        ),
        (
            [(b"cookie", b"vizloc_token_8123=" + b"w" * 26)],
            "the token cookie is stale (the server has a new token): open ?token=",
        ),
        (
            [
                (b"cookie", f"vizloc_token_8123={TOKEN}".encode()),
                (b"sec-fetch-site", b"cross-site"),
            ],
            "the token cookie counts only for requests of the dashboard's own pages; "
            "this one comes from another origin",
        ),
    ],
)
def test_each_refusal_says_exactly_why(headers: list, detail: str) -> None:
    (start, body) = _through_auth(_page_get(headers=headers))
    assert start["status"] == 401 and json.loads(body["body"])["detail"] == detail


def test_a_head_with_the_query_token_is_redirected_too() -> None:
    query = f"token={TOKEN}".encode()
    (start, _) = _through_auth(_page_get(method="HEAD", query_string=query))
    assert start["status"] == 303


def test_a_refused_socket_gets_a_401_or_a_policy_close_without_the_extension() -> None:
    ws = {"type": "websocket", "path": "/api/runs/r/live", "headers": []}
    connect = [{"type": "websocket.connect"}]
    reason = "this dashboard needs its access token"
    with_ext = _through_auth({**ws, "extensions": {"websocket.http.response": {}}}, list(connect))
    assert [m["type"] for m in with_ext] == [
        "websocket.http.response.start",
        "websocket.http.response.body",
    ]
    assert with_ext[0]["status"] == 401
    headers = dict(with_ext[0]["headers"])
    assert headers[b"content-type"] == b"application/json"
    assert headers[b"www-authenticate"] == b'Bearer realm="vizloc"'
    assert headers[b"content-length"] == str(len(with_ext[1]["body"])).encode()
    assert reason in json.loads(with_ext[1]["body"])["detail"]
    (closed,) = _through_auth(ws, list(connect))  # no "extensions" in the scope at all
    assert closed["type"] == "websocket.close" and closed["code"] == 1008
    assert closed["reason"].startswith(reason) and len(closed["reason"]) == 120
    assert _through_auth({**ws, "extensions": {}}, list(connect))[0]["code"] == 1008
    assert _through_auth(ws, [{"type": "websocket.disconnect"}]) == []  # gone: nothing to send


def test_a_stale_cookie_is_named_as_such(server: LiveServer) -> None:
    name = cookie_name(server.settings.port)
    r = httpx.get(server.url + "/api/sources", headers={"Cookie": f"{name}={'z' * 26}"})
    assert r.status_code == 401 and "stale" in r.json()["detail"]


# -- the live socket -----------------------------------------------------------------------------
def test_the_live_socket_is_refused_without_the_token(server: LiveServer) -> None:
    url = _ws_url(server, "/api/runs/run-none/live")

    async def attempts() -> tuple[tuple[int, str], tuple[int, str], tuple[int, str]]:
        with pytest.raises(websockets.InvalidStatus) as anon:
            await websockets.connect(url, open_timeout=10)
        with pytest.raises(websockets.InvalidStatus) as wrong:
            await websockets.connect(url + "?token=" + "q" * 26, open_timeout=10)
        # with the token the handshake reaches the route, which refuses the unknown run itself
        with pytest.raises(websockets.InvalidStatus) as route:
            await websockets.connect(url, additional_headers=BEARER, open_timeout=10)
        return _refusal(anon), _refusal(wrong), _refusal(route)

    anon, wrong, route = asyncio.run(attempts())
    assert anon[0] == 401 and "access token" in anon[1]
    assert wrong[0] == 401 and "?token= is taken only on a GET of a page" in wrong[1]
    assert route[0] == 403  # uvicorn's answer to the route's close-before-accept (code 4404)


# -- the viser proxy -----------------------------------------------------------------------------
def _viser_messages(frame: bytes) -> list[dict[str, Any]]:
    """Decode one viser WebSocket frame (layout in ``viser.infra._infra._message_producer``)."""
    raw_size = int.from_bytes(frame[0:8], "little")
    packed_size = int.from_bytes(frame[8:16], "little")
    packed = frame[16 : 16 + packed_size]
    inner = zstandard.ZstdDecompressor().decompress(packed, max_output_size=raw_size)
    decoded = msgspec.msgpack.decode(inner)
    assert isinstance(decoded, dict)
    messages: list[dict[str, Any]] = decoded["messages"]
    return messages


CAMERA = viser_camera_message()


def _camera_seen_by_viser(server: viser.ViserServer, timeout_s: float = 15) -> list[float]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for client in server.get_clients().values():
            return [float(v) for v in client.camera.position]
        time.sleep(0.05)
    raise AssertionError("viser saw no client through the proxy")


def test_the_viser_client_is_served_through_the_proxy_only_with_the_token(
    server: LiveServer, anon: httpx.Client, api: httpx.Client
) -> None:
    viser_port = api.get("/api/config").json()["viser_port"]
    assert viser_port != server.settings.port
    page = api.get("/viser/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    ident = {"Accept-Encoding": "identity"}
    direct = httpx.get(f"http://127.0.0.1:{viser_port}/", headers=ident)
    assert direct.status_code == 403, "viser's own port must answer only the proxy"
    direct = httpx.get(
        f"http://127.0.0.1:{viser_port}/", headers={**ident, SECRET_HEADER: PROXY_SECRET}
    )
    assert page.content == direct.content  # viser's own client, byte for byte
    assert b"Viser client" in page.content
    assert anon.get("/viser/").status_code == 401
    assert api.get("/viser", follow_redirects=False).headers["location"] == "/viser/"
    assert api.get("/viser/no-such-file.js").status_code == 404


def test_the_viser_socket_is_relayed_both_ways_through_the_proxy(server: LiveServer) -> None:
    presenter = server.app.state.vizloc.presenter
    protocol = f"viser-v{viser.__version__}"
    url = _ws_url(server, "/viser")

    async def session() -> tuple[str | None, list[dict[str, Any]], int]:
        with pytest.raises(websockets.InvalidStatus) as refused:
            await websockets.connect(url, subprotocols=[websockets.Subprotocol(protocol)])
        assert _refusal(refused)[0] == 401
        async with websockets.connect(
            url,
            subprotocols=[websockets.Subprotocol(protocol)],
            additional_headers=BEARER,
            max_size=None,
            open_timeout=10,
        ) as ws:
            backlog = _viser_messages(await asyncio.wait_for(ws.recv(), 10))
            # browser → viser: the camera message a client sends; viser registers the client
            await ws.send(msgspec.msgpack.encode(CAMERA))
            camera = await asyncio.to_thread(_camera_seen_by_viser, presenter.server)
            # a scene change made on the server now arrives through the proxy
            presenter.server.scene.add_label("/auth-probe", "through the proxy")
            deadline = asyncio.get_running_loop().time() + 15
            while True:
                remaining = deadline - asyncio.get_running_loop().time()
                frame = await asyncio.wait_for(ws.recv(), max(0.1, remaining))
                assert isinstance(frame, bytes)
                found = [m for m in _viser_messages(frame) if m.get("name") == "/auth-probe"]
                if found:
                    return ws.subprotocol, backlog + found, camera

    subprotocol, messages, camera = asyncio.run(session())
    assert subprotocol == protocol  # viser's version check passed through the relay
    assert camera == pytest.approx(CAMERA["position"])
    labels = [m for m in messages if m["type"] == "LabelMessage"]
    assert [m["props"]["text"] for m in labels] == ["through the proxy"]
    assert any(m["type"] == "ThemeConfigurationMessage" for m in messages)  # the backlog


# -- paths chosen by the client ------------------------------------------------------------------
@pytest.mark.parametrize(
    "raw",
    [
        "/api/sources/..%2F..%2Fcatalog.sqlite",
        "/api/sources/..%2Fcatalog.sqlite/frames/0.jpg",
        "/api/maps/..%2F..%2Fcatalog.sqlite/keyframes",
        "/api/maps/..%2Fmaps/keyframes/0.jpg",
        "/api/runs/..%2F..%2Fcatalog.sqlite/trajectory.csv",
        "/api/runs/..%2Fruns/report.html",
        "/api/runs/%2E%2E/steps/0/frame.jpg",
        "/api/sources/%2E%2E/frames/0.jpg",
        "/%2E%2E/pyproject.toml",
        "/..%2F..%2Fpyproject.toml",
        "/js/..%2F..%2Fapp%2Fsettings.py",
        "/viser/..%2F..%2F_viser.py",
        "/viser/%2E%2E/index.html",
    ],
)
def test_paths_chosen_by_the_client_never_reach_a_file(server: LiveServer, raw: str) -> None:
    # a raw request line: httpx would normalise ``..`` away before sending
    status, body = _raw_get(server, raw)
    assert status in (404, 422), (raw, status, body[:200])
    assert b"VIZLOC_" not in body and b"[project]" not in body and b"SQLite" not in body


def test_the_raw_request_helper_does_reach_files(server: LiveServer) -> None:
    status, body = _raw_get(server, "/js/api.js")  # the control of the test above
    assert status == 200 and b"export async function api" in body


def test_a_keyframe_index_must_be_a_number(api: httpx.Client) -> None:
    r = api.get("/api/maps/map-x/keyframes/..%2F..%2Fcatalog.jpg")
    assert r.status_code in (404, 422)


def _raw_get(server: LiveServer, target: str) -> tuple[int, bytes]:
    async def go() -> tuple[int, bytes]:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.settings.port)
        writer.write(
            f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\n"
            "Connection: close\r\n\r\n".encode()
        )
        await writer.drain()
        data = await asyncio.wait_for(reader.read(), 30)
        writer.close()
        head, _, body = data.partition(b"\r\n\r\n")
        return int(head.split()[1]), body

    return asyncio.run(go())


# -- the console -------------------------------------------------------------------------------
def test_the_access_log_never_repeats_the_token() -> None:
    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d', None, None
    )
    record.args = ("1.2.3.4:5", "GET", f"/run.html?run=a&token={TOKEN}&step=2", "1.1", 303)
    logger = logging.getLogger("vizloc.test.access")
    logger.propagate = False
    lines: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda r: lines.append(r.getMessage())  # type: ignore[method-assign]
    logger.addHandler(handler)
    logger.addFilter(RedactToken())
    try:
        logger.handle(record)  # the line is kept, with the token hidden
    finally:
        logger.removeHandler(handler)
    assert len(lines) == 1 and TOKEN not in lines[0]
    assert "/run.html?run=a&token=…&step=2" in lines[0]


@pytest.mark.parametrize("via", ["flag", "env"])
def test_vizloc_serve_takes_the_token_and_never_logs_it(tmp_path: Path, via: str) -> None:
    """A real ``vizloc serve`` process: the token from ``--token`` or ``VIZLOC_TOKEN``."""
    port = free_port()
    args = ["serve", "--port", str(port), "--data-dir", str(tmp_path / "data")]
    env = {**os.environ, "VIZLOC_VISER": "false"}
    if via == "flag":
        args += ["--token", TOKEN]
    else:
        env["VIZLOC_TOKEN"] = TOKEN
    out = (tmp_path / "console.txt").open("w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "vizloc.cli.main", *args],
        stdout=out,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, Path(out.name).read_text()
            try:
                first = httpx.get(url + "/api/sources", timeout=5)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "vizloc serve did not start"
                time.sleep(0.2)
        assert first.status_code == 401
        assert httpx.get(url + "/api/sources", headers=BEARER).json() == []
        with httpx.Client(base_url=url) as browser_like:
            assert browser_like.get("/", params={"token": TOKEN}).status_code == 303
            assert browser_like.get("/").status_code == 200
    finally:
        proc.terminate()
        proc.wait(30)
        out.close()
    console = (tmp_path / "console.txt").read_text()
    assert console.count("vizloc: dashboard at") == 1
    assert "GET /?token=… HTTP/1.1" in console  # the access log line, redacted
    assert TOKEN not in console
