"""``/api/views``: one 3-D view per browser tab (:mod:`app.scene_views`).

A page makes a view (``POST /api/views``), embeds viser's client from the view's ``viewer``
URL (``/viser/views/<id>/``), and tells the view what to show as its cursor moves: a run's
step (``PUT …/run``) or several runs compared at one input (``PUT …/compare``). Its camera
mode (``PUT …/camera``) and viser's own panel (``PUT …/panels``) are the view's too. What one
view shows never changes another's. ``GET /api/views/{id}`` says what the view's viser client
has: what it shows, whether its client is connected, its camera, the legend of its layers.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Response
from fastapi.concurrency import run_in_threadpool

from app.deps import StateDep, comparable_runs, not_found
from app.kinds import adapter_of
from app.scene import Viewport
from app.scene_compare import show_compare
from app.scene_views import View, ViewRegistry
from app.schemas import ViewCameraIn, ViewCompareIn, ViewCreate, ViewPanelsIn, ViewRunIn
from app.state import AppState
from vizloc.run.kinds import track_of

router = APIRouter(prefix="/api/views", tags=["views"])
Responses = dict[int | str, dict[str, Any]]
_NO_VIEWS: Responses = {409: {"description": "the 3-D view is disabled"}}
_VIEW: Responses = {
    404: {"description": "no such view (evicted, deleted or never made)"},
    **_NO_VIEWS,
}
ViewId = Annotated[str, Path(max_length=64, description="a view's id (POST /api/views)")]


def _registry(state: AppState) -> ViewRegistry:
    if state.presenter is None:
        raise HTTPException(409, "the 3-D view is disabled (VIZLOC_VISER=false)")
    return state.presenter.views


def _view(state: AppState, view_id: str) -> View:
    view = _registry(state).get(view_id)
    if view is None:
        raise not_found("view", view_id)
    return view


@router.post("", status_code=201, responses=_NO_VIEWS)
def create_view(state: StateDep, body: ViewCreate | None = None) -> dict[str, Any]:
    """A new view; embed its ``viewer`` URL. Beyond the bound the least recently used view
    with no client connected is evicted (or, if every view has one, the least recently used)."""
    body = body or ViewCreate()
    return _registry(state).create(camera=body.camera, panels=body.panels).describe()


@router.get("", responses=_NO_VIEWS)
def list_views(state: StateDep) -> dict[str, Any]:
    """Every view, the bound and how many were evicted."""
    reg = _registry(state)
    views = [v.describe() for v in reg.all()]
    return {"views": views, "max_views": reg.max_views, "evicted": reg.evicted}


@router.get("/{view_id}", responses=_VIEW)
def get_view(state: StateDep, view_id: ViewId) -> dict[str, Any]:
    """What the view's viser client has: what it shows, its client, camera and legend."""
    return _view(state, view_id).describe()


@router.delete("/{view_id}", status_code=204, responses=_VIEW)
def delete_view(state: StateDep, view_id: ViewId) -> Response:
    """Forget the view (a closing page says so; otherwise eviction does it)."""
    if not _registry(state).remove(view_id):
        raise not_found("view", view_id)
    return Response(status_code=204)


@router.put(
    "/{view_id}/run", responses={**_VIEW, 404: {"description": "no such view, run or step"}}
)
async def show_run(state: StateDep, view_id: ViewId, body: ViewRunIn) -> dict[str, Any]:
    """Show step ``step`` of run ``run_id`` in this view only."""
    view = _view(state, view_id)
    run = state.run_info(body.run_id)
    if run is None:
        raise not_found("run", body.run_id)
    store = state.store(body.run_id)
    n = 0 if store is None else len(store)
    if store is None or body.step >= n:
        raise HTTPException(404, f"step {body.step} of run {body.run_id} does not exist ({n})")
    adapter, k = adapter_of(run), body.step

    def draw(viewport: Viewport) -> Any:
        return adapter.show(viewport, state, run, store, k)

    what = {"kind": run["kind"], "run_id": run["id"], "runs": None, "input": None}
    await run_in_threadpool(_registry(state).show, view, draw, what)
    return view.describe()


@router.put("/{view_id}/compare", responses={**_VIEW, 409: {}, 422: {}})
async def show_compare_runs(
    state: StateDep, view_id: ViewId, body: ViewCompareIn
) -> dict[str, Any]:
    """Show the runs ``runs`` of one input, a colour each (the colours of
    ``GET /api/compare``), at input ``input`` (query frame, scan index)."""
    view = _view(state, view_id)
    if len(set(body.runs)) != len(body.runs):
        raise HTTPException(422, "runs: distinct run ids")
    rows = await run_in_threadpool(comparable_runs, state, list(body.runs))
    stores = []
    for row in rows:
        store = state.store(row["id"])
        if store is None or len(store) == 0:
            raise HTTPException(409, f"run {row['id']} has no steps yet")
        stores.append(store)
    key = "compare:" + ",".join(f"{r['id']}@{len(s)}" for r, s in zip(rows, stores, strict=True))
    names = [str(r.get("name") or r["id"]) for r in rows]
    tracks: list[Any] = []  # read once per comparison, on its first draw

    def draw(viewport: Viewport) -> Any:
        if viewport.key != key and not tracks:
            tracks.extend(track_of(s) for s in stores)
        return show_compare(viewport, key, tracks, names, stores[0], body.input)

    what = {"kind": rows[0]["kind"], "run_id": None, "runs": list(body.runs), "input": body.input}
    await run_in_threadpool(_registry(state).show, view, draw, what)
    return view.describe()


@router.put("/{view_id}/camera", responses=_VIEW)
async def set_camera(state: StateDep, view_id: ViewId, body: ViewCameraIn) -> dict[str, Any]:
    """The view's camera: ``follow`` (behind and above the estimate), ``north`` (over the
    estimate, north up), ``route`` (the whole run framed) or ``free`` (the user's)."""
    view = _view(state, view_id)
    await run_in_threadpool(_registry(state).set_camera, view, body.mode)
    return view.describe()


@router.put("/{view_id}/panels", responses=_VIEW)
async def set_panels(state: StateDep, view_id: ViewId, body: ViewPanelsIn) -> dict[str, Any]:
    """Show or minimise viser's own panel (connection, scene tree, Save Canvas) in this view."""
    view = _view(state, view_id)
    await run_in_threadpool(_registry(state).set_panels, view, body.shown)
    return view.describe()
