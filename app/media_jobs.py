"""What the clip and bundle jobs share: a job's end, its cancel flag, and the server's table
of jobs (thread-safe), which keeps ended jobs for a while so their progress can still be read.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Generic, TypeVar


@dataclass(kw_only=True)
class MediaJob:
    """A job running on a thread of its own: ``running`` until it ends ``done``, ``cancelled``
    or ``failed`` (with the reason)."""

    status: str = "running"  # running | done | cancelled | failed
    error: str | None = None
    started: float = field(default_factory=time.monotonic)
    ended: float | None = None
    cancel: threading.Event = field(default_factory=threading.Event)

    def finish(self, status: str, error: str | None = None) -> None:
        """End the job (once: a job that has ended keeps its first end)."""
        if self.status == "running":
            self.status, self.error, self.ended = status, error, time.monotonic()

    def seconds(self) -> float:
        """How long it ran (so far, while running)."""
        end = self.ended if self.ended is not None else time.monotonic()
        return round(end - self.started, 3)


J = TypeVar("J", bound=MediaJob)


class JobTable(Generic[J]):
    """The server's jobs of one kind, by key; of those ended, the last ``keep_jobs`` are kept
    (and, with ``keep_s``, only for that many seconds)."""

    def __init__(self, keep_jobs: int, keep_s: float | None = None) -> None:
        self.keep_jobs, self.keep_s = keep_jobs, keep_s
        self._jobs: dict[str, J] = {}
        self._lock = threading.Lock()

    def get(self, key: str) -> J | None:
        with self._lock:
            return self._jobs.get(key)

    def _expire(self) -> None:
        """Drop the ended jobs beyond what is kept (the caller holds the lock)."""
        now = time.monotonic()
        ended = sorted(
            ((j.ended, key) for key, j in self._jobs.items() if j.ended is not None),
            reverse=True,
        )
        for i, (when, key) in enumerate(ended):
            if i >= self.keep_jobs or (self.keep_s is not None and now - when > self.keep_s):
                del self._jobs[key]

    def stop_all(self) -> None:
        """Cancel every running job (server shutdown)."""
        with self._lock:
            for j in self._jobs.values():
                j.cancel.set()
