"""Encoded images of recorded steps, kept in memory: a step never changes once stored, so the
bytes made for it once can be sent again (scrubbing back and forth, the player and a second
client asking for the same step).

Least recently used entries leave first; the cache holds at most ``max_bytes`` of images.
Keys start with the run id, so :meth:`ImageCache.drop_run` forgets a run whose store was cut
back or found damaged.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable
from typing import Any

Key = tuple[Hashable, ...]  # (run id, …)


class ImageCache:
    """A thread-safe LRU of ``key -> (bytes, headers)`` bounded by the bytes it holds."""

    def __init__(self, max_bytes: int = 64 << 20) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[Key, tuple[bytes, dict[str, str]]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: Key) -> tuple[bytes, dict[str, str]] | None:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return item

    def put(self, key: Key, data: bytes, headers: dict[str, str]) -> None:
        if len(data) > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= len(old[0])
            self._items[key] = (data, dict(headers))
            self._bytes += len(data)
            while self._bytes > self.max_bytes:
                _, (dropped, _) = self._items.popitem(last=False)
                self._bytes -= len(dropped)

    def drop_run(self, run_id: str) -> None:
        with self._lock:
            for key in [k for k in self._items if k[0] == run_id]:
                self._bytes -= len(self._items.pop(key)[0])

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {
                "items": len(self._items),
                "bytes": self._bytes,
                "hits": self.hits,
                "misses": self.misses,
            }
