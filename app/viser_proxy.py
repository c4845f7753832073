"""``/viser/``: the viser 3-D view through the app's own origin (and so behind its token).

viser always listens on loopback (:class:`app.scene_views.Presenter`); the page's iframe loads
``/viser/`` from the app instead of viser's port. viser's client builds its WebSocket URL
from the page it was loaded from (``getDefaultServerFromUrl`` in viser's ``client/src/App.tsx``:
the URL with ``http`` → ``ws``, the query and a trailing ``/`` cut off), so a client served at
``/viser/`` connects to ``ws://<app>/viser`` — this router relays that socket to viser's port,
and the browser's token cookie travels with both, checked by :class:`app.auth.TokenAuth`.

* HTTP ``GET /viser/{path}`` → ``GET http://127.0.0.1:<viser port>/{path}`` with ``httpx``
  (viser serves its prebuilt client, one self-contained ``index.html``).
* WebSocket ``/viser`` → ``websockets`` client to ``ws://127.0.0.1:<viser port>``, offering the
  browser's subprotocols (viser checks ``viser-v<version>``) and accepting the browser with the
  one viser chose; then messages are relayed both ways until either side closes.
* A tab's own view (:mod:`app.scene_views`): its page ``/viser/views/<view id>/`` is the same
  client, so its socket is ``/viser/views/<view id>``, relayed to ``ws://…/views/<view id>``;
  viser's socket handler runs with that path in :data:`app.scene_views.VIEWER_PATH`
  (:func:`install_gate` wraps it), where the registry binds the client to its view. A socket
  of an unknown view is closed with :data:`UNKNOWN_VIEW`.

**viser's own port refuses everyone else.** Any local user (any process of any account on the
machine) can connect to a loopback port, so listening on 127.0.0.1 alone would let them past
the token. :func:`install_gate` wraps the handshake of every viser server this process
starts (viser serves files and its socket from one ``websockets`` server; the wrapper sits in
front of viser's own ``process_request``): a request without the header
``X-Vizloc-Proxy: <PROXY_SECRET>`` — a per-process random secret, compared in constant time,
sent only by this proxy over loopback and never to a browser — gets 403. A browser cannot
set that header on a WebSocket, and a page of another origin never learns it.

The page's CSP (:func:`app.security.viser_csp`) names viser's inline scripts by hash.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import http
import re
import secrets
import threading
from typing import Annotated, Any

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket
from fastapi import Path as PathParam
from fastapi.responses import RedirectResponse
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection
from websockets.typing import Subprotocol

from app.deps import StateDep, ws_state
from app.scene_views import VIEW_ID, VIEWER_PATH
from app.security import viser_csp

router = APIRouter(prefix="/viser", tags=["viser"])

UPSTREAM_HOST = "127.0.0.1"
MAX_MESSAGE_BYTES = 50 * 1024 * 1024  # viser's own limit (client renders can be large)
_PASSED_HEADERS = ("content-type", "cache-control", "last-modified", "etag")
_RESERVED_CLOSE_CODES = (1005, 1006, 1015)  # may be reported, never sent

UNKNOWN_VIEW = 4404  # close code: the socket names no view (evicted, deleted, never made)
_VIEW_PAGE = re.compile(r"^views/(view-[0-9a-f]{12})/(.*)$")

SECRET_HEADER = "X-Vizloc-Proxy"
PROXY_SECRET = secrets.token_urlsafe(32)  # per process: this proxy is its only holder
_GATE_LOCK = threading.Lock()


def _is_viser(process_request: Any) -> bool:
    return "viser_http_server" in getattr(process_request, "__qualname__", "")


def install_gate() -> None:
    """Make every viser server started from now on refuse requests without the secret.

    viser builds its server with ``websockets.asyncio.server.serve(…,
    process_request=viser_http_server)`` (``viser/infra/_infra.py``); ``serve`` is looked up
    on its module at start, so the wrapper installed here sees it. Servers whose
    ``process_request`` is not viser's are started unchanged. Idempotent.
    """
    import websockets.asyncio.server as ws_server

    with _GATE_LOCK:
        if getattr(ws_server.serve, "vizloc_gate", False):
            return
        original = ws_server.serve

        def serve(*args: Any, **kwargs: Any) -> Any:
            inner = kwargs.get("process_request")
            if _is_viser(inner):
                kwargs["process_request"] = _gated(inner)
                if args:
                    args = (_tells_path(args[0]), *args[1:])
            return original(*args, **kwargs)

        serve.vizloc_gate = True  # type: ignore[attr-defined]
        ws_server.serve = serve  # type: ignore[misc,assignment]


def _gated(inner: Any) -> Any:
    secret = PROXY_SECRET.encode()

    def gate(connection: Any, request: Any) -> Any:
        given = request.headers.get(SECRET_HEADER)
        if given is None or not hmac.compare_digest(given.encode("latin-1"), secret):
            return connection.respond(
                http.HTTPStatus.FORBIDDEN,
                "viser is reached through the dashboard's /viser/ proxy only\n",
            )
        return inner(connection, request)

    gate.__qualname__ = f"vizloc_gate({inner.__qualname__})"
    return gate


def _tells_path(handler: Any) -> Any:
    """viser's socket handler, run with :data:`app.scene_views.VIEWER_PATH` set to the path
    the socket was opened at (viser's connect callbacks run in the handler's context)."""

    async def bound(connection: Any) -> None:
        token = VIEWER_PATH.set(connection.request.path if connection.request else None)
        try:
            await handler(connection)
        finally:
            VIEWER_PATH.reset(token)

    return bound


def _viser_port(state: StateDep) -> int:
    if state.presenter is None:
        raise HTTPException(409, "the 3-D view is disabled (VIZLOC_VISER=false)")
    return state.presenter.port


@router.get("", include_in_schema=False)
def viser_root() -> RedirectResponse:
    """``/viser`` → ``/viser/`` (the client's relative URLs and socket URL need the slash)."""
    return RedirectResponse("/viser/", status_code=307)


@router.get(
    "/{path:path}",
    response_class=Response,
    responses={200: {"content": {"text/html": {}}}, 404: {}, 409: {"description": "no 3-D view"}},
)
async def viser_file(
    request: Request,
    state: StateDep,
    path: Annotated[str, PathParam(description="a file of viser's client")],
) -> Response:
    """A file of viser's web client (``/viser/`` is its page), fetched from viser on loopback."""
    if any(part in ("..", ".") for part in path.replace("\\", "/").split("/")):
        raise HTTPException(404, f"{path!r}: not a file of the viser client")
    view = _VIEW_PAGE.match(path)
    if view is not None:  # a view's page: viser's own client, its socket at /viser/views/<id>
        path = view.group(2)
    url = httpx.URL(scheme="http", host=UPSTREAM_HOST, port=_viser_port(state), path="/" + path)
    # plain HTTP to loopback: no certificates to load (~80 ms a client), no HTTP_PROXY detour
    async with httpx.AsyncClient(timeout=30, verify=False, trust_env=False) as client:
        try:
            upstream = await client.get(
                url,
                params=request.query_params,
                headers={"accept-encoding": "identity", SECRET_HEADER: PROXY_SECRET},
            )
        except httpx.HTTPError as exc:
            raise HTTPException(502, f"the viser server does not answer ({exc})") from None
    passed = {k: v for k, v in upstream.headers.items() if k.lower() in _PASSED_HEADERS}
    if upstream.status_code == 404:
        raise HTTPException(404, f"{path!r}: not a file of the viser client")
    if upstream.status_code != 200:
        raise HTTPException(502, f"the viser server answered {upstream.status_code}")
    page = upstream.content if passed.get("content-type", "").startswith("text/html") else None
    passed["content-security-policy"] = viser_csp(page)
    return Response(upstream.content, status_code=200, headers=passed)


@router.websocket("")
@router.websocket("/")
async def viser_socket(websocket: WebSocket) -> None:
    """Relay a viser client's WebSocket to viser's loopback port, both ways (a client bound to
    no view: it sees the server-wide scene only)."""
    await _relay_to(websocket, "/")


@router.websocket("/views/{view_id}")
async def viser_view_socket(websocket: WebSocket, view_id: str) -> None:
    """Relay the socket of the viser client of view ``view_id`` to viser at ``/views/<id>``,
    where the view registry binds the client to the view (:mod:`app.scene_views`)."""
    state = ws_state(websocket)
    if (
        VIEW_ID.match(view_id) is None
        or state.presenter is None
        or state.presenter.views.get(view_id) is None
    ):
        await websocket.accept()  # so the client reads why: the view is gone
        await websocket.close(code=UNKNOWN_VIEW, reason=f"no 3-D view {view_id[:40]}")
        return
    await _relay_to(websocket, f"/views/{view_id}")


async def _relay_to(websocket: WebSocket, upstream_path: str) -> None:
    state = ws_state(websocket)
    if state.presenter is None:
        await websocket.close(code=1011, reason="the 3-D view is disabled")
        return
    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    try:
        upstream = await websockets.connect(
            f"ws://{UPSTREAM_HOST}:{state.presenter.port}{upstream_path}",
            subprotocols=offered or None,
            additional_headers={SECRET_HEADER: PROXY_SECRET},
            max_size=MAX_MESSAGE_BYTES,
            compression=None,
            open_timeout=10,
        )
    except (OSError, websockets.InvalidHandshake, TimeoutError) as exc:
        await websocket.close(code=1011, reason=f"viser is unreachable: {exc}"[:120])
        return
    async with upstream:
        await websocket.accept(subprotocol=upstream.subprotocol)
        await _relay(websocket, upstream)


async def _relay(browser: WebSocket, upstream: ClientConnection) -> None:
    """Copy messages both ways; when one side ends, close the other."""

    async def down() -> None:  # viser → browser
        async for message in upstream:
            if isinstance(message, bytes):
                await browser.send_bytes(message)
            else:
                await browser.send_text(message)

    async def up() -> None:  # browser → viser
        while True:
            message = await browser.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                await upstream.send(message["bytes"])
            elif message.get("text") is not None:
                await upstream.send(message["text"])

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(
                asyncio.CancelledError,
                WebSocketDisconnect,
                websockets.ConnectionClosed,
                RuntimeError,
            ):
                await task
    code = upstream.close_code
    with contextlib.suppress(RuntimeError, WebSocketDisconnect):
        await browser.close(code=1000 if code is None or code in _RESERVED_CLOSE_CODES else code)
