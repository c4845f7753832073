"""``/api/sweeps``: many runs from one spec on the sweep engine, followed live, cancelled.

``POST /api/sweeps`` takes the spec of ``vizloc sweep`` as TOML text (any content type but
JSON) or as a JSON object, with each case's inputs named by the dashboard's ids or by dataset
paths (:mod:`app.sweep_plan`); ``?name=`` labels it. The whole spec is checked before anything
is made: a bad one is a 422 naming the key. Its trials are ordinary runs of the catalogue
(``GET /api/runs/{id}``, the run player, the compare view), computed in the background
(:mod:`app.sweeps`). ``GET /api/sweeps/{id}`` gives the counts and every trial: status, steps,
metrics, the step of its largest error.
"""

from __future__ import annotations

import json
import tomllib
from collections import Counter
from dataclasses import asdict
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request
from fastapi.concurrency import run_in_threadpool

from app.catalog import new_id
from app.deps import StateDep, not_found
from app.schemas import SweepOut, SweepTrialOut
from app.security import scrub_paths
from app.state import AppState
from app.sweep_plan import check_spec, make_plan
from app.sweeps import SweepRunner, scalar_metrics

router = APIRouter(prefix="/api/sweeps", tags=["sweeps"])

MAX_SPEC_BYTES = 1 << 20


async def get_sweeps(request: Request) -> SweepRunner:
    runner: SweepRunner = request.app.state.vizloc_sweeps
    return runner


SweepsDep = Annotated[SweepRunner, Depends(get_sweeps)]


def _spec_table(body: bytes, content_type: str) -> Any:
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise HTTPException(422, "spec: not UTF-8 text") from None
    if content_type.split(";")[0].strip() == "application/json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise HTTPException(422, f"spec: not JSON (line {exc.lineno}: {exc.msg})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise HTTPException(422, f"spec: not TOML ({exc})") from None


def sweep_out(state: AppState, row: dict[str, Any], trials: bool) -> SweepOut:
    runs = state.catalog.sweep_runs(row["id"])
    counts = Counter(r["status"] for r in runs)
    spec = row["spec"]
    metrics: set[str] = set()
    out_trials = []
    for r in runs:
        m = scalar_metrics(r["metrics"])
        metrics.update(m)
        c = r["config"]
        out_trials.append(
            SweepTrialOut(
                run_id=r["id"], trial=r["trial"], case=c["case"], seed=r["seed"],
                params=c["params"], status=r["status"], steps=r["steps"], total=r["total"],
                metrics=m, worst_step=c.get("worst_step"), error=scrub_paths(r["error"]),
            )
        )  # fmt: skip
    return SweepOut(
        **{k: row[k] for k in ("id", "name", "status", "total", "created_at", "updated_at")},
        error=scrub_paths(row["error"]), finished_at=row["finished_at"],
        done=counts["done"], failed=counts["failed"], running=counts["running"],
        queued=counts["queued"], keys=spec["keys"], cases=spec["cases"], seeds=spec["seeds"],
        goal=spec["goal"], metrics=sorted(metrics), trials=out_trials if trials else None,
    )  # fmt: skip


def _create(state: AppState, sweeps: SweepRunner, raw: Any, name: str | None) -> dict[str, Any]:
    spec, refs = check_spec(state, raw)  # 422 naming the key; nothing made yet
    sid = new_id("sweep")
    planned, rows, maps = make_plan(state, spec, refs, sid)
    saved = {
        "keys": spec.keys, "cases": [c.name for c in spec.cases], "seeds": spec.seeds,
        "goal": None if spec.goal is None else asdict(spec.goal),
        "request": json.loads(json.dumps(raw, default=str)),  # a TOML date as its text
    }  # fmt: skip
    row = state.catalog.add_sweep(
        rows, id=sid, name=name, status="queued", spec=saved, total=len(rows)
    )
    sweeps.submit(sid, spec, planned, maps)
    return row


_SPEC_BODY = {
    "requestBody": {
        "required": True,
        "description": "the spec of `vizloc sweep` (docs/api.md#sweeps)",
        "content": {
            "application/toml": {"schema": {"type": "string"}},
            "application/json": {"schema": {"type": "object"}},
        },
    }
}


@router.post(
    "",
    status_code=202,
    response_model=SweepOut,
    responses={413: {"description": "a spec over 1 MiB"}, 422: {}},
    openapi_extra=_SPEC_BODY,
)
async def create_sweep(
    request: Request,
    state: StateDep,
    sweeps: SweepsDep,
    name: Annotated[str | None, Query(max_length=200)] = None,
) -> SweepOut:
    """Start a sweep: the spec of ``vizloc sweep`` (TOML text, or a JSON object with
    ``Content-Type: application/json``), inputs by id or dataset path (see docs/api.md)."""
    body = b""
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_SPEC_BYTES:
            raise HTTPException(413, f"spec: over {MAX_SPEC_BYTES >> 10} KiB")
    raw = _spec_table(body, request.headers.get("content-type", ""))
    row = await run_in_threadpool(_create, state, sweeps, raw, name)
    return await run_in_threadpool(sweep_out, state, row, True)


@router.get("", response_model=list[SweepOut])
def list_sweeps(state: StateDep) -> list[SweepOut]:
    return [sweep_out(state, r, False) for r in state.catalog.list_sweeps()]


def _row(state: AppState, sweep_id: str) -> dict[str, Any]:
    row = state.catalog.get_sweep(sweep_id)
    if row is None:
        raise not_found("sweep", sweep_id)
    return row


@router.get("/{sweep_id}", response_model=SweepOut, responses={404: {}})
def get_sweep(state: StateDep, sweep_id: Annotated[str, Path()]) -> SweepOut:
    """The sweep's counts and every trial (status, steps, metrics, worst step)."""
    return sweep_out(state, _row(state, sweep_id), True)


@router.post("/{sweep_id}/cancel", response_model=SweepOut, responses={404: {}, 409: {}})
def cancel_sweep(state: StateDep, sweeps: SweepsDep, sweep_id: Annotated[str, Path()]) -> SweepOut:
    """Stop the sweep: trials in flight are killed, the rest not started (they become
    ``interrupted``); 409 for a sweep that has ended."""
    row = _row(state, sweep_id)
    if not sweeps.cancel(sweep_id):
        raise HTTPException(409, f"sweep {sweep_id} is {row['status']}: nothing to cancel")
    return sweep_out(state, row, True)
