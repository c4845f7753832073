"""The web side of PF-SLAM runs: requests to runs, step JSON, series, live feed, viser layers.

``particles.bin`` rows are little-endian float32 ``(x_m, y_m, yaw_rad, log_w)``. The routes
here exist for SLAM runs only:

* ``GET /api/runs/{id}/steps/{k}/grid.png`` — the occupancy grid after step ``k``, rebuilt
  from the store's snapshot + deltas (:func:`vizloc.slam.replay.grid_at`), north up
  (free white, occupied black, unknown grey); headers ``X-Grid-Origin`` (``x_m,y_m`` of the
  lower-left corner), ``X-Grid-Cell`` (m) and ``X-Grid-Shape`` (``rows,cols``); ``?crop=1``
  sends only the part that holds known cells (less to encode and draw; the player uses it);
* ``GET /api/runs/{id}/steps/{k}/scan`` — the scan of step ``k`` in the map frame, seen from
  the step's estimate: beam end points and which beams returned (no-return beams end at the
  sensor's max range);
* ``GET /api/runs/{id}/grid.png`` — the final grid of a finished run (the export).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.responses import FileResponse
from pydantic import BaseModel

from app.catalog import RunRow, SourceRow
from app.deps import RunDep, StateDep, not_found
from app.scene import SceneView, Shown
from app.scene_slam import record_slam_run, show_slam
from app.schemas import SlamRunCreate, SlamStepOut
from app.state import AppState
from vizloc.errors import ConfigError
from vizloc.run.events import Event, find_events
from vizloc.run.kinds import Record, RunKind
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.params import config_from_mapping
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.replay import grid_at, grid_image, known_part, scan_world
from vizloc.slam.replay import grid_png as encode_grid_png
from vizloc.slam.run_slam import OdometryNoise, SlamRun, event_signals

router = APIRouter(prefix="/api/runs", tags=["slam"])

_SERIES_FIELDS = ("best_pose", "dead_reckoning", "corrected_poses", "loop_step")
_STEP_FIELDS = ("particles", "log_w", "best_pose", "dead_reckoning", "scan_ranges_m")
_NOT_SLAM: dict[int | str, dict[str, Any]] = {409: {"description": "not a SLAM run"}}


def slam_config(body: SlamRunCreate) -> SlamConfig:
    """The filter configuration of a request; HTTPException 422 naming the field."""
    try:
        cfg = config_from_mapping(body.params or {})
        return dataclasses.replace(cfg, n_particles=body.n_particles)
    except ConfigError as exc:
        where = "particles" if exc.field == "n_particles" else f"params.{exc.field}"
        raise HTTPException(422, f"{where}: {exc.reason}") from None
    except TypeError as exc:  # a wrong value type deep in a nested config
        raise HTTPException(422, f"params: {exc}") from None


# -- reading steps ---------------------------------------------------------------------------
def _pose(value: Any) -> list[float] | None:
    return None if value is None else [float(v) for v in np.asarray(value).reshape(-1)[:3]]


def _error_m(pose: list[float], truth: list[float] | None) -> float | None:
    return None if truth is None else float(math.hypot(pose[0] - truth[0], pose[1] - truth[1]))


def cell_m(store: RunStore) -> float:
    return float(store.meta["config"]["grid"]["cell_m"])


def slam_step_json(store: RunStore, k: int, rec: Record, particles: bool) -> dict[str, Any]:
    """The API form of a SLAM step record (see :class:`app.schemas.SlamStepOut`)."""
    pose = _pose(rec["best_pose"])
    assert pose is not None
    truth = _pose(rec.get("truth_map_pose"))
    p = np.asarray(rec["particles"])
    body = SlamStepOut(
        step=k,
        scan_index=int(rec["index"]),
        t_s=float(rec["t_s"]),
        pose=pose,
        dead_reckoning=_pose(rec["dead_reckoning"]) or [0.0, 0.0, 0.0],
        truth_pose=truth,
        error_m=_error_m(pose, truth),
        ess=float(rec["ess"]),
        resampled=bool(rec["resampled"]),
        score=float(rec["score"]),
        n_match_beams=int(rec["n_match_beams"]),
        n_particles=int(p.shape[0]),
        best_index=int(rec["best_index"]),
        grid_shape=[int(v) for v in rec["grid_shape"]],
        grid_origin_xy_m=[float(v) for v in rec["grid_origin_xy_m"]],
        grid_cell_m=cell_m(store),
        has_scan="scan_ranges_m" in rec,
        loop_closed_with=None if int(rec.get("loop_step", -1)) < 0 else int(rec["loop_step"]),
    ).model_dump()
    if particles:
        body["particles"] = {
            "x_m": p[:, 0].tolist(),
            "y_m": p[:, 1].tolist(),
            "yaw_rad": p[:, 2].tolist(),
            "log_w": np.asarray(rec["log_w"]).tolist(),
        }
    return body


def slam_series(store: RunStore | None) -> dict[str, Any]:
    """Per-step scalars and the three trajectories (``[x, y]`` rows, null where unknown), and
    each loop closure: its step, the old step it closed on and every earlier step's corrected
    ``[x, y]`` (``closures``; the trajectory as known at step k is the last closure's at or
    before k, then the estimates after it)."""
    n = 0 if store is None else len(store)
    out: dict[str, Any] = {"kind": "slam", "steps": n}
    cols: dict[str, list[Any]] = {
        k: []
        for k in ("step", "t_s", "ess", "resampled", "score", "error_m", "slam", "dr", "truth")
    }
    closures: list[dict[str, Any]] = []
    for k in range(n):
        assert store is not None
        rec = store.read(k, fields=_SERIES_FIELDS)
        pose = _pose(rec["best_pose"])
        assert pose is not None
        truth = _pose(rec.get("truth_map_pose"))
        dr = _pose(rec["dead_reckoning"])
        assert dr is not None
        cols["step"].append(k)
        cols["t_s"].append(float(rec["t_s"]))
        cols["ess"].append(float(rec["ess"]))
        cols["resampled"].append(bool(rec["resampled"]))
        cols["score"].append(float(rec["score"]))
        cols["error_m"].append(_error_m(pose, truth))
        cols["slam"].append(pose[:2])
        cols["dr"].append(dr[:2])
        cols["truth"].append(None if truth is None else truth[:2])
        corrected = rec.get("corrected_poses")
        if corrected is not None:
            xy = np.round(np.asarray(corrected, dtype=np.float64)[:, :2], 4)
            closures.append({"step": k, "old_step": int(rec["loop_step"]), "xy": xy.tolist()})
    out.update(cols)
    out["closures"] = closures
    out["n_particles"] = None if store is None else int(store.meta["config"]["n_particles"])
    return out


def slam_summary(k: int, rec: Record) -> dict[str, Any]:
    """The scalars of a SLAM step for the live feed."""
    pose = _pose(rec["best_pose"])
    assert pose is not None
    truth = _pose(rec.get("truth_map_pose"))
    return {
        "type": "step",
        "kind": "slam",
        "step": k,
        "t_s": float(rec["t_s"]),
        "ess": float(rec["ess"]),
        "resampled": bool(rec["resampled"]),
        "score": float(rec["score"]),
        "error_m": _error_m(pose, truth),
        "pose": pose,
        "dead_reckoning": _pose(rec["dead_reckoning"]),
        "truth_pose": truth,
    }


class SlamAdapter:
    """PF-SLAM runs in the web layer (see :mod:`app.kinds`)."""

    name = "slam"
    panels: tuple[str, ...] = ("grid", "trajectories", "particles", "error", "ess", "scene")
    step_fields: tuple[str, ...] | None = _STEP_FIELDS
    summary_fields: tuple[str, ...] | None = ("best_pose", "dead_reckoning")
    source_kinds: tuple[str, ...] = ("slam",)
    router = router

    def headline(self, row: RunRow) -> tuple[str, str | None]:
        m = row.get("metrics")
        ate = None if not m else m.get("ate_rmse_m")
        return "PF-SLAM", None if ate is None else f"ATE {ate:.3f} m"

    def _make_run(self, body: SlamRunCreate, src: SourceRow) -> Callable[[], RunKind]:
        cfg = slam_config(body)
        noise = None
        if body.odometry_noise is not None:
            noise = OdometryNoise(body.odometry_noise.sigma_xy_m, body.odometry_noise.sigma_yaw_rad)
        log, n_scans = Path(src["path"]), int(src["frames"])

        def make() -> RunKind:
            return SlamRun(log, cfg, body.seed, noise, body.snapshot_every, body.max_scans, n_scans)

        return make

    def start(
        self, state: AppState, body: BaseModel, run_id: str
    ) -> tuple[dict[str, Any], Callable[[], RunKind]]:
        assert isinstance(body, SlamRunCreate)
        src = state.catalog.get_source(body.source_id)
        if src is None:
            raise not_found("source", body.source_id)
        if src["kind"] != "slam":
            raise HTTPException(
                422, f"source_id: source {src['id']} is a {src['kind']} drive, not a SLAM log"
            )
        make = self._make_run(body, src)
        total = src["frames"] if body.max_scans is None else min(src["frames"], body.max_scans)
        row = {
            "map_id": None,
            "query_id": src["id"],
            "total": total,
            "truth": "log" if src["track_path"] else None,
            "seed": body.seed,
            "config": body.model_dump(),
        }
        return row, make

    def resume(self, state: AppState, row: RunRow) -> Callable[[], RunKind]:
        src = state.catalog.get_source(row["query_id"])
        if src is None:
            raise HTTPException(409, f"run {row['id']}: its log {row['query_id']} was deleted")
        try:
            body = SlamRunCreate(**row["config"])
        except ValueError as exc:
            raise HTTPException(
                409, f"run {row['id']}: its stored configuration is invalid ({exc})"
            ) from None
        return self._make_run(body, src)

    def step_response(
        self,
        state: AppState,
        row: RunRow,
        store: RunStore,
        k: int,
        rec: Record,
        particles: bool,
    ) -> bytes:
        return json.dumps(slam_step_json(store, k, rec, particles)).encode()

    def particles_table(self, rec: Record) -> tuple[np.ndarray, str]:
        p = np.asarray(rec["particles"])
        table = np.empty((p.shape[0], 4), dtype="<f4")
        table[:, :3] = p
        table[:, 3] = rec["log_w"]
        return table, "x_m,y_m,yaw_rad,log_w"

    def events(self, store: RunStore) -> list[Event]:
        """The run's bookmarks: loop closures, the error crossing the tolerance."""
        return find_events(event_signals(store))

    def series(self, state: AppState, row: RunRow, store: RunStore | None) -> dict[str, Any]:
        return slam_series(store)

    def summary(self, k: int, rec: Record) -> dict[str, Any]:
        return slam_summary(k, rec)

    def show(self, view: SceneView, state: AppState, row: RunRow, store: RunStore, k: int) -> Shown:
        capacity = row["total"] or len(store)
        return show_slam(view, row["id"], store, k, capacity, state.settings.scene_grid_every)

    def record(self, state: AppState, row: RunRow, store: RunStore, path: Path) -> int:
        return record_slam_run(store, path)


ADAPTER = SlamAdapter()


# -- routes of SLAM runs only ----------------------------------------------------------------
def _slam_store(state: AppState, row: RunRow, k: int | None = None) -> RunStore:
    if row["kind"] != ADAPTER.name:
        raise HTTPException(409, f"run {row['id']} is a {row['kind']} run, not a SLAM run")
    store = state.store(row["id"])
    n = 0 if store is None else len(store)
    if store is None or (k is not None and not 0 <= k < n):
        raise HTTPException(404, f"step {k} of run {row['id']} does not exist ({n} steps)")
    return store


def grid_png(store: RunStore, k: int, crop: bool = False) -> tuple[bytes, dict[str, str]]:
    """PNG bytes of the grid after step ``k`` and the headers that place it in the map frame."""
    grid = grid_at(store, k)
    if crop:
        grid = known_part(grid)
    img = grid_image(grid, GridConfig(**store.meta["config"]["grid"]))
    headers = {
        "X-Grid-Origin": f"{grid.origin_xy_m[0]:.6f},{grid.origin_xy_m[1]:.6f}",
        "X-Grid-Cell": f"{grid.cell_m:.6f}",
        "X-Grid-Shape": f"{grid.shape[0]},{grid.shape[1]}",
        "Cache-Control": "max-age=3600",
    }
    return encode_grid_png(img), headers


@router.get(
    "/{run_id}/steps/{k}/grid.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, 404: {}, **_NOT_SLAM},
)
def get_grid_png(
    state: StateDep,
    row: RunDep,
    k: int,
    crop: Annotated[bool, Query(description="only the part holding known cells")] = False,
) -> Response:
    """The occupancy grid after step ``k`` (north up; placed by the ``X-Grid-*`` headers).

    A stored step never changes: its encoded image is kept (:class:`app.image_cache.ImageCache`)
    and sent again when asked for once more."""
    store = _slam_store(state, row, k)
    key = (row["id"], k, crop)
    hit = state.images.get(key)
    if hit is None:
        hit = grid_png(store, k, crop)
        state.images.put(key, *hit)
    data, headers = hit
    return Response(data, media_type="image/png", headers=headers)


@router.get("/{run_id}/steps/{k}/scan", responses={404: {}, **_NOT_SLAM})
def get_scan(state: StateDep, row: RunDep, k: int) -> dict[str, Any]:
    """The scan of step ``k`` in the map frame from the step's estimate ``origin``: beam end
    points ``endpoints_xy_m`` (B, 2) and ``hit`` (B,) (False: no return, drawn to max range)."""
    store = _slam_store(state, row, k)
    rec = store.read(k, fields=("best_pose", "scan_ranges_m", "scan_angles_rad", "scan_valid"))
    if "scan_ranges_m" not in rec:
        raise HTTPException(404, f"run {row['id']} did not record its scans")
    pose = np.asarray(rec["best_pose"], dtype=np.float64)
    ends, hit = scan_world(rec, pose)
    return {
        "step": k,
        "origin": [float(v) for v in pose],
        "endpoints_xy_m": np.round(ends, 4).tolist(),
        "hit": hit.tolist(),
        "max_range_m": float(rec["scan_max_range_m"]),
    }


@router.get(
    "/{run_id}/grid.png",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}}, 404: {}, 409: {"description": "not finished"}},
)
def final_grid_png(state: StateDep, row: RunDep) -> FileResponse:
    """The final occupancy grid of a SLAM run (written when it ends)."""
    path = state.run_dir(row["id"]) / "grid.png"
    if row["kind"] != ADAPTER.name or not path.is_file():
        raise HTTPException(409, f"run {row['id']} is {row['status']}: no grid.png")
    return FileResponse(path, media_type="image/png", filename=f"{row['id']}-grid.png")
