"""Read ahead of a consumer: an iterator whose items are produced by a background thread.

Video decoding (PyAV, OpenCV) releases the GIL, so decoding the next frames on a second core
while the filter works on the current one roughly hides the decode time. The queue is bounded
(``depth`` items), so memory stays flat; an exception in the producer is re-raised in the
consumer at the point where the failing item would have come; closing the iterator (or
leaving a ``for`` loop early) stops the producer.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Generator, Iterable
from typing import TypeVar

T = TypeVar("T")

_DONE = object()


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def prefetch(items: Iterable[T], depth: int = 8) -> Generator[T, None, None]:
    """Yield the items of ``items``, produced ``depth`` ahead by a daemon thread."""
    q: queue.Queue[object] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_DONE)
        except BaseException as exc:  # handed to the consumer
            q.put(_Failure(exc))

    worker = threading.Thread(target=produce, name="vizloc-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.exc
            yield item  # type: ignore[misc]
    finally:
        stop.set()
        while worker.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                worker.join(timeout=0.05)
