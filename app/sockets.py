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
_LIVE = re.compile(r"^/api/runs/[^/]+/live$")


def socket_group(path: str) -> str | None:
    if path in ("/viser", "/viser/"):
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
        async with self.lock:
            if not self.closed:
                self.closed = True
                with contextlib.suppress(Exception):  # the client may be gone already
                    await self.send({"type": "websocket.close", "code": EVICTED, "reason": reason})
        self.task.cancel()


class SocketLimit:
    """ASGI middleware: at most ``limits[group]`` open sockets per group (module docstring)."""

    def __init__(self, app: ASGIApp, limits: dict[str, int]) -> None:
        self.app = app
        self.limits = dict(limits)
        self.open: dict[str, OrderedDict[int, _Open]] = {g: OrderedDict() for g in limits}
        self.evicted: dict[str, int] = dict.fromkeys(limits, 0)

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

        async def handler() -> None:
            await self.app(scope, receive, guarded_send)

        task = asyncio.create_task(handler())
        entry = _Open(task, send)
        sockets = self.open[group]
        sockets[id(entry)] = entry
        while len(sockets) > self.limits[group]:
            _, oldest = sockets.popitem(last=False)
            self.evicted[group] += 1
            reason = f"more than {self.limits[group]} {group} sockets: the oldest was closed"
            await oldest.evict(reason)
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
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
