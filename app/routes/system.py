"""``/api/config`` (what the pages need to know, e.g. the viser port) and ``/api/scene``."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool

from app.deps import StateDep, not_found
from app.kinds import adapter_of
from app.schemas import ConfigOut, SceneIn
from vizloc.run.driver import ACTIVE_STATUSES, FINAL_STATUSES

router = APIRouter(prefix="/api", tags=["system"])


@router.get("/config", response_model=ConfigOut)
def get_config(state: StateDep) -> ConfigOut:
    """The viser port (viser moves to the next free port silently), the data folder and the
    run statuses (active: computing or about to; final: no more steps)."""
    port = None if state.presenter is None else state.presenter.port
    return ConfigOut(
        viser_port=port,
        data_dir=str(state.data_dir),
        active_statuses=list(ACTIVE_STATUSES),
        final_statuses=list(FINAL_STATUSES),
    )


@router.put("/scene", responses={404: {}, 409: {"description": "no 3-D view"}})
async def put_scene(body: SceneIn, state: StateDep) -> dict[str, object]:
    """Show step ``step`` of run ``run_id`` in the 3-D view (every viewer sees it)."""
    presenter = state.presenter
    if presenter is None:
        raise HTTPException(409, "the 3-D view is disabled (VIZLOC_VISER=false)")
    run = state.run_info(body.run_id)
    if run is None:
        raise not_found("run", body.run_id)
    store = state.store(body.run_id)
    n = 0 if store is None else len(store)
    if store is None or body.step >= n:
        raise HTTPException(404, f"step {body.step} of run {body.run_id} does not exist ({n})")
    shown = await run_in_threadpool(adapter_of(run).show, presenter, state, run, store, body.step)
    return {"run_id": shown.run_id, "step": shown.step, "n_particles": shown.n_particles}


@router.get("/scene")
def get_scene(state: StateDep) -> dict[str, object]:
    if state.presenter is None:
        return {"run_id": None, "step": None, "n_particles": 0}
    shown = state.presenter.shown()
    return {"run_id": shown.run_id, "step": shown.step, "n_particles": shown.n_particles}
