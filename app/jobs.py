"""Background jobs: map builds and runs of any kind in threads, with progress and control.

A run job hands its run kind (:mod:`vizloc.run.kinds`) to the run driver
(:func:`vizloc.run.driver.drive`), which appends each step to the run's store and checkpoints
it; this module only provides the driver's gate and what the web needs around it. Between two
steps the gate honours the controls, so pausing and single-stepping are exact: ``pause``
returns once the worker is parked between steps, ``step`` lets exactly one more step through
and returns once it is stored and the worker is parked again.

At most ``max_jobs`` jobs compute at once (a semaphore); the others are ``queued``. A paused
run gives its slot back while it is parked and takes one again to compute its next step; a
pause that comes while it waits for a slot parks it there. Cancelling (or shutting down) a run
stops it between steps: it becomes ``interrupted`` and keeps, and exports, the steps it
computed. The catalogue holds the durable state; the live counters of an active job are in
memory (:meth:`JobRunner.live`) and written to the catalogue a few times a second and at every
change of status.

Resume: the driver checkpoints at step 0, every ``checkpoint_every`` steps (but at most one per
``checkpoint_min_s``) and where it stops. A spec with ``resume=True`` reopens the store at its
last checkpoint (:func:`vizloc.run.resume.open_for_resume`) and goes on from there; the resumed
steps equal those of an uninterrupted run.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

from app.catalog import Catalog
from app.live_maps import LiveKeyframes
from vizloc.errors import VizlocError
from vizloc.route.keyframes import BuildProgress, MapBuildConfig, build_map
from vizloc.route.report import REPORT_NAME
from vizloc.run.checkpoint import Checkpoint
from vizloc.run.child_iter import WorkerKilled
from vizloc.run.driver import CheckpointPolicy, drive, finish
from vizloc.run.folder import STORE_DIR
from vizloc.run.fork import start_fork
from vizloc.run.kinds import Record, RunKind
from vizloc.run.resume import open_for_resume
from vizloc.run.store import RunStore

log = logging.getLogger(__name__)

_FLUSH_S = 0.25  # catalogue writes of progress at most this often
_WAIT_S = 30.0  # longest a pause/step request waits for the worker


class LiveCounters(TypedDict):
    """What an active job knows ahead of the catalogue."""

    status: str
    steps: int
    total: int


@dataclass(frozen=True)
class ForkFrom:
    """A fork's parent: its run folder, the last step they share, the fork's parameters."""

    parent_dir: Path
    step: int
    params: dict[str, Any]


@dataclass(frozen=True)
class RunSpec:
    """What a run job needs: its run (a kind's :class:`~vizloc.run.kinds.RunKind`) and where."""

    run_id: str
    run_dir: Path
    make_run: Callable[[], RunKind] | None  # called in the job's thread (a map takes a while)
    delay_s: float = 0.0  # pause between steps (live demos)
    start_paused: bool = False
    resume: bool = False  # go on from the store's last checkpoint
    checkpoints: CheckpointPolicy = field(default_factory=CheckpointPolicy)
    fork: ForkFrom | None = None  # a new fork: its store starts as a copy of the parent's steps
    worker: str = "process"  # where a fork's visual steps compute (see vizloc.route.run)


@dataclass
class _Job:
    id: str
    kind: str  # "map" | "run"
    cond: threading.Condition = field(default_factory=threading.Condition)
    status: str = "queued"
    steps: int = 0
    total: int = 0
    paused: bool = False
    credits: int = 0
    parked: bool = False
    cancel: bool = False
    finished: bool = False
    thread: threading.Thread | None = None
    holds_slot: bool = False
    flushed_at: float = 0.0


class JobError(VizlocError):
    """A control request that does not fit the job's state (HTTP 409)."""


class JobRunner:
    """Runs map builds and localization runs in background threads."""

    def __init__(self, catalog: Catalog, max_jobs: int = 2) -> None:
        self.catalog = catalog
        self._slots = threading.BoundedSemaphore(max_jobs)
        self._jobs: dict[str, _Job] = {}
        self._lock = threading.Lock()
        self._building: dict[str, LiveKeyframes] = {}  # map id → key frames selected so far

    # -- submission ------------------------------------------------------------------------
    def _start(self, job: _Job, target: Any, *args: Any) -> None:
        with self._lock:
            self._jobs[job.id] = job
        job.thread = threading.Thread(
            target=target, args=(job, *args), name=f"vizloc-{job.id}", daemon=True
        )
        job.thread.start()

    def submit_map(
        self, map_id: str, source: Path, out_dir: Path, cfg: MapBuildConfig, track: Path | None
    ) -> None:
        """Build a map in the background (status ``queued`` → ``building`` → ``done``)."""
        with self._lock:
            self._building[map_id] = LiveKeyframes()
        self._start(_Job(map_id, "map"), self._build, source, out_dir, cfg, track)

    def submit_run(self, spec: RunSpec) -> None:
        """Start a run of any kind in the background."""
        job = _Job(spec.run_id, "run", paused=spec.start_paused)
        self._start(job, self._run, spec)

    # -- queries and controls --------------------------------------------------------------
    def _job(self, id_: str) -> _Job | None:
        with self._lock:
            return self._jobs.get(id_)

    def live(self, id_: str) -> LiveCounters | None:
        """Status and counters of an active job, or None when it is not running here."""
        job = self._job(id_)
        if job is None or job.finished:
            return None
        with job.cond:
            return LiveCounters(status=job.status, steps=job.steps, total=job.total)

    def building(self, map_id: str) -> LiveKeyframes | None:
        """The key frames selected so far by a build that is queued or running here."""
        with self._lock:
            return self._building.get(map_id)

    def _wait(self, job: _Job, done: Any) -> None:
        deadline = time.monotonic() + _WAIT_S
        while not done() and not job.finished:
            left = deadline - time.monotonic()
            if left <= 0:
                raise JobError(f"{job.id}: the job did not respond within {_WAIT_S:g} s")
            job.cond.wait(left)

    def _active_run(self, id_: str) -> _Job:
        job = self._job(id_)
        if job is None or job.kind != "run" or job.finished:
            raise JobError(f"run {id_} is not active")
        return job

    def pause(self, run_id: str) -> None:
        """Stop the run between two steps; returns once the worker is parked."""
        job = self._active_run(run_id)
        with job.cond:
            job.paused = True
            job.cond.notify_all()
            self._wait(job, lambda: job.parked or job.status == "queued")

    def resume(self, run_id: str) -> None:
        job = self._active_run(run_id)
        with job.cond:
            job.paused = False
            job.credits = 0
            if job.status == "paused":
                job.status = "running"
                self._flush_run(job, force=True)
            job.cond.notify_all()

    def step(self, run_id: str) -> None:
        """Let exactly one step through a paused run; returns once it is stored."""
        job = self._active_run(run_id)
        with job.cond:
            if not job.paused:
                raise JobError(f"run {run_id} is not paused")
            self._wait(job, lambda: job.parked)
            target = job.steps + 1
            job.credits += 1
            job.cond.notify_all()
            self._wait(job, lambda: job.steps >= target and job.parked)

    def cancel(self, id_: str) -> bool:
        """Ask a job to stop; True if it was active."""
        job = self._job(id_)
        if job is None or job.finished:
            return False
        with job.cond:
            job.cancel = True
            job.cond.notify_all()
        return True

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Cancel every job and wait for the threads."""
        with self._lock:
            jobs = list(self._jobs.values())
        for job in jobs:
            self.cancel(job.id)
        for job in jobs:
            if job.thread is not None:
                job.thread.join(timeout_s)

    # -- workers ---------------------------------------------------------------------------
    def _flush_run(self, job: _Job, force: bool = False, **extra: Any) -> None:
        now = time.monotonic()
        if force or now - job.flushed_at >= _FLUSH_S:
            job.flushed_at = now
            self.catalog.update_run(
                job.id, status=job.status, steps=job.steps, total=job.total, **extra
            )

    def _gate(self, job: _Job, delay_s: float) -> bool:
        """Between two steps: wait while paused (or for the delay) and for a compute slot;
        False to stop. A pause that comes while the job waits for a slot parks it."""
        with job.cond:
            if delay_s > 0 and not job.paused and job.steps > 0:
                job.cond.wait_for(lambda: job.cancel or job.paused, delay_s)
            while True:
                while not job.cancel and job.paused and job.credits == 0:
                    if not job.parked:
                        job.parked = True
                        job.status = "paused"
                        self._release_slot(job)  # a parked run lets a queued job compute
                        self._flush_run(job, force=True)
                        job.cond.notify_all()
                    job.cond.wait()
                job.parked = False
                if job.cancel:
                    return False
                if job.holds_slot or self._slots.acquire(timeout=0.0):
                    job.holds_slot = True
                    break
                job.cond.wait(0.05)  # no slot yet: controls stay free, a pause parks it
            if job.paused:
                job.credits -= 1
            elif job.status != "running":
                job.status = "running"
                self._flush_run(job, force=True)
            return True

    def _acquire_slot(self, job: _Job) -> None:
        """Wait for a compute slot (status ``queued``); gives up when the job is cancelled."""
        while not job.cancel:
            if self._slots.acquire(timeout=0.1):
                job.holds_slot = True
                return

    def _release_slot(self, job: _Job) -> None:
        if job.holds_slot:
            job.holds_slot = False
            self._slots.release()

    def _run(self, job: _Job, spec: RunSpec) -> None:
        self._acquire_slot(job)
        try:
            self._run_body(job, spec)
        except WorkerKilled as exc:  # kill -9 of the run's child: resumable like a crash
            self._finish_run(job, "interrupted", error=str(exc))
        except (VizlocError, OSError, ValueError) as exc:
            self._finish_run(job, "failed", error=str(exc))
        except Exception as exc:
            log.exception("run %s failed", job.id)
            self._finish_run(job, "failed", error=f"{type(exc).__name__}: {exc}")
        finally:
            with job.cond:
                self._release_slot(job)

    def _finish_run(self, job: _Job, status: str, **extra: Any) -> None:
        with job.cond:
            job.status = status
            self._flush_run(job, force=True, finished_at=time.time(), **extra)
            job.finished = True
            job.cond.notify_all()

    def _open_store(self, job: _Job, spec: RunSpec) -> tuple[RunKind, RunStore, Checkpoint]:
        """The run, its store and the checkpoint it starts from: step 0, a new fork's state
        after the steps it shares with its parent, or the store's last checkpoint (resume)."""
        store_dir = spec.run_dir / STORE_DIR
        if spec.fork is not None and not spec.resume:
            spec.run_dir.mkdir(parents=True, exist_ok=True)
            f = spec.fork
            with RunStore.open(f.parent_dir / STORE_DIR) as parent:
                return start_fork(
                    parent, f.step, f.params, store_dir, spec.worker, str(f.parent_dir)
                )
        assert spec.make_run is not None
        run = spec.make_run()
        if not spec.resume:
            spec.run_dir.mkdir(parents=True, exist_ok=True)
            return run, RunStore.create(store_dir, run.meta()), run.initial()
        store, start, why = open_for_resume(store_dir, run, truncate=False)
        log.info("run %s resumes at step %d (%s)", job.id, start.steps, why)
        # the catalogue never counts more steps than the store holds (recovery checks it)
        self.catalog.update_run(job.id, steps=start.steps)
        store.truncate(start.steps)
        store.update_meta(status="running")
        (spec.run_dir / REPORT_NAME).unlink(missing_ok=True)  # of the interrupted steps
        return run, store, start

    def _run_body(self, job: _Job, spec: RunSpec) -> None:
        if job.cancel:
            self._finish_run(job, "interrupted", error="cancelled before it started")
            return
        with job.cond:
            job.status = "paused" if job.paused else "running"
        self._flush_run(job, force=True, started_at=time.time())
        run, store, start = self._open_store(job, spec)
        with store:
            with job.cond:
                job.total = run.total()
                job.steps = start.steps

            def on_step(rec: Record) -> None:
                with job.cond:
                    job.steps += 1
                    job.cond.notify_all()
                self._flush_run(job)

            result = drive(
                run,
                store,
                start,
                spec.checkpoints,
                gate=lambda: self._gate(job, spec.delay_s),
                on_step=on_step,
            )
            metrics = finish(run, spec.run_dir, store, result)
            (spec.run_dir / REPORT_NAME).unlink(missing_ok=True)  # rendered before a resume
        status = "interrupted" if result.stopped else "done"
        self._finish_run(
            job, status, metrics=metrics, error="cancelled" if result.stopped else None
        )

    def _build(
        self, job: _Job, source: Path, out_dir: Path, cfg: MapBuildConfig, track: Path | None
    ) -> None:
        live = self.building(job.id)

        def progress(p: BuildProgress) -> None:
            if live is not None:
                live.add(p)
            now = time.monotonic()
            if now - job.flushed_at >= _FLUSH_S or p.frames_read == p.frames_total:
                job.flushed_at = now
                self.catalog.update_map(
                    job.id,
                    frames_read=p.frames_read,
                    frames_total=p.frames_total,
                    keyframes=p.keyframes,
                )

        self._acquire_slot(job)
        try:
            status, error, keyframes = "done", None, None
            try:
                if job.cancel:
                    raise KeyboardInterrupt("cancelled")
                self.catalog.update_map(job.id, status="building")
                job.status = "building"
                kmap = build_map(source, out_dir, cfg, track, progress, lambda: job.cancel)
                keyframes = kmap.size
            except KeyboardInterrupt:
                status, error = "interrupted", "cancelled"
            except (VizlocError, OSError, ValueError) as exc:
                status, error = "failed", str(exc)
            except Exception as exc:
                log.exception("map build %s failed", job.id)
                status, error = "failed", f"{type(exc).__name__}: {exc}"
            fields: dict[str, Any] = {"status": status, "error": error}
            if keyframes is not None:
                fields["keyframes"] = keyframes
            self.catalog.update_map(job.id, **fields)
            with self._lock:
                self._building.pop(job.id, None)
            with job.cond:
                job.status = status
                job.finished = True
                job.cond.notify_all()
        finally:
            with job.cond:
                self._release_slot(job)
