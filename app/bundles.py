"""Bundle jobs: a run's offline bundle made on a thread of its own, with progress, cancellable.

A bundle (:func:`vizloc.media.bundle.write_bundle`) clips every step of the run, so on a long
run its first request takes minutes. ``POST /api/runs/{id}/bundle`` (:mod:`app.routes.media`)
starts a :class:`BundleJob` (or joins the one running for that run: one bundle per run, kept in
its folder), ``GET …/bundle/progress`` says how far it got (the part being made, clip frames
done of frames), ``POST …/bundle/cancel`` stops it between two clip frames (no zip is kept).
``GET …/bundle.zip`` of a run whose bundle is not kept yet starts or joins the job and waits for
it; when every such waiting client has left, and no ``POST`` asked for the bundle, the job is
cancelled (as a clip whose client left).

A job ends ``done``, ``cancelled`` or ``failed`` (with the reason); the last job of a run is
kept so its end can be read, at most :data:`KEEP_JOBS` of them.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vizloc.media.clip import ClipCancelled

KEEP_JOBS = 256


@dataclass
class BundleJob:
    """One run's bundle being made (or its end)."""

    run_id: str
    frames: int  # the clip's frames: every stored step
    status: str = "running"  # running | done | cancelled | failed
    stage: str = "starting"  # starting | clip | recording | exports (while running)
    frames_done: int = 0
    error: str | None = None
    started: float = field(default_factory=time.monotonic)
    ended: float | None = None
    asked: bool = False  # a POST asked for it: no waiting client is needed to keep it going
    waiting: int = 0  # GET …/bundle.zip requests waiting for it
    cancel: threading.Event = field(default_factory=threading.Event)
    finished: threading.Event = field(default_factory=threading.Event)

    def progress(self) -> dict[str, Any]:
        """The job as ``GET …/bundle/progress`` answers it."""
        end = self.ended if self.ended is not None else time.monotonic()
        return {
            "run_id": self.run_id,
            "status": self.status,
            "stage": self.stage if self.status == "running" else None,
            "frames_done": self.frames_done,
            "frames": self.frames,
            "fraction": self.frames_done / max(self.frames, 1),
            "seconds": round(end - self.started, 3),
            "error": self.error,
        }

    def finish(self, status: str, error: str | None = None) -> None:
        if self.status == "running":
            self.status, self.error, self.ended = status, error, time.monotonic()
        self.finished.set()


Make = Callable[[BundleJob], None]  # writes the bundle, reporting into the job


class BundleJobs:
    """The bundle jobs of the server, one per run at a time (thread-safe)."""

    def __init__(self) -> None:
        self._jobs: dict[str, BundleJob] = {}
        self._lock = threading.Lock()

    def get(self, run_id: str) -> BundleJob | None:
        with self._lock:
            return self._jobs.get(run_id)

    def start(self, run_id: str, frames: int, make: Make, asked: bool) -> BundleJob:
        """The running job of ``run_id``, else a new one running ``make(job)`` on a thread.

        ``asked``: a POST asks (the job then goes on without a waiting client)."""
        with self._lock:
            job = self._jobs.get(run_id)
            if job is None or job.status != "running":
                job = BundleJob(run_id, frames)
                self._jobs.pop(run_id, None)
                self._jobs[run_id] = job
                self._expire()
                threading.Thread(
                    target=_run, args=(job, make), name=f"vizloc-bundle-{run_id}", daemon=True
                ).start()
            job.asked = job.asked or asked
            return job

    def wait_for(self, job: BundleJob) -> None:
        """Count a waiting client of ``job`` (:meth:`left` when it goes)."""
        with self._lock:
            job.waiting += 1

    def left(self, job: BundleJob) -> None:
        """A waiting client went: the last one cancels a job no POST asked for."""
        with self._lock:
            job.waiting -= 1
            if job.waiting <= 0 and not job.asked and job.status == "running":
                job.cancel.set()

    def _expire(self) -> None:
        ended = sorted(
            (j for j in self._jobs.values() if j.ended is not None), key=lambda j: j.ended or 0
        )
        for j in ended[: max(0, len(ended) - KEEP_JOBS)]:
            del self._jobs[j.run_id]

    def stop_all(self) -> None:
        """Cancel every running job (server shutdown)."""
        with self._lock:
            for j in self._jobs.values():
                j.cancel.set()


def _run(job: BundleJob, make: Make) -> None:
    try:
        make(job)
        job.finish("done")
    except ClipCancelled:
        job.finish("cancelled")
    except Exception as exc:  # the reason, for the progress endpoint and the waiting clients
        job.finish("failed", f"{exc.__class__.__name__}: {exc}")
    finally:
        job.finished.set()
