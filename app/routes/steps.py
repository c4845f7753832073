"""``/api/runs/{id}/steps/...``, ``/series`` and ``WS /live``: reading a run's recorded steps.

Every read is a read from the run's RunStore (never a recomputation). ``particles.bin`` is the
compact form of the particles: little-endian float32 rows ``(s_m, v_mps, log_w)``, shape (N, 3)
(a SLAM run: ``(x_m, y_m, yaw_rad, log_w)``, (N, 4); its own routes are in app.routes.slam).
"""

from __future__ import annotations

import asyncio
import json
import math
from typing import Annotated, Any

import numpy as np
import orjson
from fastapi import APIRouter, HTTPException, Query, Response, WebSocket, WebSocketDisconnect

from app.catalog import FINAL_RUN
from app.deps import RunRow, StateDep, ws_state
from app.routes.slam import slam_particles_table, slam_series, slam_step_json, slam_summary
from app.routes.sources import jpeg_of_frame
from app.schemas import SlamStepOut, StepOut
from app.state import AppState
from vizloc.errors import VizlocError
from vizloc.keyframes import KeyframeMap
from vizloc.metrics import read_series
from vizloc.store import Record, RunStore, StoreCorrupt

router = APIRouter(prefix="/api/runs", tags=["steps"])

FINAL = FINAL_RUN
_POLL_S = 0.05


def _record(
    state: AppState, row: dict[str, Any], k: int, fields: tuple[str, ...] | None = None
) -> tuple[RunStore, Record]:
    store = state.store(row["id"])
    n = 0 if store is None else len(store)
    if store is None or not 0 <= k < n:
        raise HTTPException(404, f"step {k} of run {row['id']} does not exist ({n} steps)")
    try:
        return store, store.read(k, fields)
    except StoreCorrupt as exc:  # a record's checksum is wrong: the run is reported corrupt
        raise state.corrupt(row["id"], exc) from None


_SLAM_STEP_FIELDS = ("particles", "log_w", "best_pose", "dead_reckoning", "scan_ranges_m")


def _opt(value: Any) -> float | None:
    return None if value is None else float(value)


def particle_lists(rec: Record) -> dict[str, list[float]]:
    """The particles of a step record as ``s_m``, ``v_mps``, ``log_w`` lists (N,)."""
    p = rec["particles"]
    return {
        "s_m": p[:, 0].tolist(),
        "v_mps": p[:, 1].tolist(),
        "log_w": rec["log_weights"].tolist(),
    }


def step_json(state: AppState, row: dict[str, Any], rec: Record) -> dict[str, Any]:
    """The API form of one step record, without the particles (see :func:`step_body`)."""
    store = state.store(row["id"])
    unit = None if store is None else store.meta.get("error_unit")
    return step_body(rec, state.kmap(row["map_id"]), unit)


def step_body(rec: Record, km: KeyframeMap, error_unit: str | None) -> dict[str, Any]:
    """What ``StepOut(...).model_dump()`` gives for ``rec`` (``particles`` None), built directly.

    The step route is the dashboard's hottest (every scrubbing client, ~150 requests/s under
    load); validating a :class:`StepOut` with its :class:`Match` list per request is work the
    record does not need: its fields have the types below (the same coercions pydantic makes,
    in the model's field order; ``tests/test_step_json.py`` compares both on a real run).
    ``StepOut`` stays the route's documented ``response_model``.
    """
    top = [
        {
            "keyframe": int(i),
            "score": float(sc),
            "s_m": float(km.s_m[i]),
            "frame_index": int(km.frame_index[i]),
        }
        for i, sc in zip(rec["top_idx"].tolist(), rec["top_scores"].tolist(), strict=True)
    ]
    truth_s = _opt(rec.get("truth_s_m"))
    truth_xy = None if truth_s is None else km.point_at(np.array([truth_s]))[0].tolist()
    return {
        "step": int(rec["step"]),
        "frame_index": int(rec["frame_index"]),
        "t_s": float(rec["t_s"]),
        "estimate_s_m": float(rec["estimate_s_m"]),
        "estimate_xy_m": [float(v) for v in rec["estimate_xy_m"]],
        "estimate_yaw_rad": float(rec["estimate_yaw_rad"]),
        "estimate_frame": float(rec["estimate_frame"]),
        "spread_m": float(rec["spread_m"]),
        "ess": float(rec["ess"]),
        "resampled": bool(rec["resampled"]),
        "injected": int(rec["injected"]),
        "converged": bool(rec["converged"]),
        "localization": str(rec.get("localization") or "searching"),
        "outside_map": bool(rec.get("outside_map", False)),
        "truth_s_m": truth_s,
        "truth_frame": _opt(rec.get("truth_frame")),
        "truth_xy_m": truth_xy,
        "error": _opt(rec.get("error")),
        "error_unit": error_unit,
        "n_particles": int(rec["particles"].shape[0]),
        "top": top,
        "particles": None,
    }


@router.get("/{run_id}/steps/{k}", response_model=StepOut | SlamStepOut, responses={404: {}})
async def get_step(
    state: StateDep,
    row: RunRow,
    k: int,
    particles: Annotated[bool, Query(description="include the particles as lists")] = True,
) -> Response:
    """Everything of step ``k``: estimate, spread, ESS, flags, top matches, truth, particles.

    A SLAM run's step is a :class:`SlamStepOut` (pose, dead reckoning, truth, ESS, grid frame).
    """
    slam = row["kind"] == "slam"
    store, rec = _record(state, row, k, _SLAM_STEP_FIELDS if slam else None)
    if slam:
        body_slam = slam_step_json(store, k, rec, particles)
        return Response(json.dumps(body_slam), media_type="application/json")
    body = step_json(state, row, rec)
    return Response(step_bytes(body, rec if particles else None), media_type="application/json")


def step_bytes(body: dict[str, Any], rec: Record | None) -> bytes:
    """``body`` (+ the particles of ``rec``) as JSON bytes; the particles are not validated again.

    orjson writes the (N,) float64 arrays in C (0.4 ms for 2,000 particles against 10 ms for
    ``json.dumps`` of their lists — the step route's cost, and GIL time taken from the filter
    jobs under load, see bench/load.py); the text is the same as ``json.dumps`` would write.
    Non-finite values (which orjson would write as ``null``) take the ``json.dumps`` path.
    """
    if rec is None:
        return orjson.dumps({**body, "particles": None})
    p = rec["particles"]
    arrays = {
        "s_m": np.ascontiguousarray(p[:, 0], dtype=np.float64),
        "v_mps": np.ascontiguousarray(p[:, 1], dtype=np.float64),
        "log_w": np.ascontiguousarray(rec["log_weights"], dtype=np.float64),
    }
    if not all(np.isfinite(a).all() for a in arrays.values()):
        return json.dumps({**body, "particles": particle_lists(rec)}).encode()
    return orjson.dumps({**body, "particles": arrays}, option=orjson.OPT_SERIALIZE_NUMPY)


@router.get(
    "/{run_id}/steps/{k}/particles.bin",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}, 404: {}},
)
async def get_particles(state: StateDep, row: RunRow, k: int) -> Response:
    """Particles of step ``k``: float32 LE rows ``(s_m, v_mps, log_w)``; header X-Particles.

    A SLAM run: rows ``(x_m, y_m, yaw_rad, log_w)`` (header ``X-Columns`` names them).
    """
    _, rec = _record(state, row, k)
    if row["kind"] == "slam":
        t = slam_particles_table(rec)
        return Response(
            t.tobytes(),
            media_type="application/octet-stream",
            headers={"X-Particles": str(t.shape[0]), "X-Columns": "x_m,y_m,yaw_rad,log_w"},
        )
    p = rec["particles"]
    table = np.empty((p.shape[0], 3), dtype="<f4")
    table[:, :2] = p
    table[:, 2] = rec["log_weights"]
    return Response(
        table.tobytes(),
        media_type="application/octet-stream",
        headers={"X-Particles": str(p.shape[0]), "X-Columns": "s_m,v_mps,log_w"},
    )


_VISUAL_ONLY: dict[int | str, dict[str, Any]] = {
    409: {"description": "a SLAM run (no map, no frames)"}
}


def _visual(row: dict[str, Any]) -> None:
    if row["kind"] == "slam":
        raise HTTPException(409, f"run {row['id']} is a SLAM run: no key-frame map or frames")


@router.get("/{run_id}/steps/{k}/scores", responses={404: {}, **_VISUAL_ONLY})
async def get_scores(state: StateDep, row: RunRow, k: int) -> dict[str, Any]:
    """K(t) of step ``k`` over the map: the scored key frames, their arc length and score."""
    _visual(row)
    _, rec = _record(state, row, k)
    km = state.kmap(row["map_id"])
    idx = rec["scored_idx"]
    return {
        "step": rec["step"],
        "n_keyframes": km.size,
        "keyframe_s_m": km.s_m.tolist(),
        "scored_idx": idx.tolist(),
        "scores": rec["scores"].tolist(),
        "truth_s_m": _opt(rec.get("truth_s_m")),
        "estimate_s_m": float(rec["estimate_s_m"]),
    }


@router.get(
    "/{run_id}/steps/{k}/frame.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, 404: {}, **_VISUAL_ONLY},
)
def get_frame(
    state: StateDep,
    row: RunRow,
    k: int,
    width: Annotated[int | None, Query(ge=8, le=4096)] = None,
    edges: Annotated[bool, Query(description="overlay the Canny edges in cyan")] = False,
) -> Response:
    """The query frame of step ``k`` as JPEG."""
    _visual(row)
    _, rec = _record(state, row, k)
    src = state.catalog.get_source(row["query_id"])
    if src is None:
        raise HTTPException(404, f"query source {row['query_id']} was deleted")
    data = jpeg_of_frame(state, src, int(rec["frame_index"]), width, edges)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


def _finite(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else float(v) for v in a.tolist()]


@router.get("/{run_id}/series", responses={404: {}})
def get_series(state: StateDep, row: RunRow) -> dict[str, Any]:
    """Per-step scalars for the charts (NaN → null): error, spread, ESS, estimate, truth…

    A SLAM run: ``ess``, ``resampled``, ``score``, ``error_m`` and the trajectories ``slam``,
    ``dr`` (dead reckoning) and ``truth`` as ``[x_m, y_m]`` rows (null where unknown).
    """
    store = state.store(row["id"])
    if store is None:
        return {"steps": 0, "error_unit": None, "kind": row["kind"]}
    try:
        if row["kind"] == "slam":
            return slam_series(store)
        series = read_series(store)
    except StoreCorrupt as exc:
        raise state.corrupt(row["id"], exc) from None
    names = ("step", "frame_index", "t_s", "estimate_s_m", "truth_s_m", "error")
    out: dict[str, Any] = {"steps": len(series), "error_unit": store.meta.get("error_unit")}
    for name in (*names, "spread_m", "ess"):
        out[name] = _finite(series.scalars[name])
    for name in ("converged", "resampled"):
        out[name] = [bool(v) for v in series.scalars[name].tolist()]
    out["tolerance"] = store.meta.get("tolerance")
    return out


def summary(rec: Record) -> dict[str, Any]:
    """The scalars of a step for the live feed."""
    return {
        "type": "step",
        "step": int(rec["step"]),
        "frame_index": int(rec["frame_index"]),
        "estimate_s_m": float(rec["estimate_s_m"]),
        "truth_s_m": _opt(rec.get("truth_s_m")),
        "error": _opt(rec.get("error")),
        "spread_m": float(rec["spread_m"]),
        "ess": float(rec["ess"]),
        "converged": bool(rec["converged"]),
        "localization": str(rec.get("localization") or "searching"),
        "resampled": bool(rec["resampled"]),
    }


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
    slam = first["kind"] == "slam"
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
                if slam:
                    rec = store.read(sent, fields=("best_pose", "dead_reckoning"))
                    await websocket.send_json(slam_summary(sent, rec))
                else:
                    await websocket.send_json(summary(store.read(sent)))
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
            if info["status"] in FINAL and sent >= n:
                break
            await asyncio.sleep(_POLL_S)
        await websocket.close()
    except WebSocketDisconnect:
        return
    except VizlocError as exc:  # after accept, an HTTP error reply is no longer possible
        await websocket.close(code=1011, reason=str(exc)[:120])
