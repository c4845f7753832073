"""``/api/maps``: build a key-frame map in the background, follow it, read its key frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import FileResponse

from app.catalog import ACTIVE_MAP, MapRow, new_id
from app.deps import MapDep, StateDep, not_found, validated
from app.frames import IMAGE_SOURCES
from app.schemas import MapCreate, MapOut
from app.security import scrub_paths
from vizloc.route.keyframes import ASSUMED_SPACING_M, MapBuildConfig

router = APIRouter(prefix="/api/maps", tags=["maps"])


def map_out(row: MapRow) -> MapOut:
    """A map row for the client: key frames only for a map that has (or is building) them,
    the error naming files, never server paths."""
    keep = row["status"] == "done" or row["status"] in ACTIVE_MAP
    return MapOut.model_validate(
        {**row, "keyframes": row["keyframes"] if keep else 0, "error": scrub_paths(row["error"])}
    )


def _build_config(body: MapCreate, has_track: bool) -> MapBuildConfig:
    spacing = body.spacing_m
    if has_track and spacing is not None:
        raise HTTPException(422, "spacing_m: give a track or a frame spacing, not both")
    cfg = MapBuildConfig(
        keyframe_spacing_m=body.keyframe_spacing_m,
        keyframe_every=body.keyframe_every,
        spacing_m=spacing,
        min_texture=body.min_texture,
        start=body.start,
        stop=body.stop,
        stride=body.stride,
    )
    validated(cfg)
    return cfg


@router.post("", status_code=202, response_model=MapOut, responses={404: {}, 422: {}})
def create_map(body: MapCreate, state: StateDep) -> MapOut:
    """Queue a map build of ``source_id``; poll ``GET /api/maps/{id}`` for progress."""
    src = state.catalog.get_source(body.source_id)
    if src is None:
        raise not_found("source", body.source_id)
    if src["kind"] not in IMAGE_SOURCES:
        raise HTTPException(422, f"source_id: source {src['id']} is a SLAM log, not a drive")
    if body.start >= src["frames"]:
        raise HTTPException(
            422,
            f"start: {body.start} is beyond the source's {src['frames']} frames "
            f"(0..{src['frames'] - 1})",
        )
    track = Path(src["track_path"]) if body.use_track and src["track_path"] else None
    cfg = _build_config(body, track is not None)
    mid = new_id("map")
    config: dict[str, Any] = body.model_dump()
    # what the map is geo-referenced with, as built: the track, or a frame spacing (given, or
    # assumed for a drive without either; the map page says so)
    config["use_track"] = track is not None
    if track is None:
        config["spacing_m"] = cfg.spacing_m or ASSUMED_SPACING_M
        config["spacing_assumed"] = cfg.spacing_m is None
    row = state.catalog.add_map(
        id=mid,
        source_id=src["id"],
        status="queued",
        path=str(state.map_dir(mid)),
        frames_total=src["frames"],
        config=config,
    )
    state.runner.submit_map(mid, Path(src["path"]), state.map_dir(mid), cfg, track)
    return map_out(row)


@router.get("", response_model=list[MapOut])
def list_maps(state: StateDep) -> list[MapOut]:
    return [map_out(r) for r in state.catalog.list_maps()]


@router.get("/{map_id}", response_model=MapOut, responses={404: {}})
def get_map(row: MapDep) -> MapOut:
    return map_out(row)


@router.post(
    "/{map_id}/cancel",
    response_model=MapOut,
    responses={404: {}, 409: {"description": "not queued or building: nothing to cancel"}},
)
def cancel_map(state: StateDep, row: MapDep) -> MapOut:
    """Stop the build (the map becomes ``interrupted``, no folder is kept); 409 for a map that
    is not queued or building."""
    if not state.runner.cancel(row["id"]) and row["status"] not in ACTIVE_MAP:
        raise HTTPException(409, f"map {row['id']} is {row['status']}: nothing to cancel")
    return map_out(row)


def _done(row: MapRow) -> None:
    if row["status"] != "done":
        raise HTTPException(409, f"map {row['id']} is {row['status']}, not done")


@router.get("/{map_id}/keyframes", responses={404: {}, 409: {"description": "not built"}})
def keyframes(state: StateDep, row: MapDep) -> dict[str, Any]:
    """Key frames of a map: ``s_m``, ``xy_m`` (M, 2), ``frame_index``, ``yaw_rad``.

    While the map builds, the key frames selected so far (``complete`` false; ``thumbnails``
    lists the recent ones whose JPEG can be fetched before the build ends).
    """
    live = state.runner.building(row["id"]) if row["status"] in ("queued", "building") else None
    if live is not None:
        return {**live.snapshot(), "complete": False}
    _done(row)
    km = state.kmap(row["id"])
    return {
        "complete": True,
        "count": km.size,
        "route_length_m": km.length_m,
        "s_m": km.s_m.tolist(),
        "xy_m": km.xy_m.tolist(),
        "yaw_rad": km.yaw_rad.tolist(),
        "frame_index": km.frame_index.tolist(),
    }


@router.get(
    "/{map_id}/keyframes/{k}.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, 404: {}, 409: {}},
)
def keyframe_thumbnail(state: StateDep, row: MapDep, k: int) -> Response:
    """The JPEG thumbnail of key frame ``k`` (while building: one of the recent key frames)."""
    live = state.runner.building(row["id"]) if row["status"] in ("queued", "building") else None
    if live is not None:
        jpeg = live.thumbnail(k)
        if jpeg is None:
            raise HTTPException(
                404, f"key frame {k} is not one of the recent ones kept while building"
            )
        return Response(jpeg, media_type="image/jpeg")
    _done(row)
    km = state.kmap(row["id"])
    if not 0 <= k < km.size:
        raise HTTPException(404, f"key frame {k} is outside 0..{km.size - 1}")
    return FileResponse(km.thumbnail_path(k), media_type="image/jpeg")
