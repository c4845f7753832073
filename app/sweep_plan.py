"""A sweep asked of the dashboard: its spec resolved against the catalogue, checked, then planned.

``POST /api/sweeps`` takes the spec of ``vizloc sweep`` (:mod:`vizloc.sweep.spec`, as TOML text
or as JSON) with the inputs of each case named in one of two ways:

* by id, the dashboard's own: ``map_id`` (a built map), ``map_source_id`` (a drive to map, with
  ``map`` its :class:`~vizloc.route.keyframes.MapBuildConfig` fields; its track places the
  frames unless ``spacing_m`` is given), ``query_id`` (the query drive), ``log_id`` (a SLAM
  log);
* by dataset path, relative to the server's datasets folder (``VIZLOC_DATASETS``):
  ``map_source``, ``query``, ``log``, and ``truth`` as a correspondence file. Absolute paths and
  ``..`` are refused: a client never names a file of the server's elsewhere.

``truth`` is ``"index"``, ``"track"`` (the query source's track) or a dataset path. The spec is
checked whole by the library (:func:`vizloc.sweep.spec.parse_spec`: every key, every parameter
against every case, every file) before anything is made; an error is a 422 naming the key
(``case[1].query_id: source 'src-…' not found``). Only then :func:`make_plan` imports the
dataset inputs as sources (copied, as an upload would be; once per path), queues the maps the
cases need (once per source and map configuration) and lays out every trial as a run row.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import Any

from fastapi import HTTPException

from app.catalog import SourceRow, new_id
from app.state import AppState
from vizloc.configs import apply_mapping
from vizloc.errors import ConfigError, VizlocError
from vizloc.io.datasets import datasets_root
from vizloc.route.keyframes import MapBuildConfig
from vizloc.sweep.spec import Case, SweepSpec, Trial, config_for, parse_spec

# a case's keys on the dashboard, beyond the library's (which take paths only)
ID_KEYS = {"map_id": "map", "map_source_id": "source", "query_id": "source", "log_id": "source"}
DATASET_KEYS = ("map_source", "query", "log")
VISUAL_KEYS = ("name", "map_id", "map_source_id", "map_source", "map", "query_id", "query",
               "truth", "tolerance")  # fmt: skip
SLAM_KEYS = ("name", "log_id", "log", "odometry_noise", "max_scans")


def _fail(key: str, reason: str) -> HTTPException:
    return HTTPException(422, f"{key}: {reason}")


def dataset_path(value: Any, key: str) -> Path:
    """A path inside the datasets folder (422 for an absolute one, ``..`` or a missing file)."""
    if not isinstance(value, str) or not value.strip():
        raise _fail(key, f"must be a dataset path, got {value!r}")
    rel = PurePosixPath(value)
    if rel.is_absolute() or ".." in rel.parts or "\\" in value:
        raise _fail(key, f"{value}: give a path relative to the datasets folder, without '..'")
    root = datasets_root().resolve()
    found = (root / rel).resolve()
    if not found.is_relative_to(root) or not found.exists():
        raise _fail(key, f"{value}: not in the datasets folder")
    return found


@dataclass
class _Refs:
    """What a resolved case takes from the catalogue (ids) or will import (dataset paths)."""

    map_id: str | None = None
    map_source_id: str | None = None
    query_id: str | None = None
    log_id: str | None = None
    imports: dict[str, Path] | None = None  # key ("map_source", "query", "log") → dataset path


def _source(state: AppState, key: str, id_: Any, slam: bool) -> SourceRow:
    row = state.catalog.get_source(id_) if isinstance(id_, str) else None
    if row is None:
        raise _fail(key, f"source {id_!r} not found")
    if (row["kind"] == "slam") != slam:
        want = "a SLAM log" if slam else "a drive (video or images)"
        raise _fail(key, f"source {row['id']} is a {row['kind']} source, not {want}")
    return row


def _resolve_case(state: AppState, raw: Any, i: int) -> tuple[dict[str, Any], _Refs]:
    """The library's form of case ``i`` (paths) and what it refers to."""
    where = f"case[{i}]"
    if not isinstance(raw, Mapping):
        raise _fail(where, "must be a table")
    slam = "log" in raw or "log_id" in raw
    known = SLAM_KEYS if slam else VISUAL_KEYS
    for key in raw:
        if key not in known:
            kind = "SLAM" if slam else "visual"
            raise _fail(
                f"{where}.{key}", f"unknown key of a {kind} case (known: {', '.join(known)})"
            )
    out: dict[str, Any] = {k: v for k, v in raw.items() if k not in ID_KEYS}
    refs = _Refs(imports={})
    for key in DATASET_KEYS:
        if key in raw:
            path = dataset_path(raw[key], f"{where}.{key}")
            out[key] = str(path)
            assert refs.imports is not None
            refs.imports[key] = path
    for key in ("map_id", "map_source_id", "query_id", "log_id"):
        if key not in raw:
            continue
        if key[: -len("_id")] in raw:
            raise _fail(f"{where}.{key}", f"give {key} or {key[:-3]}, not both")
        if key == "map_id":
            m = state.catalog.get_map(raw[key]) if isinstance(raw[key], str) else None
            if m is None:
                raise _fail(f"{where}.map_id", f"map {raw[key]!r} not found")
            if m["status"] != "done":
                raise _fail(f"{where}.map_id", f"map {m['id']} is {m['status']}, not done")
            if "map" in raw:
                raise _fail(f"{where}.map", "a built map (map_id) takes no map configuration")
            out["map_dir"] = str(state.map_dir(m["id"]))
            refs.map_id = m["id"]
            continue
        row = _source(state, f"{where}.{key}", raw[key], slam=key == "log_id")
        out[key[: -len("_id")]] = row["path"]
        setattr(refs, key, row["id"])
    truth = raw.get("truth")
    if truth == "track":
        track = None
        if refs.query_id is not None:
            track = state.catalog.get_source(refs.query_id)["track_path"]  # type: ignore[index]
        if track is None:
            raise _fail(f"{where}.truth", "'track' needs a query source (query_id) with a track")
        out["truth"] = track
    elif isinstance(truth, str) and truth != "index":
        out["truth"] = str(dataset_path(truth, f"{where}.truth"))
    return out, refs


def check_spec(state: AppState, raw: Any) -> tuple[SweepSpec, list[_Refs]]:
    """The spec checked against the library and the catalogue (422 naming the key); nothing
    is made."""
    if not isinstance(raw, Mapping):
        raise _fail("spec", "must be a table (object) of the sweep's keys")
    cases_raw = raw.get("case")
    if not isinstance(cases_raw, list) or not cases_raw:
        raise _fail("case", "a sweep needs at least one [[case]]")
    resolved = [_resolve_case(state, c, i) for i, c in enumerate(cases_raw)]
    try:
        spec = parse_spec({**raw, "case": [c for c, _ in resolved]}, datasets_root())
    except ConfigError as exc:
        raise _fail(exc.field, exc.reason) from None
    except VizlocError as exc:
        raise HTTPException(422, str(exc)) from None
    return spec, [r for _, r in resolved]


@dataclass(frozen=True)
class PlannedTrial:
    """A trial of a dashboard sweep: its run row's id, the trial, and its case's catalogue ids."""

    run_id: str
    trial: Trial
    map_id: str | None
    query_id: str


def _total(state: AppState, case: Case, base: dict[str, Any], trial: Trial, source_id: str) -> int:
    frames = int(state.catalog.get_source(source_id)["frames"])  # type: ignore[index]
    if case.kind == "slam":
        return min(frames, case.max_scans or frames)
    cfg = config_for(case, base, trial.params)
    return len(range(cfg.start, min(cfg.stop or frames, frames), cfg.stride))


def make_plan(
    state: AppState, spec: SweepSpec, refs: list[_Refs], sweep_id: str
) -> tuple[list[PlannedTrial], list[dict[str, Any]], list[str]]:
    """Import the dataset inputs, queue the maps, lay out the trials: ``(trials, run rows,
    map ids to wait for)``. A dataset input that is not a drive (or log) is a 422 and the
    sources imported for this request are removed again."""
    from app.routes.sources import import_local  # the upload path, for files already here

    imported: dict[Path, str] = {}
    try:
        for r in refs:
            for key, path in (r.imports or {}).items():
                if path not in imported:
                    imported[path] = import_local(state, path)["id"]
                setattr(r, f"{key}_id", imported[path])
    except HTTPException:
        for sid in imported.values():
            state.catalog.delete_source(sid)
        raise
    maps: dict[str, str] = {}  # (source, config) → map id queued for this sweep
    case_ids: dict[str, tuple[str | None, str]] = {}
    for case, r in zip(spec.cases, refs, strict=True):
        map_id = r.map_id
        if case.kind == "visual" and map_id is None:
            assert r.map_source_id is not None
            key = json.dumps([r.map_source_id, case.map], sort_keys=True)
            if key not in maps:
                maps[key] = _queue_map(state, r.map_source_id, case.map, sweep_id)
            map_id = maps[key]
        query = r.log_id if case.kind == "slam" else r.query_id
        assert query is not None
        case_ids[case.name] = (map_id, query)
    planned, rows = [], []
    for t in spec.trials():
        map_id, query_id = case_ids[t.case.name]
        rid = new_id("run")
        planned.append(PlannedTrial(rid, t, map_id, query_id))
        truth = t.case.truth
        rows.append({
            "id": rid, "kind": t.case.kind, "map_id": map_id, "query_id": query_id,
            "status": "queued", "path": str(state.run_dir(rid)),
            "total": _total(state, t.case, spec.base, t, query_id),
            "truth": None if truth is None else ("index" if truth == "index" else "file"),
            "seed": t.seed, "sweep_id": sweep_id, "trial": t.id, "name": t.id,
            "config": {"sweep": sweep_id, "trial": t.id, "case": t.case.name,
                       "params": t.params, "base": spec.base},
        })  # fmt: skip
    return planned, rows, list(maps.values())


def _queue_map(state: AppState, source_id: str, cfg: dict[str, Any], sweep_id: str) -> str:
    """Queue a map build of a source for a sweep (the map page shows it like any)."""
    src = state.catalog.get_source(source_id)
    assert src is not None
    build = apply_mapping(MapBuildConfig(), cfg)
    # as the library page's map form: the source's track places the frames, unless a frame
    # spacing is given
    track = Path(src["track_path"]) if src["track_path"] and build.spacing_m is None else None
    mid = new_id("map")
    state.catalog.add_map(
        id=mid, source_id=source_id, status="queued", path=str(state.map_dir(mid)),
        frames_total=src["frames"], config={"source_id": source_id, **cfg, "sweep": sweep_id},
    )  # fmt: skip
    state.runner.submit_map(mid, Path(src["path"]), state.map_dir(mid), build, track)
    return mid


def task_case(state: AppState, case: Case, p: PlannedTrial) -> Case:
    """The trial's case naming its catalogued map's folder."""
    return case if p.map_id is None else replace(case, map_dir=state.map_dir(p.map_id))
