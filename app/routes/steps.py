"""``/api/runs/{id}/steps/...``, ``/series`` and ``WS /live``: reading a run's recorded steps.

Every read is a read from the run's RunStore (never a recomputation). What a step looks like
is the run kind's (:mod:`app.kinds`): its JSON, its particle table (``particles.bin``: rows of
little-endian float32, the columns named in the ``X-Columns`` header), its series and its live
summary. The routes that exist for one kind only live with its adapter.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response, WebSocket, WebSocketDisconnect

from app.catalog import RunRow
from app.deps import RunDep, StateDep, ws_state
from app.kinds import adapter_of
from app.schemas import SlamStepOut, StepOut
from app.state import AppState
from vizloc.errors import VizlocError
from vizloc.run.driver import FINAL_STATUSES
from vizloc.run.store import Record, RunStore, StoreCorrupt

router = APIRouter(prefix="/api/runs", tags=["steps"])

_POLL_S = 0.05


def _record(
    state: AppState, row: RunRow, k: int, fields: tuple[str, ...] | None = None
) -> tuple[RunStore, Record]:
    store = state.store(row["id"])
    n = 0 if store is None else len(store)
    if store is None or not 0 <= k < n:
        raise HTTPException(404, f"step {k} of run {row['id']} does not exist ({n} steps)")
    return store, state.read_step(row["id"], store, k, fields)


@router.get("/{run_id}/steps/{k}", response_model=StepOut | SlamStepOut, responses={404: {}})
async def get_step(
    state: StateDep,
    row: RunDep,
    k: int,
    particles: Annotated[bool, Query(description="include the particles as lists")] = True,
) -> Response:
    """Everything of step ``k``: a visual run's estimate, spread, ESS, flags, top matches,
    truth and particles (:class:`StepOut`); a SLAM run's pose, dead reckoning, truth, ESS and
    grid frame (:class:`SlamStepOut`)."""
    kind = adapter_of(row)
    store, rec = _record(state, row, k, kind.step_fields)
    body = kind.step_response(state, row, store, k, rec, particles)
    return Response(body, media_type="application/json")


@router.get(
    "/{run_id}/steps/{k}/particles.bin",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}, 404: {}},
)
async def get_particles(state: StateDep, row: RunDep, k: int) -> Response:
    """Particles of step ``k``: float32 LE rows, ``X-Particles`` of them, columns named by
    ``X-Columns`` (visual ``s_m,v_mps,log_w``; SLAM ``x_m,y_m,yaw_rad,log_w``)."""
    _, rec = _record(state, row, k)
    table, columns = adapter_of(row).particles_table(rec)
    return Response(
        table.tobytes(),
        media_type="application/octet-stream",
        headers={"X-Particles": str(table.shape[0]), "X-Columns": columns},
    )


@router.get("/{run_id}/series", responses={404: {}})
def get_series(state: StateDep, row: RunDep) -> dict[str, Any]:
    """Per-step scalars for the charts (NaN → null): a visual run's error, spread, ESS,
    estimate and truth; a SLAM run's ``ess``, ``resampled``, ``score``, ``error_m`` and the
    trajectories ``slam``, ``dr`` (dead reckoning) and ``truth`` as ``[x_m, y_m]`` rows."""
    store = state.store(row["id"])
    try:
        return adapter_of(row).series(state, row, store)
    except StoreCorrupt as exc:
        raise state.corrupt(row["id"], exc) from None


@router.websocket("/{run_id}/live")
async def live(websocket: WebSocket, run_id: str, start: int = 0) -> None:
    """Each new step (``{"type": "step", ...}``) and status change (``"status"``) of a run.

    Steps from ``?start=`` on are sent first; the socket closes after the run ends (code 1000)
    or at once with code 4404 for an unknown run.
    """
    state = ws_state(websocket)
    first = state.catalog.get_run(run_id)
    if first is None:
        await websocket.close(code=4404, reason="run not found")
        return
    kind = adapter_of(first)
    await websocket.accept()
    sent = max(0, start)
    last: tuple[Any, ...] = ()
    try:
        while True:
            info = state.run_info(run_id)
            if info is None:
                break
            store = state.store(run_id)
            n = 0 if store is None else len(store)
            while store is not None and sent < n:
                rec = store.read(sent, fields=kind.summary_fields)
                await websocket.send_json(kind.summary(sent, rec))
                sent += 1
            key = (info["status"], info["steps"], info["total"])
            if key != last:
                last = key
                await websocket.send_json(
                    {
                        "type": "status",
                        "status": info["status"],
                        "steps": info["steps"],
                        "total": info["total"],
                        "error": info["error"],
                    }
                )
            if info["status"] in FINAL_STATUSES and sent >= n:
                break
            await asyncio.sleep(_POLL_S)
        await websocket.close()
    except WebSocketDisconnect:
        return
    except VizlocError as exc:  # after accept, an HTTP error reply is no longer possible
        await websocket.close(code=1011, reason=str(exc)[:120])
