"""FastAPI dependencies: the shared :class:`~app.state.AppState` and 404 lookups.

FastAPI runs a plain ``def`` dependency in its thread pool: two thread hops per step request
(with the GIL taken back and forth each time) were a third of its cost. :func:`get_state` and
:func:`get_run_row` are ``async``; the run lookup reads SQLite (and may wait for a job's
lock) only in the pool, when the row of a finished run is not already in memory.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, Request, WebSocket
from starlette.concurrency import run_in_threadpool

from app.catalog import MapRow, RunRow, SourceRow
from app.state import AppState
from vizloc.errors import ConfigError


async def get_state(request: Request) -> AppState:
    state: AppState = request.app.state.vizloc
    return state


def ws_state(websocket: WebSocket) -> AppState:
    state: AppState = websocket.app.state.vizloc
    return state


StateDep = Annotated[AppState, Depends(get_state)]


def validated(cfg: Any) -> Any:
    """``cfg`` after its ``validate()``; a :class:`ConfigError` becomes 422 naming the field."""
    try:
        cfg.validate()
    except ConfigError as exc:
        raise HTTPException(422, str(exc)) from None
    return cfg


def not_found(kind: str, id_: str) -> HTTPException:
    return HTTPException(status_code=404, detail=f"{kind} {id_!r} not found")


def get_source_row(state: StateDep, source_id: Annotated[str, Path()]) -> SourceRow:
    row = state.catalog.get_source(source_id)
    if row is None:
        raise not_found("source", source_id)
    return row


def get_map_row(state: StateDep, map_id: Annotated[str, Path()]) -> MapRow:
    row = state.catalog.get_map(map_id)
    if row is None:
        raise not_found("map", map_id)
    return row


async def get_run_row(state: StateDep, run_id: Annotated[str, Path()]) -> RunRow:
    row = state.final_run_row(run_id)
    if row is None:
        row = await run_in_threadpool(state.run_info, run_id)
    if row is None:
        raise not_found("run", run_id)
    return row


def comparable_runs(state: AppState, ids: list[str]) -> list[RunRow]:
    """The rows of runs ``ids`` that can be compared: 404 for an unknown one, 422 unless they
    are of one kind over one input (the same query drive, the same laser log)."""
    rows = []
    for rid in ids:
        row = state.run_info(rid)
        if row is None:
            raise not_found("run", rid)
        rows.append(row)
    kinds = {r["kind"] for r in rows}
    inputs = {r["query_id"] for r in rows}
    if len(kinds) > 1 or len(inputs) > 1:
        raise HTTPException(
            422, "runs: only runs of one kind over one input can be compared "
            f"(kinds {sorted(kinds)}, inputs {sorted(inputs)})",
        )  # fmt: skip
    return rows


SourceDep = Annotated[SourceRow, Depends(get_source_row)]
MapDep = Annotated[MapRow, Depends(get_map_row)]
RunDep = Annotated[RunRow, Depends(get_run_row)]
