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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from app.media_jobs import JobTable, MediaJob
from vizloc.media.clip import ClipCancelled

KEEP_JOBS = 256


@dataclass
class BundleJob(MediaJob):
    """One run's bundle being made (or its end)."""

    run_id: str
    frames: int  # the clip's frames: every stored step
    stage: str = "starting"  # starting | clip | recording | exports (while running)
    frames_done: int = 0
    asked: bool = False  # a POST asked for it: no waiting client is needed to keep it going
    waiting: int = 0  # GET …/bundle.zip requests waiting for it
    finished: threading.Event = field(default_factory=threading.Event)

    def progress(self) -> dict[str, Any]:
        """The job as ``GET …/bundle/progress`` answers it."""
        return {
            "run_id": self.run_id,
            "status": self.status,
            "stage": self.stage if self.status == "running" else None,
            "frames_done": self.frames_done,
            "frames": self.frames,
            "fraction": self.frames_done / max(self.frames, 1),
            "seconds": self.seconds(),
            "error": self.error,
        }

    def finish(self, status: str, error: str | None = None) -> None:
        super().finish(status, error)
        self.finished.set()


Make = Callable[[BundleJob], None]  # writes the bundle, reporting into the job


class BundleJobs(JobTable[BundleJob]):
    """The bundle jobs of the server, one per run at a time, by run (thread-safe)."""

    def __init__(self) -> None:
        super().__init__(KEEP_JOBS)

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
