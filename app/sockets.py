"""A bound on the WebSockets the dashboard keeps open, with the oldest evicted.

Every open socket costs the server something for as long as it lives: a ``/viser`` relay is
a second socket to viser and a viser client with its own copy of the scene; a
``/api/runs/{id}/live`` socket polls the run and holds its store open. A page left open in
many tabs, or a script that opens sockets and never reads them, would pile them up.
:class:`SocketLimit` (ASGI middleware) counts them per group (``viser``, ``live``); a
handshake beyond the group's bound evicts the group's oldest socket: its client gets a close
frame with code 1013 ("try again later") and the reason, and its handler is cancelled (a
live socket of a paused run never sends, so waiting for its next send would not end it).
The new socket then proceeds as usual.

The middleware also reads the socket's incoming messages itself (a bounded queue hands them
to the handler): when the client goes (``websocket.disconnect``, also at server shutdown) and
the handler has not ended :data:`GONE_GRACE_S` later, it is cancelled. A live socket of a
paused run only polls and never sends or receives, so it would not learn that its client
left: each closed tab left a coroutine polling for ever (and uvicorn waiting for it at
shutdown).
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections import OrderedDict
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

EVICTED = 1013  # "try again later"
CLOSE_WAIT_S = 5.0  # how long an evicted socket's close frame may wait for its send
GONE_GRACE_S = 1.0  # a handler whose client left gets this long to end by itself
QUEUE_MESSAGES = 64  # incoming messages read ahead for a handler
_LIVE = re.compile(r"^/api/runs/[^/]+/live$")


def socket_group(path: str) -> str | None:
    if path in ("/viser", "/viser/") or path.startswith("/viser/views/"):
        return "viser"
    if _LIVE.match(path):
        return "live"
    return None


class _Open:
    """One open socket: its handler task and the server's ``send``."""

    def __init__(self, task: asyncio.Task[None], send: Send) -> None:
        self.task = task
        self.send = send
        self.closed = False
        self.lock = asyncio.Lock()  # a close frame never lands inside another send

    async def evict(self, reason: str) -> None:
        """Cancel the handler, then send the close frame (at most :data:`CLOSE_WAIT_S`).

        The handler goes first: a send of its blocked on a client that does not read (a full
        TCP buffer) holds the lock and would hold off the close frame for ever.
        """
        self.task.cancel()
        with contextlib.suppress(Exception):  # the client may be gone, or not read at all
            async with asyncio.timeout(CLOSE_WAIT_S):
                async with self.lock:
                    if not self.closed:
                        self.closed = True
                        message = {"type": "websocket.close", "code": EVICTED, "reason": reason}
                        await self.send(message)


class SocketLimit:
    """ASGI middleware: at most ``limits[group]`` open sockets per group (module docstring)."""

    def __init__(self, app: ASGIApp, limits: dict[str, int]) -> None:
        self.app = app
        self.limits = dict(limits)
        self.open: dict[str, OrderedDict[int, _Open]] = {g: OrderedDict() for g in limits}
        self.evicted: dict[str, int] = dict.fromkeys(limits, 0)
        self._evicting: set[asyncio.Task[None]] = set()  # referenced until they end

    def counts(self) -> dict[str, int]:
        return {g: len(v) for g, v in self.open.items()}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        group = socket_group(scope.get("path", "")) if scope["type"] == "websocket" else None
        if group is None or group not in self.limits:
            await self.app(scope, receive, send)
            return
        entry: _Open | None = None

        async def guarded_send(message: Message) -> None:
            assert entry is not None
            async with entry.lock:
                if entry.closed:  # evicted: the handler's late sends go nowhere
                    return
                if message["type"] == "websocket.close":
                    entry.closed = True
                await send(message)

        inbox: asyncio.Queue[Message] = asyncio.Queue(QUEUE_MESSAGES)

        async def handler() -> None:
            await self.app(scope, inbox.get, guarded_send)

        task = asyncio.create_task(handler())

        async def pump() -> None:
            """Hand the client's messages to the handler; cancel it once the client left."""
            while True:
                message = await receive()
                await inbox.put(message)
                if message["type"] == "websocket.disconnect":
                    break
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(task), GONE_GRACE_S)
            task.cancel()

        pumping = asyncio.create_task(pump())
        entry = _Open(task, send)
        sockets = self.open[group]
        sockets[id(entry)] = entry
        while len(sockets) > self.limits[group]:
            _, oldest = sockets.popitem(last=False)
            self.evicted[group] += 1
            reason = f"more than {self.limits[group]} {group} sockets: the oldest was closed"
            evicting = asyncio.create_task(oldest.evict(reason))  # the new socket goes on
            self._evicting.add(evicting)
            evicting.add_done_callback(self._evicting.discard)
        try:
            await task
        except asyncio.CancelledError:
            if not task.cancelled():
                raise
            current = asyncio.current_task()
            if current is not None and current.cancelling():  # the server cancels us: pass it on
                raise
        finally:
            sockets.pop(id(entry), None)
            pumping.cancel()
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            with contextlib.suppress(asyncio.CancelledError, Exception):  # the client is gone
                await pumping
