"""``/viser/``: the viser 3-D view through the app's own origin (and so behind its token).

viser always listens on loopback (:class:`app.scene.Presenter`); the page's iframe loads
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
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Annotated

import httpx
import websockets
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket
from fastapi import Path as PathParam
from fastapi.responses import RedirectResponse
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection
from websockets.typing import Subprotocol

from app.deps import StateDep, ws_state

router = APIRouter(prefix="/viser", tags=["viser"])

UPSTREAM_HOST = "127.0.0.1"
MAX_MESSAGE_BYTES = 50 * 1024 * 1024  # viser's own limit (client renders can be large)
_PASSED_HEADERS = ("content-type", "cache-control", "last-modified", "etag")
_RESERVED_CLOSE_CODES = (1005, 1006, 1015)  # may be reported, never sent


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
    url = httpx.URL(scheme="http", host=UPSTREAM_HOST, port=_viser_port(state), path="/" + path)
    # plain HTTP to loopback: no certificates to load (~80 ms a client), no HTTP_PROXY detour
    async with httpx.AsyncClient(timeout=30, verify=False, trust_env=False) as client:
        try:
            upstream = await client.get(
                url, params=request.query_params, headers={"accept-encoding": "identity"}
            )
        except httpx.HTTPError as exc:
            raise HTTPException(502, f"the viser server does not answer ({exc})") from None
    passed = {k: v for k, v in upstream.headers.items() if k.lower() in _PASSED_HEADERS}
    return Response(upstream.content, status_code=upstream.status_code, headers=passed)


@router.websocket("")
@router.websocket("/")
async def viser_socket(websocket: WebSocket) -> None:
    """Relay the viser client's WebSocket to viser's loopback port, both ways."""
    state = ws_state(websocket)
    if state.presenter is None:
        await websocket.close(code=1011, reason="the 3-D view is disabled")
        return
    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    try:
        upstream = await websockets.connect(
            f"ws://{UPSTREAM_HOST}:{state.presenter.port}",
            subprotocols=offered or None,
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
