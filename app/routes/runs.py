"""``/api/runs``: start a localization run, follow it, control it, export it.

Controls act between two filter steps (see app.jobs): ``pause`` returns once the job is
parked, ``step`` once exactly one more step is stored, ``resume`` and ``cancel`` at once.
A control that does not fit the run's state (e.g. ``step`` on a finished run) is 409.

``resume`` on an ``interrupted`` run (cancelled, or left running when the server died) starts
its job again from the run's last checkpoint (:mod:`vizloc.checkpoint`): the store is cut back
to the checkpoint's step and the steps from there on equal an uninterrupted run's. A
``corrupt`` run is 409 with the reason.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from app.catalog import ACTIVE_RUN, FINAL_RUN, new_id
from app.deps import RunRow, StateDep, not_found, validated
from app.jobs import JobError, RunSpec
from app.routes.slam import create_slam_run
from app.schemas import AnyRunCreate, RunCreate, RunOut, SlamRunCreate
from app.security import scrub_paths
from vizloc.engine import LocalizeConfig
from vizloc.report import REPORT_NAME, write_report
from vizloc.route_filter import RouteFilterConfig

router = APIRouter(prefix="/api/runs", tags=["runs"])

EXPORTS = {
    "trajectory.csv": "text/csv",
    "trajectory.tum": "text/plain",
    "metrics.json": "application/json",
    "report.html": "text/html",
}


def run_out(row: dict[str, Any]) -> RunOut:
    total = row["total"] or 0
    fields = {**row, "error": scrub_paths(row["error"])}  # a file name, never a server path
    return RunOut(**fields, progress=row["steps"] / total if total else 0.0)


def _spec(
    state: Any, body: RunCreate, q: dict[str, Any], rid: str, resume: bool = False
) -> RunSpec:
    """The job's spec for a run of ``body`` on query source row ``q`` (422 when invalid)."""
    truth: str | None = None
    if body.truth == "index":
        truth = "index"
    elif body.truth == "track":
        if not q["track_path"]:
            raise HTTPException(422, f"truth: source {q['id']} has no track")
        truth = q["track_path"]
    cfg = LocalizeConfig(
        scorer=body.scorer,
        filter=RouteFilterConfig(particles=body.particles),
        start=body.start,
        stop=body.stop,
        stride=body.stride,
    )
    validated(cfg)
    return RunSpec(
        run_id=rid,
        map_dir=state.map_dir(body.map_id),
        query_path=Path(q["path"]),
        run_dir=state.run_dir(rid),
        cfg=cfg,
        truth=truth,
        tolerance=body.tolerance,
        seed=body.seed,
        delay_s=body.delay_s,
        start_paused=body.start_paused and not resume,
        resume=resume,
        checkpoint_every=state.settings.checkpoint_every,
        checkpoint_min_s=state.settings.checkpoint_min_s,
        worker=state.settings.run_worker,
    )


@router.post("", status_code=202, response_model=RunOut, responses={404: {}, 409: {}, 422: {}})
def create_run(body: AnyRunCreate, state: StateDep) -> RunOut:
    """Start a run in the background: localize ``query_id`` against ``map_id`` (``kind``
    ``visual``, the default) or PF-SLAM over the log ``source_id`` (``kind`` ``slam``)."""
    if isinstance(body, SlamRunCreate):
        return run_out(create_slam_run(body, state))
    m = state.catalog.get_map(body.map_id)
    if m is None:
        raise not_found("map", body.map_id)
    if m["status"] != "done":
        raise HTTPException(409, f"map {m['id']} is {m['status']}, not done")
    q = state.catalog.get_source(body.query_id)
    if q is None:
        raise not_found("source", body.query_id)
    if q["kind"] == "slam":
        raise HTTPException(422, f"query_id: source {q['id']} is a SLAM log, not a drive video")
    if body.start >= q["frames"]:
        raise HTTPException(
            422,
            f"start: {body.start} is beyond the query's {q['frames']} frames (0..{q['frames'] - 1})",
        )
    rid = new_id("run")
    spec = _spec(state, body, q, rid)
    row = state.catalog.add_run(
        id=rid,
        map_id=m["id"],
        query_id=q["id"],
        status="queued",
        path=str(state.run_dir(rid)),
        total=len(range(body.start, min(body.stop or q["frames"], q["frames"]), body.stride)),
        truth=body.truth if spec.truth else None,
        seed=body.seed,
        config=body.model_dump(),
    )
    state.runner.submit_run(spec)
    return run_out(row)


def resume_interrupted(state: Any, row: dict[str, Any]) -> RunOut:
    """Start an interrupted run's job again from its last checkpoint (409 when it cannot)."""
    rid = row["id"]
    store = state.store(rid)  # raises CorruptRun (409) for a damaged folder
    if store is not None and store.meta.get("kind", "visual") != "visual":
        raise HTTPException(409, f"run {rid} is a {store.meta.get('kind')} run: not resumable")
    m = state.catalog.get_map(row["map_id"])
    if m is None or m["status"] != "done":
        raise HTTPException(409, f"run {rid}: its map {row['map_id']} is not available")
    q = state.catalog.get_source(row["query_id"])
    if q is None:
        raise HTTPException(409, f"run {rid}: its query source {row['query_id']} was deleted")
    try:
        body = RunCreate(**row["config"])
    except ValueError as exc:
        raise HTTPException(
            409, f"run {rid}: its stored configuration is invalid ({exc})"
        ) from None
    spec = _spec(state, body, q, rid, resume=store is not None)
    if not state.catalog.claim_run(
        rid, "interrupted", status="queued", error=None, metrics=None, finished_at=None
    ):
        raise HTTPException(409, f"run {rid} is no longer interrupted")
    state.forget_store(rid)  # the job cuts the store back to its checkpoint
    for name in (*EXPORTS, "recording.viser"):  # made from the steps before the interruption
        (state.run_dir(rid) / name).unlink(missing_ok=True)
    state.runner.submit_run(spec)
    info = state.run_info(rid)
    assert info is not None
    return run_out(info)


@router.get("", response_model=list[RunOut])
def list_runs(state: StateDep) -> list[RunOut]:
    out = []
    for r in state.catalog.list_runs():
        info = state.run_info(r["id"])
        out.append(run_out(info if info is not None else r))
    return out


@router.get("/{run_id}", response_model=RunOut, responses={404: {}})
def get_run(row: RunRow) -> RunOut:
    return run_out(row)


async def _control(state: Any, run_id: str, action: str) -> RunOut:
    try:
        await run_in_threadpool(getattr(state.runner, action), run_id)
    except JobError as exc:
        raise HTTPException(409, str(exc)) from None
    info = state.run_info(run_id)
    assert info is not None
    return run_out(info)


_CONTROL_DOC: dict[int | str, dict[str, Any]] = {
    404: {},
    409: {"description": "the run is not in a state for this"},
}


@router.post("/{run_id}/pause", response_model=RunOut, responses=_CONTROL_DOC)
async def pause_run(state: StateDep, row: RunRow) -> RunOut:
    """Pause between two steps; the reply's ``steps`` is where it stopped."""
    return await _control(state, row["id"], "pause")


@router.post("/{run_id}/resume", response_model=RunOut, responses=_CONTROL_DOC)
async def resume_run(state: StateDep, row: RunRow) -> RunOut:
    """Resume a paused run; an ``interrupted`` one goes on from its last checkpoint."""
    if row["status"] == "interrupted" and state.runner.live(row["id"]) is None:
        return await run_in_threadpool(resume_interrupted, state, row)
    if row["status"] == "corrupt":
        raise HTTPException(409, f"run {row['id']} is corrupt: {row['error']}")
    return await _control(state, row["id"], "resume")


@router.post("/{run_id}/step", response_model=RunOut, responses=_CONTROL_DOC)
async def step_run(state: StateDep, row: RunRow) -> RunOut:
    """Advance a paused run by exactly one filter step."""
    return await _control(state, row["id"], "step")


@router.post("/{run_id}/cancel", response_model=RunOut, responses=_CONTROL_DOC)
async def cancel_run(state: StateDep, row: RunRow) -> RunOut:
    """Stop the run between steps (it becomes ``interrupted`` and keeps its steps); 409 for
    a run that is not queued, running or paused (nothing to stop)."""
    if not state.runner.cancel(row["id"]) and row["status"] not in ACTIVE_RUN:
        raise HTTPException(409, f"run {row['id']} is {row['status']}: nothing to cancel")
    return run_out(row)


def _export(state: Any, row: dict[str, Any], name: str) -> FileResponse:
    path = state.run_dir(row["id"]) / name
    if not path.is_file():
        raise HTTPException(409, f"run {row['id']} is {row['status']}: no {name} yet")
    return FileResponse(path, media_type=EXPORTS[name], filename=f"{row['id']}-{name}")


_EXPORT_DOC: dict[int | str, dict[str, Any]] = {404: {}, 409: {"description": "not finished"}}


@router.get("/{run_id}/trajectory.csv", response_class=FileResponse, responses=_EXPORT_DOC)
def trajectory_csv(state: StateDep, row: RunRow) -> FileResponse:
    """The estimate per step (see vizloc.runs)."""
    return _export(state, row, "trajectory.csv")


@router.get("/{run_id}/trajectory.tum", response_class=FileResponse, responses=_EXPORT_DOC)
def trajectory_tum(state: StateDep, row: RunRow) -> FileResponse:
    """TUM rows ``t x y z qx qy qz qw`` (evo reads it)."""
    return _export(state, row, "trajectory.tum")


@router.get("/{run_id}/metrics.json", response_class=FileResponse, responses=_EXPORT_DOC)
def metrics_json(state: StateDep, row: RunRow) -> FileResponse:
    return _export(state, row, "metrics.json")


_REPORT_LOCK = threading.Lock()


@router.get("/{run_id}/report.html", response_class=FileResponse, responses=_EXPORT_DOC)
def report_html(state: StateDep, row: RunRow) -> FileResponse:
    """The run's HTML report (error, K(t), spread and ESS, particle snapshots).

    A visual run's report is rendered on first request once the run has ended, then kept in
    the run folder (the job writes the other exports; the report's figures, ~0.8 s of
    matplotlib per run, took CPU from the runs still computing and from the requests).
    """
    run_dir = state.run_dir(row["id"])
    metrics = run_dir / "metrics.json"
    if row["kind"] == "visual" and row["status"] in FINAL_RUN and metrics.is_file():
        with _REPORT_LOCK:
            if not (run_dir / REPORT_NAME).is_file():
                store = state.store(row["id"])
                if store is not None and len(store):
                    write_report(run_dir, store, json.loads(metrics.read_text(encoding="utf-8")))
    return _export(state, row, REPORT_NAME)


_RECORD_LOCK = threading.Lock()


@router.get(
    "/{run_id}/recording.viser",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/octet-stream": {}}},
        404: {},
        409: {"description": "the run is still computing, or the 3-D view is disabled"},
    },
)
def recording(state: StateDep, row: RunRow) -> FileResponse:
    """A ``.viser`` recording of the run for viser's offline player (``?playbackPath=``).

    Made on first request after the run ended (a private viser server replays the steps),
    then cached in the run folder. viser's client plays it from ``/viser/?playbackPath=`` on
    this origin, so it needs no CORS header (another origin may not read it).
    """
    if row["status"] not in ("done", "failed", "interrupted"):
        raise HTTPException(409, f"run {row['id']} is {row['status']}: record it once it ends")
    if not state.settings.viser:
        raise HTTPException(409, "the 3-D view is disabled (VIZLOC_VISER=false)")
    path = state.run_dir(row["id"]) / "recording.viser"
    with _RECORD_LOCK:
        if not path.is_file():
            store = state.store(row["id"])
            if store is None or len(store) == 0:
                raise HTTPException(409, f"run {row['id']} has no steps")
            if row["kind"] == "slam":
                from app.scene_slam import record_slam_run

                record_slam_run(store, path)
            else:
                from app.scene import record_run

                record_run(state.kmap(row["map_id"]), store, path)
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"{row['id']}.viser",
    )
