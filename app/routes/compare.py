"""``GET /api/compare?runs=a,b[,c…]``: runs of the same input on one timeline.

The runs must be of one kind and one input (the same query drive, the same laser log), e.g. a
fork and its parent. The reply holds each run's row fields, metrics and the parameters in
which the runs differ; per run the aligned series (the input index of each step, the estimate
in the truth's unit, the error, the localized flag); and, for every run after the first, its
divergence from the first (:func:`vizloc.run.compare.divergence`): the first input where the
estimates part by more than the tolerance, and the stretches where only one is within it.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from fastapi.concurrency import run_in_threadpool

from app.deps import StateDep, comparable_runs
from app.scene_compare import run_color
from app.state import AppState
from vizloc.configs import flat
from vizloc.run.compare import differing, divergence
from vizloc.run.kinds import kind_module, track_of

router = APIRouter(prefix="/api", tags=["compare"])
MAX_RUNS = 8


def _finite(values: Any) -> list[float | None]:
    return [None if not math.isfinite(v) else round(float(v), 6) for v in values]


def compare_runs(state: AppState, ids: list[str]) -> dict[str, Any]:
    rows = comparable_runs(state, ids)
    tracks, configs = [], []
    out_runs: list[dict[str, Any]] = []
    for row in rows:
        store = state.store(row["id"])
        if store is None or len(store) == 0:
            raise HTTPException(409, f"run {row['id']} has no steps yet")
        tracks.append(track_of(store))
        configs.append(flat(kind_module(row["kind"]).config_of(store.meta)))
        metrics_path = state.run_dir(row["id"]) / "metrics.json"
        metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
        out_runs.append(
            {
                "id": row["id"],
                "name": row.get("name"),
                "kind": row["kind"],
                "status": row["status"],
                "steps": len(store),
                "parent_id": row.get("parent_id"),
                "fork_step": row.get("fork_step"),
                "seed": row["seed"],
                "metrics": metrics,
                "color": run_color(len(out_runs)),  # the run's colour in 2-D and in 3-D
            }
        )
    keys = differing(configs)
    for run, cfg in zip(out_runs, configs, strict=True):
        run["params"] = {k: cfg.get(k) for k in keys}
    series = {
        row["id"]: {
            "align": t.align.tolist(),
            "position": [_finite(col) for col in t.position.T],
            "error": _finite(t.error),
            "localized": t.localized.tolist(),
            "ess": _finite(t.ess),
            "xy_m": [_finite(t.xy_m[:, 0]), _finite(t.xy_m[:, 1])],
            "truth_xy_m": [_finite(t.truth_xy_m[:, 0]), _finite(t.truth_xy_m[:, 1])],
        }
        for row, t in zip(rows, tracks, strict=True)
    }
    first = tracks[0]
    route = None if first.route_xy_m is None else [_finite(c) for c in first.route_xy_m.T]
    return {
        "route_xy_m": route,
        "runs": out_runs,
        "differing": keys,
        "tolerance": first.tolerance,
        "unit": first.unit,
        "series": series,
        "divergence": [
            {"a": rows[0]["id"], "b": row["id"], **divergence(first, t)}
            for row, t in zip(rows[1:], tracks[1:], strict=True)
        ],
    }


@router.get("/compare", responses={404: {}, 409: {}, 422: {}})
async def get_compare(
    state: StateDep,
    runs: Annotated[str, Query(description="run ids, comma-separated (2 to 8)")],
) -> dict[str, Any]:
    """Runs of the same input on one timeline (see the module docstring)."""
    ids = [r.strip() for r in runs.split(",") if r.strip()]
    if not 1 <= len(ids) <= MAX_RUNS or len(set(ids)) != len(ids):
        raise HTTPException(422, f"runs: 1 to {MAX_RUNS} distinct run ids, comma-separated")
    return await run_in_threadpool(compare_runs, state, ids)
