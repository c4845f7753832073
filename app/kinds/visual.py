"""The web side of visual runs: requests to runs, step JSON, series, live feed, viser layers.

``particles.bin`` rows are little-endian float32 ``(s_m, v_mps, log_w)``. The routes here
exist for visual runs only: a step's K(t) over the map (``…/steps/{k}/scores``), its query
frame (``…/steps/{k}/frame.jpg``) and the run's HTML report (``…/report.html``).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import orjson
from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.responses import FileResponse
from pydantic import BaseModel

from app.catalog import RunRow, SourceRow
from app.deps import RunDep, StateDep, not_found, validated
from app.frames import jpeg_of_frame, rgb_frame
from app.scene import SceneView, Shown
from app.scene_route import record_run, show_route
from app.schemas import RunCreate
from app.state import AppState
from vizloc.configs import apply_mapping
from vizloc.errors import ConfigError, InputError
from vizloc.route.engine import LocalizeConfig
from vizloc.route.keyframes import KeyframeMap
from vizloc.route.report import REPORT_NAME, write_report
from vizloc.route.run import VisualRun, event_signals
from vizloc.route.truthfiles import load_correspondence, stored_table
from vizloc.run.driver import FINAL_STATUSES
from vizloc.run.events import Event, find_events
from vizloc.run.kinds import Record, RunKind
from vizloc.run.metrics import read_series
from vizloc.run.store import RunStore

QUERY_FRUSTUM_PX = 192  # width of the query frame the 3-D view's query frustum shows

router = APIRouter(prefix="/api/runs", tags=["steps"])
_VISUAL_ONLY: dict[int | str, dict[str, Any]] = {
    409: {"description": "a SLAM run (no map, no frames)"}
}


SERIES_FLOATS = (
    "step",
    "frame_index",
    "t_s",
    "estimate_s_m",
    "truth_s_m",
    "error",
    "spread_m",
    "ess",
)
SERIES_FLAGS = ("converged", "resampled", "outside_map")


def map_of(row: RunRow) -> str:
    """The map id of a visual run's row."""
    if row["map_id"] is None:
        raise ValueError(f"visual run {row['id']!r} has no map")
    return row["map_id"]


def _opt(value: Any) -> float | None:
    return None if value is None else float(value)


def _finite(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else float(v) for v in a.tolist()]


# -- step JSON --------------------------------------------------------------------------------
def particle_lists(rec: Record) -> dict[str, list[float]]:
    """The particles of a step record as ``s_m``, ``v_mps``, ``log_w`` lists (N,)."""
    p = rec["particles"]
    return {
        "s_m": p[:, 0].tolist(),
        "v_mps": p[:, 1].tolist(),
        "log_w": rec["log_weights"].tolist(),
    }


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
        "standing": bool(rec.get("standing", False)),
        "truth_s_m": truth_s,
        "truth_frame": _opt(rec.get("truth_frame")),
        "truth_xy_m": truth_xy,
        "error": _opt(rec.get("error")),
        "error_unit": error_unit,
        "n_particles": int(rec["particles"].shape[0]),
        "top": top,
        "particles": None,
    }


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


# -- the run's configuration ------------------------------------------------------------------
_FLAT = ("scorer", "start", "stop", "stride")


def localize_config(body: RunCreate) -> LocalizeConfig:
    """The run's :class:`LocalizeConfig`: the defaults, ``body.config`` over them (nested like
    the dataclass, as a ``--config`` file's ``[localize]`` table), and the flat fields the
    request gives over that (as command-line options override a file). 422 naming the key."""
    cfg = LocalizeConfig()
    try:
        if body.config:
            cfg = apply_mapping(cfg, body.config, prefix="config.")
        given = body.model_fields_set
        if "n_particles" in given or not body.config:
            cfg = replace(cfg, filter=replace(cfg.filter, n_particles=body.n_particles))
        flat = {k: getattr(body, k) for k in _FLAT if k in given or not body.config}
        cfg = validated(replace(cfg, **flat))
    except ConfigError as exc:
        raise HTTPException(422, str(exc)) from None
    if cfg.stop is not None and cfg.stop <= cfg.start:
        key = "stop" if "stop" in body.model_fields_set else "config.stop"
        raise HTTPException(422, f"{key}: {cfg.stop} must be greater than start ({cfg.start})")
    return cfg


def _truth_table(state: AppState, body: RunCreate, q: SourceRow) -> Path:
    """The query's uploaded truth table, checked against the map (422 with the reason)."""
    path = stored_table(state.source_dir(q["id"]))
    if path is None:
        raise HTTPException(
            422, f"truth: source {q['id']} has no truth table (PUT /api/sources/{q['id']}/truth)"
        )
    try:
        load_correspondence(state.kmap(body.map_id), path, body.tolerance, q["frames"])
    except InputError as exc:
        where = path.name if exc.line is None else f"{path.name}:{exc.line}"
        raise HTTPException(422, f"truth: {where}: {exc.reason}") from None
    return path


# -- the adapter ------------------------------------------------------------------------------
class VisualAdapter:
    """Visual route localization runs in the web layer (see :mod:`app.kinds`)."""

    name = "visual"
    panels: tuple[str, ...] = ("frames", "scores", "route", "particles", "error", "ess", "scene")
    step_fields: tuple[str, ...] | None = None
    summary_fields: tuple[str, ...] | None = None
    source_kinds: tuple[str, ...] = ("video", "images")
    router = router

    def headline(self, row: RunRow) -> tuple[str, str | None]:
        m = row.get("metrics")
        quality = None
        if m and m.get("median_error") is not None:
            quality = f"median error {m['median_error']:.3g} {m.get('error_unit') or ''}".strip()
        return str(row["map_id"]), quality

    def _make_run(
        self, state: AppState, body: RunCreate, q: SourceRow
    ) -> tuple[str | None, Callable[[], RunKind]]:
        """The truth of a request and the factory of its run (422 when invalid)."""
        truth: str | None = None
        if body.truth == "index":
            truth = "index"
        elif body.truth == "track":
            if not q["track_path"]:
                raise HTTPException(422, f"truth: source {q['id']} has no track")
            truth = q["track_path"]
        elif body.truth == "table":
            truth = str(_truth_table(state, body, q))
        cfg = localize_config(body)
        map_dir, query = state.map_dir(body.map_id), Path(q["path"])
        worker = state.settings.run_worker

        def make() -> RunKind:
            return VisualRun(
                map_dir, query, cfg, truth, body.tolerance, None, body.seed, worker, report=False
            )

        return truth, make

    def start(
        self, state: AppState, body: BaseModel, run_id: str
    ) -> tuple[dict[str, Any], Callable[[], RunKind]]:
        assert isinstance(body, RunCreate)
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
        cfg = localize_config(body)
        if cfg.start >= q["frames"]:
            raise HTTPException(
                422,
                f"{'start' if 'start' in body.model_fields_set else 'config.start'}: {cfg.start} "
                f"is beyond the query's {q['frames']} frames (0..{q['frames'] - 1})",
            )
        truth, make = self._make_run(state, body, q)
        stop = min(cfg.stop or q["frames"], q["frames"])
        # The flat fields as the run uses them (so the stored request, read again on resume,
        # gives the same configuration whichever of the two said what)
        flat = {"scorer": cfg.scorer, "n_particles": cfg.filter.n_particles}
        flat.update(start=cfg.start, stop=cfg.stop, stride=cfg.stride)
        row = {
            "map_id": m["id"],
            "query_id": q["id"],
            "total": len(range(cfg.start, stop, cfg.stride)),
            "truth": body.truth if truth else None,
            "seed": body.seed,
            "config": {**body.model_dump(), **flat},
        }
        return row, make

    def resume(self, state: AppState, row: RunRow) -> Callable[[], RunKind]:
        m = state.catalog.get_map(map_of(row))
        if m is None or m["status"] != "done":
            raise HTTPException(409, f"run {row['id']}: its map {row['map_id']} is not available")
        q = state.catalog.get_source(row["query_id"])
        if q is None:
            raise HTTPException(
                409, f"run {row['id']}: its query source {row['query_id']} was deleted"
            )
        try:
            body = RunCreate(**row["config"])
        except ValueError as exc:
            raise HTTPException(
                409, f"run {row['id']}: its stored configuration is invalid ({exc})"
            ) from None
        return self._make_run(state, body, q)[1]

    def step_response(
        self,
        state: AppState,
        row: RunRow,
        store: RunStore,
        k: int,
        rec: Record,
        particles: bool,
    ) -> bytes:
        body = step_body(rec, state.kmap(map_of(row)), store.meta.get("error_unit"))
        return step_bytes(body, rec if particles else None)

    def particles_table(self, rec: Record) -> tuple[np.ndarray, str]:
        p = rec["particles"]
        table = np.empty((p.shape[0], 3), dtype="<f4")
        table[:, :2] = p
        table[:, 2] = rec["log_weights"]
        return table, "s_m,v_mps,log_w"

    def events(self, store: RunStore) -> list[Event]:
        """The run's bookmarks: localized, lost, recovered, jumps, the error crossing the
        tolerance."""
        return find_events(event_signals(store))

    def series(self, state: AppState, row: RunRow, store: RunStore | None) -> dict[str, Any]:
        """Per-step arrays (:data:`SERIES_FLOATS`, :data:`SERIES_FLAGS`, ``localization``;
        NaN → null), the same names as a live step's (:meth:`summary`)."""
        if store is None or len(store) == 0:
            names = (*SERIES_FLOATS, *SERIES_FLAGS, "localization")
            empty: dict[str, Any] = {name: [] for name in names}
            meta = {} if store is None else store.meta
            return {
                "steps": 0,
                "error_unit": meta.get("error_unit"),
                "tolerance": meta.get("tolerance"),
                **empty,
            }
        series = read_series(store)
        out: dict[str, Any] = {"steps": len(series), "error_unit": store.meta.get("error_unit")}
        for name in SERIES_FLOATS:
            out[name] = _finite(series.scalars[name])
        for name in SERIES_FLAGS:
            out[name] = [bool(v) for v in series.scalars[name].tolist()]
        # the localization state of every step (steps stored before it existed: searching)
        out["localization"] = [str(v) or "searching" for v in series.scalars["localization"]]
        out["tolerance"] = store.meta.get("tolerance")
        return out

    def summary(self, k: int, rec: Record) -> dict[str, Any]:
        """One step for the live feed: a value of every series (:meth:`series`)."""
        out: dict[str, Any] = {"type": "step"}
        for name in SERIES_FLOATS:
            v = rec.get(name)
            out[name] = None if v is None or not math.isfinite(float(v)) else float(v)
        out["step"], out["frame_index"] = int(rec["step"]), int(rec["frame_index"])
        for name in SERIES_FLAGS:
            out[name] = bool(rec.get(name, False))
        out["localization"] = str(rec.get("localization") or "searching")
        return out

    def show(self, view: SceneView, state: AppState, row: RunRow, store: RunStore, k: int) -> Shown:
        kmap = state.kmap(map_of(row))
        capacity = row["total"] or len(store)
        src = state.catalog.get_source(row["query_id"])

        def query_image(frame: int) -> np.ndarray | None:
            return None if src is None else rgb_frame(state, src, frame, QUERY_FRUSTUM_PX)

        return show_route(view, row["id"], map_of(row), kmap, store, k, capacity, query_image)

    def record(self, state: AppState, row: RunRow, store: RunStore, path: Path) -> int:
        return record_run(state.kmap(map_of(row)), store, path)


ADAPTER = VisualAdapter()


# -- routes of visual runs only ------------------------------------------------------------------
def _visual_store(state: AppState, row: RunRow, k: int) -> tuple[RunStore, Record]:
    if row["kind"] != "visual":
        raise HTTPException(
            409, f"run {row['id']} is a {row['kind']} run: no key-frame map or frames"
        )
    store = state.store(row["id"])
    n = 0 if store is None else len(store)
    if store is None or not 0 <= k < n:
        raise HTTPException(404, f"step {k} of run {row['id']} does not exist ({n} steps)")
    return store, state.read_step(row["id"], store, k)


@router.get("/{run_id}/steps/{k}/scores", responses={404: {}, **_VISUAL_ONLY})
async def get_scores(state: StateDep, row: RunDep, k: int) -> dict[str, Any]:
    """K(t) of step ``k`` over the map: the scored key frames, their arc length and score."""
    _, rec = _visual_store(state, row, k)
    km = state.kmap(map_of(row))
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
    row: RunDep,
    k: int,
    width: Annotated[int | None, Query(ge=8, le=4096)] = None,
    edges: Annotated[bool, Query(description="overlay the Canny edges in cyan")] = False,
) -> Response:
    """The query frame of step ``k`` as JPEG."""
    _, rec = _visual_store(state, row, k)
    src = state.catalog.get_source(row["query_id"])
    if src is None:
        raise HTTPException(404, f"query source {row['query_id']} was deleted")
    data = jpeg_of_frame(state, src, int(rec["frame_index"]), width, edges)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


_REPORT_LOCK = threading.Lock()


@router.get(
    "/{run_id}/report.html",
    response_class=FileResponse,
    responses={404: {}, 409: {"description": "not finished"}},
)
def report_html(state: StateDep, row: RunDep) -> FileResponse:
    """The run's HTML report (error, K(t), spread and ESS, particle snapshots).

    A visual run's report is rendered on first request once the run has ended, then kept in
    the run folder (the job writes the other exports; the report's figures, ~0.8 s of
    matplotlib per run, took CPU from the runs still computing and from the requests).
    """
    run_dir = state.run_dir(row["id"])
    metrics = run_dir / "metrics.json"
    path = run_dir / REPORT_NAME
    if row["kind"] == "visual" and row["status"] in FINAL_STATUSES and metrics.is_file():
        with _REPORT_LOCK:
            if not path.is_file():
                store = state.store(row["id"])
                if store is not None and len(store):
                    store.reload_meta()  # the status the job wrote when the run ended
                    metrics_json = json.loads(metrics.read_text(encoding="utf-8"))
                    write_report(run_dir, store, metrics_json, hide_paths=True)
    if not path.is_file():
        raise HTTPException(409, f"run {row['id']} is {row['status']}: no {REPORT_NAME} yet")
    return FileResponse(
        path,
        media_type="text/html",
        filename=f"{row['id']}-{REPORT_NAME}",
        content_disposition_type="inline",  # opened in the browser's tab, not downloaded
    )
