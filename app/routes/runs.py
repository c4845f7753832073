"""``/api/runs``: start a localization run, follow it, control it, export it.

Controls act between two filter steps (see app.jobs): ``pause`` returns once the job is
parked, ``step`` once exactly one more step is stored, ``resume`` and ``cancel`` at once.
A control that does not fit the run's state (e.g. ``step`` on a finished run) is 409.

``resume`` on an ``interrupted`` run (cancelled, or left running when the server died) starts
its job again from the run's last checkpoint (:mod:`vizloc.run.checkpoint`): the store is cut back
to the checkpoint's step and the steps from there on equal an uninterrupted run's. A
``corrupt`` run is 409 with the reason.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from app.catalog import RunRow, new_id
from app.deps import RunDep, StateDep
from app.jobs import ForkFrom, JobError, RunSpec
from app.kinds import adapter, adapter_of
from app.recording import recording_file
from app.schemas import (
    AnyRunCreate,
    EventOut,
    EventsOut,
    ForkCreate,
    PanelsOut,
    RunConfigOut,
    RunOut,
)
from app.security import scrub_paths
from app.state import AppState
from vizloc.errors import ConfigError
from vizloc.run.checkpoint import checkpoint_steps
from vizloc.run.driver import ACTIVE_STATUSES, CheckpointPolicy
from vizloc.run.kinds import RunKind, config_view, fork_config, from_meta

router = APIRouter(prefix="/api/runs", tags=["runs"])

EXPORTS = {
    "trajectory.csv": "text/csv",
    "trajectory.tum": "text/plain",
    "metrics.json": "application/json",
    "report.html": "text/html",
}


def run_out(row: RunRow) -> RunOut:
    total = row["total"] or 0
    label, quality = adapter_of(row).headline(row)
    return RunOut.model_validate(
        {
            **row,
            "error": scrub_paths(row["error"]),  # a file name, never a server path
            "label": label,
            "quality": quality,
            "progress": row["steps"] / total if total else 0.0,
        }
    )


def _spec(
    state: AppState, rid: str, make_run: Callable[[], RunKind] | None, **fields: Any
) -> RunSpec:
    """The job spec of run ``rid`` with the server's checkpoint policy and run worker."""
    policy = CheckpointPolicy(state.settings.checkpoint_every, state.settings.checkpoint_min_s)
    worker = state.settings.run_worker
    return RunSpec(rid, state.run_dir(rid), make_run, checkpoints=policy, worker=worker, **fields)


@router.post("", status_code=202, response_model=RunOut, responses={404: {}, 409: {}, 422: {}})
def create_run(body: AnyRunCreate, state: StateDep) -> RunOut:
    """Start a run in the background: localize ``query_id`` against ``map_id`` (``kind``
    ``visual``, the default) or PF-SLAM over the log ``source_id`` (``kind`` ``slam``)."""
    kind = adapter(body.kind)
    rid = new_id("run")
    fields, make_run = kind.start(state, body, rid)
    row = state.catalog.add_run(
        id=rid, kind=kind.name, status="queued", path=str(state.run_dir(rid)), **fields
    )
    spec = _spec(state, rid, make_run, delay_s=body.delay_s, start_paused=body.start_paused)
    state.runner.submit_run(spec)
    return run_out(row)


def _fork_of(state: AppState, row: RunRow) -> ForkFrom | None:
    parent, step = row.get("parent_id"), row.get("fork_step")
    if parent is None or step is None:
        return None
    return ForkFrom(state.run_dir(parent), step, dict(row["config"]["params"]))


def resume_interrupted(state: AppState, row: RunRow) -> RunOut:
    """Start an interrupted run's job again from its last checkpoint (409 when it cannot).

    The run is rebuilt from its store's metadata (configuration, seed, inputs); a run stopped
    before its store was made starts again as it was asked for."""
    rid = row["id"]
    store = state.store(rid)  # raises CorruptRun (409) for a damaged folder
    make_run: Callable[[], RunKind] | None
    if store is not None:
        meta, worker = store.meta, state.settings.run_worker
        make_run = lambda: from_meta(meta, worker)  # noqa: E731
    elif row.get("sweep_id") is not None:  # killed before its folder was complete
        raise HTTPException(
            409, f"run {rid} is a trial of sweep {row['sweep_id']} that did not finish; "
            "start the sweep again for it",
        )  # fmt: skip
    elif row.get("parent_id") is None:
        make_run = adapter_of(row).resume(state, row)
    else:
        make_run = None  # a fork: made again from its parent
    delay_s = float(row["config"].get("delay_s", 0.0))
    spec = _spec(
        state, rid, make_run, delay_s=delay_s, resume=store is not None, fork=_fork_of(state, row)
    )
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
def get_run(row: RunDep) -> RunOut:
    return run_out(row)


@router.post("/{run_id}/fork", status_code=202, response_model=RunOut, responses={404: {}, 422: {}})
def fork_run(body: ForkCreate, state: StateDep, row: RunDep) -> RunOut:
    """Start a fork of the run at ``step``: the run's steps ``0 … step``, then ``params`` over
    its configuration, from its exact state after ``step`` (a fork with no ``params`` is the
    run again, byte for byte). What a fork cannot change is a 422 naming it."""
    store = state.store(row["id"])  # a corrupt run: 409 with the reason
    n = 0 if store is None else len(store)
    if store is None or body.step >= n:
        raise HTTPException(
            422, f"step: run {row['id']} has {n} stored steps, so it forks at 0 … {n - 1}"
        )
    if row["status"] in ACTIVE_STATUSES:  # its steps after the newest checkpoint may be redone
        saved = checkpoint_steps(store.path) or 0
        if body.step >= saved:
            raise HTTPException(
                409,
                f"step: run {row['id']} is {row['status']}; it forks at its checkpointed steps, "
                f"0 … {saved - 1}, until it ends",
            )
    try:
        fork_config(store.meta, body.params)
    except ConfigError as exc:
        raise HTTPException(422, f"params.{exc.field}: {exc.reason}") from None
    rid = new_id("run")
    kept = {k: row[k] for k in ("kind", "map_id", "query_id", "total", "truth", "seed")}
    out = state.catalog.add_run(
        id=rid,
        status="queued",
        path=str(state.run_dir(rid)),
        parent_id=row["id"],
        fork_step=body.step,
        name=body.name,
        config=body.model_dump(),
        **kept,
    )
    fork = ForkFrom(state.run_dir(row["id"]), body.step, dict(body.params))
    spec = _spec(state, rid, None, delay_s=body.delay_s, start_paused=body.start_paused, fork=fork)
    state.runner.submit_run(spec)
    return run_out(out)


@router.get("/{run_id}/config", response_model=RunConfigOut, responses={404: {}, 409: {}})
def get_config(state: StateDep, row: RunDep) -> RunConfigOut:
    """The run's whole configuration by dotted key (what a fork's ``params`` name) and the
    keys, or key prefixes, that a fork cannot change."""
    store = state.store(row["id"])
    if store is None:
        raise HTTPException(409, f"run {row['id']} has not started: no configuration yet")
    config, fixed = config_view(store.meta)
    return RunConfigOut(kind=row["kind"], config=config, fixed=fixed)


@router.get("/{run_id}/panels", response_model=PanelsOut, responses={404: {}})
def get_panels(row: RunDep) -> PanelsOut:
    """The run player's panels for this run's kind (the page builds itself from them)."""
    kind = adapter_of(row)
    return PanelsOut(kind=kind.name, panels=list(kind.panels))


@router.get("/{run_id}/events", response_model=EventsOut, responses={404: {}, 409: {}})
def get_events(state: StateDep, row: RunDep) -> EventsOut:
    """The run's automatic bookmarks over its stored steps (a running run's grow with it):
    where the filter localized, lost its fix and found it again, jumped, was kidnapped, where
    the error crossed the tolerance and where a SLAM loop closed."""
    store = state.store(row["id"])
    if store is None or len(store) == 0:
        return EventsOut(steps=0, events=[])
    n = len(store)
    events = adapter_of(row).events(store)
    return EventsOut(steps=n, events=[EventOut(**e.as_dict()) for e in events if e.step < n])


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
async def pause_run(state: StateDep, row: RunDep) -> RunOut:
    """Pause between two steps; the reply's ``steps`` is where it stopped."""
    return await _control(state, row["id"], "pause")


@router.post("/{run_id}/resume", response_model=RunOut, responses=_CONTROL_DOC)
async def resume_run(state: StateDep, row: RunDep) -> RunOut:
    """Resume a paused run; an ``interrupted`` one goes on from its last checkpoint."""
    if row["status"] == "interrupted" and state.runner.live(row["id"]) is None:
        return await run_in_threadpool(resume_interrupted, state, row)
    if row["status"] == "corrupt":
        raise HTTPException(409, f"run {row['id']} is corrupt: {row['error']}")
    return await _control(state, row["id"], "resume")


@router.post("/{run_id}/step", response_model=RunOut, responses=_CONTROL_DOC)
async def step_run(state: StateDep, row: RunDep) -> RunOut:
    """Advance a paused run by exactly one filter step."""
    return await _control(state, row["id"], "step")


@router.post("/{run_id}/cancel", response_model=RunOut, responses=_CONTROL_DOC)
async def cancel_run(state: StateDep, row: RunDep) -> RunOut:
    """Stop the run between steps (it becomes ``interrupted`` and keeps its steps); 409 for
    a run that is not queued, running or paused (nothing to stop)."""
    if not state.runner.cancel(row["id"]) and row["status"] not in ACTIVE_STATUSES:
        raise HTTPException(409, f"run {row['id']} is {row['status']}: nothing to cancel")
    return run_out(row)


def _export(state: Any, row: RunRow, name: str) -> FileResponse:
    path = state.run_dir(row["id"]) / name
    if not path.is_file():
        raise HTTPException(409, f"run {row['id']} is {row['status']}: no {name} yet")
    return FileResponse(path, media_type=EXPORTS[name], filename=f"{row['id']}-{name}")


_EXPORT_DOC: dict[int | str, dict[str, Any]] = {404: {}, 409: {"description": "not finished"}}


@router.get("/{run_id}/trajectory.csv", response_class=FileResponse, responses=_EXPORT_DOC)
def trajectory_csv(state: StateDep, row: RunDep) -> FileResponse:
    """The estimate per step (see vizloc.route.run)."""
    return _export(state, row, "trajectory.csv")


@router.get("/{run_id}/trajectory.tum", response_class=FileResponse, responses=_EXPORT_DOC)
def trajectory_tum(state: StateDep, row: RunDep) -> FileResponse:
    """TUM rows ``t x y z qx qy qz qw`` (evo reads it)."""
    return _export(state, row, "trajectory.tum")


@router.get("/{run_id}/metrics.json", response_class=FileResponse, responses=_EXPORT_DOC)
def metrics_json(state: StateDep, row: RunDep) -> FileResponse:
    return _export(state, row, "metrics.json")


@router.get(
    "/{run_id}/recording.viser",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/octet-stream": {}}},
        404: {},
        409: {"description": "the run is still computing, or the 3-D view is disabled"},
    },
)
def recording(state: StateDep, row: RunDep) -> FileResponse:
    """A ``.viser`` recording of the run for viser's offline player (``?playbackPath=``).

    Made on first request after the run ended (a private viser server replays the steps),
    then cached in the run folder. viser's client plays it from ``/viser/?playbackPath=`` on
    this origin, so it needs no CORS header (another origin may not read it).
    """
    path = recording_file(state, row)
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"{row['id']}.viser",
    )
