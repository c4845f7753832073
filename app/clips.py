"""Clip jobs: a run's video clip encoded on a thread of its own and streamed to one client.

``GET /api/runs/{id}/clip.mp4`` (:mod:`app.routes.media`) starts a :class:`ClipJob`: a
producer thread paints and encodes the clip (:func:`vizloc.media.clip.stream_clip`) into a
bounded queue of MP4 fragments, which the response's body drains as it is sent. Memory stays
at a few fragments (about 2 s of video each) whatever the clip's length; a client that reads
slowly holds the encoder back instead of filling the memory.

A job ends ``done``, ``cancelled`` (``POST …/clip/cancel``, or the client went away: the body's
``finally`` sets the job's cancel flag, which the painter checks between two frames and the
producer while it waits to hand over a fragment) or ``failed`` (with the reason). Finished jobs
are kept for :data:`KEEP_S` seconds so their progress can still be read, at most
:data:`KEEP_JOBS` of them; at most ``max_active`` clips encode at once (each takes a core).
"""

from __future__ import annotations

import queue
import secrets
import threading
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Any

from starlette.concurrency import run_in_threadpool

from app.media_jobs import JobTable, MediaJob
from vizloc.media.clip import ClipCancelled, ClipRange

KEEP_S = 600.0
KEEP_JOBS = 64
QUEUE_CHUNKS = 4  # MP4 fragments between the encoder and the socket
_END = b""


@dataclass
class ClipJob(MediaJob):
    """One clip being encoded (or finished): what it is and how far it got."""

    id: str
    run_id: str
    clip: ClipRange
    frames_done: int = 0
    bytes_sent: int = 0

    def progress(self) -> dict[str, Any]:
        """The job as ``GET …/clip/progress`` answers it."""
        c = self.clip
        return {
            "job": self.id,
            "run_id": self.run_id,
            "status": self.status,
            "frames_done": self.frames_done,
            "frames": c.frames,
            "fraction": self.frames_done / c.frames,
            "from": c.first,
            "to": c.last,
            "fps": c.fps,
            "layout": c.layout,
            "bytes_sent": self.bytes_sent,
            "seconds": self.seconds(),
            "error": self.error,
        }


class Busy(Exception):
    """As many clips as allowed are encoding."""


class ClipJobs(JobTable[ClipJob]):
    """The clip jobs of the server, by job (thread-safe)."""

    def __init__(self, max_active: int = 2) -> None:
        super().__init__(KEEP_JOBS, KEEP_S)
        self.max_active = max_active

    def start(self, run_id: str, clip: ClipRange, job_id: str | None) -> ClipJob:
        """A new running job (``job_id``: the client's name for it, else a random one).

        Raises :class:`Busy` at ``max_active`` running jobs and KeyError for a name in use."""
        with self._lock:
            self._expire()
            if sum(j.status == "running" for j in self._jobs.values()) >= self.max_active:
                raise Busy(f"{self.max_active} clips are encoding; try again when one ends")
            jid = job_id or secrets.token_urlsafe(9)
            if jid in self._jobs:
                raise KeyError(jid)
            job = ClipJob(jid, run_id, clip)
            self._jobs[jid] = job
            return job


def run_job(job: ClipJob, chunks: Iterator[bytes]) -> AsyncIterator[bytes]:
    """The response body of ``job``: ``chunks`` (the encoder's MP4 fragments) produced on a
    thread of their own, handed over through a bounded queue."""
    q: queue.Queue[bytes | BaseException] = queue.Queue(QUEUE_CHUNKS)

    def produce() -> None:
        try:
            for chunk in chunks:
                while True:  # wait for room, unless the job was cancelled meanwhile
                    if job.cancel.is_set():
                        raise ClipCancelled("cancelled")
                    try:
                        q.put(chunk, timeout=0.2)
                        break
                    except queue.Full:
                        continue
            job.finish("done")
            q.put(_END)
        except ClipCancelled:
            job.finish("cancelled")
            _offer(q, _END)
        except Exception as exc:  # the reason, for the progress endpoint; the body aborts
            job.finish("failed", f"{exc.__class__.__name__}: {exc}")
            _offer(q, exc)
        finally:
            close = getattr(chunks, "close", None)
            if close is not None:
                close()

    threading.Thread(target=produce, name=f"vizloc-clip-{job.id}", daemon=True).start()

    async def body() -> AsyncIterator[bytes]:
        try:
            while True:
                item = await run_in_threadpool(q.get)
                if isinstance(item, BaseException):
                    raise item
                if item == _END:
                    return
                job.bytes_sent += len(item)
                yield item
        finally:  # done, or the client left (the task was cancelled): stop the encoder
            job.cancel.set()

    return body()


def _offer(q: queue.Queue[bytes | BaseException], item: bytes | BaseException) -> None:
    """Put ``item`` unless the queue is full (then the reader is not waiting for it)."""
    try:
        q.put_nowait(item)
    except queue.Full:
        pass
