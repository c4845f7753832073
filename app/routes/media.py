"""A run's video clip (streamed as it is encoded, with progress, cancellable) and its offline bundle.

``GET /api/runs/{id}/clip.mp4?from=K&to=L&fps=F&layout=present|panels&job=J``
    Steps ``K … L`` (included; default the whole run as stored) painted by the run kind's
    painter (:mod:`vizloc.media.clip`), one frame per step, H.264 in a fragmented MP4, sent as
    it is encoded (chunked; no Content-Length). Headers: ``X-Clip-Job`` (the job, ``J`` when
    the client named it, to follow it before the first byte), ``X-Clip-Frames``,
    ``X-Clip-From``, ``X-Clip-To``. A run still computing is clipped up to its newest stored
    step (stored steps never change); a ``to`` past it is 409 naming the newest step. A bad
    parameter is 422 naming it; 503 while as many clips as allowed are encoding.
``GET /api/runs/{id}/clip/progress?job=J``
    the job's status (``running | done | cancelled | failed``), frames done of frames, bytes
    sent, seconds, the error of a failed one.
``POST /api/runs/{id}/clip/cancel?job=J``
    stops the encoder between two frames (the response ends there). A client that disconnects
    stops it too.
``GET /api/runs/{id}/bundle.zip``
    the run's offline bundle (:mod:`vizloc.media.bundle`): made once the run has ended and kept
    in its folder; a request before it is kept waits for it to be made; 409 for a run still
    computing.
``POST /api/runs/{id}/bundle``, ``GET …/bundle/progress``, ``POST …/bundle/cancel``
    the bundle made as a job (:mod:`app.bundles`): started (202, or 200 when kept), followed
    (the part being made, clip frames done of frames), stopped between two clip frames.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse

from app.bundles import BundleJob, BundleJobs
from app.catalog import RunRow
from app.clips import Busy, ClipJob, ClipJobs, run_job
from app.deps import RunDep, StateDep
from app.recording import recording_file, recording_frames
from app.state import AppState
from vizloc.errors import ConfigError
from vizloc.media.bundle import write_bundle
from vizloc.media.clip import DEFAULT_FPS, ClipRange, StepsNotStored, clip_range, stream_clip
from vizloc.run.driver import ACTIVE_STATUSES
from vizloc.run.store import RunStore

router = APIRouter(prefix="/api/runs", tags=["media"])

BUNDLE = "bundle.zip"
_JOB_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def clip_jobs(request: Request) -> ClipJobs:
    """The server's clip jobs (made with the app, :func:`app.main.create_app`)."""
    jobs: ClipJobs = request.app.state.clip_jobs
    return jobs


def _clip_of(
    state: AppState,
    row: RunRow,
    first: int | None,
    last: int | None,
    fps: float,
    layout: str,
) -> ClipRange:
    store = state.store(row["id"])
    stored = 0 if store is None else len(store)
    active = row["status"] in ACTIVE_STATUSES
    try:
        return clip_range(stored, first, last, fps, layout, active)
    except ConfigError as exc:
        raise HTTPException(422, f"{exc.field}: {exc.reason}") from None
    except StepsNotStored as exc:
        raise HTTPException(409, f"run {row['id']} is {row['status']}: {exc}") from None


_CLIP_DOC: dict[int | str, dict[str, Any]] = {
    200: {"content": {"video/mp4": {}}, "description": "the clip, streamed as it is encoded"},
    404: {},
    409: {"description": "`to` is past the newest step of a run still computing"},
    422: {"description": "a bad parameter (named)"},
    503: {
        "description": "as many clips as allowed are encoding (Retry-After)",
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "properties": {"detail": {"type": "string"}},
                    "required": ["detail"],
                }
            }
        },
    },
}


@router.get("/{run_id}/clip.mp4", response_class=StreamingResponse, responses=_CLIP_DOC)
def get_clip(
    request: Request,
    state: StateDep,
    row: RunDep,
    first: Annotated[int | None, Query(alias="from", description="first step (default 0)")] = None,
    last: Annotated[
        int | None,
        Query(alias="to", description="last step, included (default: the newest stored)"),
    ] = None,
    fps: Annotated[float, Query(description="frames (steps) per second, 0.5 … 60")] = DEFAULT_FPS,
    layout: Annotated[str, Query(description="present (for an audience) or panels")] = "present",
    job: Annotated[
        str | None, Query(description="the client's name for the job (to follow its progress)")
    ] = None,
) -> StreamingResponse:
    """An H.264 MP4 of the run's steps ``from … to``, one frame per step, streamed as it is
    encoded; follow it with ``…/clip/progress?job=``, stop it with ``…/clip/cancel?job=``."""
    if job is not None and not _JOB_ID.match(job):
        raise HTTPException(422, "job: 1 to 64 letters, digits, '-' or '_'")
    clip = _clip_of(state, row, first, last, fps, layout)
    store = state.store(row["id"])
    assert store is not None
    jobs = clip_jobs(request)
    try:
        cj = jobs.start(row["id"], clip, job)
    except Busy as exc:
        raise HTTPException(503, str(exc), headers={"Retry-After": "5"}) from None
    except KeyError:
        raise HTTPException(409, f"job: {job!r} is already in use") from None

    def progress(i: int) -> None:
        cj.frames_done = i

    chunks = stream_clip(store, clip, progress, cj.cancel)
    name = f"{row['id']}-{clip.first}-{clip.last}-{clip.layout}.mp4"
    headers = {
        "X-Clip-Job": cj.id,
        "X-Clip-Frames": str(clip.frames),
        "X-Clip-From": str(clip.first),
        "X-Clip-To": str(clip.last),
        "Content-Disposition": f'attachment; filename="{name}"',
        "Cache-Control": "no-store",
    }
    return StreamingResponse(run_job(cj, chunks), media_type="video/mp4", headers=headers)


def _job(request: Request, row: RunRow, job: str) -> ClipJob:
    cj = clip_jobs(request).get(job)
    if cj is None or cj.run_id != row["id"]:
        raise HTTPException(404, f"no clip job {job!r} of run {row['id']}")
    return cj


@router.get("/{run_id}/clip/progress", responses={404: {}})
def clip_progress(request: Request, row: RunDep, job: Annotated[str, Query()]) -> dict[str, Any]:
    """How far the clip job ``job`` got: status, frames done of frames, bytes sent."""
    return _job(request, row, job).progress()


@router.post(
    "/{run_id}/clip/cancel", responses={404: {}, 409: {"description": "the job has ended"}}
)
def clip_cancel(request: Request, row: RunDep, job: Annotated[str, Query()]) -> dict[str, Any]:
    """Stop the clip job ``job`` between two frames (its response ends there)."""
    cj = _job(request, row, job)
    if cj.status != "running":
        raise HTTPException(409, f"clip job {job!r} is {cj.status}: nothing to cancel")
    cj.cancel.set()
    return cj.progress()


def bundle_jobs(request: Request) -> BundleJobs:
    """The server's bundle jobs (made with the app, :func:`app.main.create_app`)."""
    jobs: BundleJobs = request.app.state.bundle_jobs
    return jobs


def _bundle_path(state: AppState, row: RunRow) -> Path:
    return state.run_dir(row["id"]) / BUNDLE


def _bundle_job(request: Request, state: AppState, row: RunRow, asked: bool) -> BundleJob:
    """The run's running bundle job, else a new one (409 for a run computing or stepless)."""
    if row["status"] in ACTIVE_STATUSES:
        raise HTTPException(409, f"run {row['id']} is {row['status']}: bundle it once it ends")
    store = state.store(row["id"])
    if store is None or len(store) == 0:
        raise HTTPException(409, f"run {row['id']} has no steps")
    path = _bundle_path(state, row)

    def make(job: BundleJob) -> None:
        def progress(i: int) -> None:
            job.frames_done = i

        def stage(name: str) -> None:
            job.stage = name

        recorder, why = None, "the 3-D view is disabled on this server (VIZLOC_VISER=false)"
        if state.settings.viser:

            def recorder(_store: RunStore, dest: Path) -> int:
                recording = recording_file(state, row)
                shutil.copyfile(recording, dest)
                return recording_frames(recording)

            why = ""
        write_bundle(
            store, path, row["id"], path.parent, recorder, why,
            progress=progress, cancel=job.cancel, stage=stage,
        )  # fmt: skip

    return bundle_jobs(request).start(row["id"], len(store), make, asked)


def _bundle_file(state: AppState, row: RunRow) -> FileResponse:
    return FileResponse(
        _bundle_path(state, row), media_type="application/zip", filename=f"{row['id']}-bundle.zip"
    )


def _kept(state: AppState, row: RunRow) -> dict[str, Any]:
    size = _bundle_path(state, row).stat().st_size
    return {"run_id": row["id"], "status": "done", "kept": True, "bytes": size}


@router.get(
    "/{run_id}/bundle.zip",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/zip": {}}},
        404: {},
        409: {"description": "the run is still computing, or its bundle was cancelled"},
        500: {"description": "the bundle failed (the reason)"},
    },
)
async def get_bundle(request: Request, state: StateDep, row: RunDep) -> FileResponse:
    """The run's offline bundle: an HTML player that opens from the file system, the clip of
    every step, the ``.viser`` recording, the exports and a manifest with the sha256 of every
    input and bundle file. Made after the run ended (on this request, or ``POST …/bundle``
    with progress), then kept; this request waits for it (``…/bundle/progress`` follows it)."""
    if _bundle_path(state, row).is_file():
        return _bundle_file(state, row)
    jobs = bundle_jobs(request)
    job = await run_in_threadpool(_bundle_job, request, state, row, False)
    jobs.wait_for(job)
    try:
        while not await run_in_threadpool(job.finished.wait, 0.5):
            if await request.is_disconnected():
                break
    finally:
        jobs.left(job)
    if job.status == "done":
        return _bundle_file(state, row)
    if job.status == "failed":
        raise HTTPException(500, f"the bundle of run {row['id']} failed: {job.error}")
    raise HTTPException(409, f"the bundle of run {row['id']} was {job.status}")


@router.post(
    "/{run_id}/bundle",
    status_code=202,
    responses={
        200: {"description": "the bundle is kept: download it"},
        404: {},
        409: {"description": "the run is still computing"},
    },
)
def make_bundle(
    request: Request, response: Response, state: StateDep, row: RunDep
) -> dict[str, Any]:
    """Start making the run's bundle (or join the job making it): 202 with its progress, 200
    when it is kept already. Follow it with ``…/bundle/progress``, stop it with
    ``…/bundle/cancel``; once ``done``, ``…/bundle.zip`` downloads it."""
    if _bundle_path(state, row).is_file():
        response.status_code = 200
        return _kept(state, row)
    return _bundle_job(request, state, row, asked=True).progress()


@router.get("/{run_id}/bundle/progress", responses={404: {"description": "no bundle job"}})
def bundle_progress(request: Request, state: StateDep, row: RunDep) -> dict[str, Any]:
    """How far the run's bundle job got: status, the part being made (``clip``, ``recording``,
    ``exports``), clip frames done of frames; ``done`` with ``kept`` once the zip is kept."""
    job = bundle_jobs(request).get(row["id"])
    if job is not None and job.status != "done":
        return job.progress()
    if _bundle_path(state, row).is_file():
        return {**(job.progress() if job else {}), **_kept(state, row)}
    raise HTTPException(404, f"no bundle job of run {row['id']}")


@router.post(
    "/{run_id}/bundle/cancel", responses={404: {}, 409: {"description": "the job has ended"}}
)
def bundle_cancel(request: Request, row: RunDep) -> dict[str, Any]:
    """Stop the run's bundle job between two clip frames (no zip is kept)."""
    job = bundle_jobs(request).get(row["id"])
    if job is None:
        raise HTTPException(404, f"no bundle job of run {row['id']}")
    if job.status != "running":
        raise HTTPException(409, f"the bundle job of run {row['id']} is {job.status}")
    job.cancel.set()
    return job.progress()
