"""``/api/sources``: upload (streamed to disk), list, show, delete, track, frame images.

A SLAM laser log (CARMEN ``.log``/``.log.gz``, Intel-style ``.npz``, or a ``.zip`` of the
seed's sensor folder) is a source of kind ``slam``, validated by streaming it once
(:mod:`app.slam_sources`).

An upload is either a raw request body (``POST /api/sources?filename=drive.mp4``, streamed
straight to its file: flat memory for any size) or ``multipart/form-data`` with a ``file``
part and an optional ``track`` part (CSV/GPX). A ``.zip`` is an image folder. The upload lands
in ``uploads/<tmp>/`` and is validated there (:func:`vizloc.io.sources.probe`,
:func:`vizloc.io.trackio.read_track`); only a valid one is moved to ``sources/<id>/`` and catalogued,
otherwise the temp folder is removed and the reply is 422 with the reason. Bodies are limited
to ``max_upload_mb`` (413), zips are extracted under the limits of :mod:`app.limits`, and a full
disk answers 507 (see there); in every refusal the temp folder is removed.
"""

from __future__ import annotations

import re
import shutil
import zipfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from app.catalog import SourceRow, new_id
from app.deps import SourceDep, StateDep
from app.frames import IMAGE_SOURCES, jpeg_of_frame
from app.kinds import feeds
from app.limits import (
    FREE_SPACE_EVERY,
    check_free_space,
    limited_request,
    require_free_space,
    unzip_images,
)
from app.schemas import SourceOut
from app.slam_sources import (
    VEHICLE_FILE,
    check_truth_csv,
    is_slam_name,
    probe_log,
    takes_truth_csv,
    unzip_sensor_folder,
    zip_is_sensor_folder,
)
from app.state import AppState
from vizloc.errors import InputError, VizlocError
from vizloc.io.sources import IMAGE_EXTS, probe
from vizloc.io.trackio import MAX_TRACK_BYTES, read_track
from vizloc.route.truthfiles import check_table, stored_table
from vizloc.slam.logs import MATCHES_CSV

router = APIRouter(prefix="/api/sources", tags=["sources"])

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._ -]{0,200}$")
_TRACK_EXTS = (".csv", ".gpx")
_CHUNK = 1 << 20


def _safe_name(name: str | None, what: str) -> str:
    """The plain file name ``name``, without surrounding whitespace (422 when it is not one)."""
    base = (name or "").strip()
    if "/" in base or "\\" in base:
        raise HTTPException(422, f"{what}: {name!r} holds a path separator; give a plain file name")
    if not _NAME.match(base) or "." not in base or base.endswith("."):
        raise HTTPException(422, f"{what}: {name!r} is not a plain file name with a suffix")
    return base


def source_out(row: SourceRow, state: AppState) -> SourceOut:
    table = stored_table(state.source_dir(row["id"]))
    return SourceOut.model_validate(
        {
            **row,
            "has_track": row["track_path"] is not None,
            "truth_table": None if table is None else table.name,
            "feeds": feeds(row["kind"]),
        }
    )


def _is_image(name: str) -> bool:
    return not name.startswith(".") and Path(name).suffix.lower() in IMAGE_EXTS


def _reason(exc: VizlocError, tmp: Path, names: dict[str, str]) -> str:
    """The error for the client: the uploaded file names instead of server paths."""
    if isinstance(exc, InputError):
        p = Path(exc.path)
        rel = p.relative_to(tmp) if p.is_relative_to(tmp) else Path(p.name)
        name = names.get(rel.parts[0], rel.parts[0]) if rel.parts else "upload"
        if len(rel.parts) > 1:  # an image inside an uploaded folder
            name = f"{name}/{rel.name}"
        where = f"{name}:{exc.line}" if exc.line is not None else name
        return f"{where}: {exc.reason}"
    return str(exc)


def _validate_slam(tmp: Path, media: Path, names: dict[str, str], limit_mb: int) -> dict[str, Any]:
    """Unpack (a sensor-folder zip) and stream a SLAM log; HTTPException 422 with the reason."""
    try:
        if media.suffix.lower() == ".zip":
            folder = tmp / "sensor"
            names["sensor"] = media.name
            unzip_sensor_folder(media, folder, limit_mb)
            media = folder
        return probe_log(media)
    except VizlocError as exc:
        raise HTTPException(422, _reason(exc, tmp, names)) from None
    except zipfile.BadZipFile as exc:
        raise HTTPException(422, f"{media.name}: not a zip file ({exc})") from None


def _validate(
    tmp: Path, media: Path, track: Path | None, names: dict[str, str], limit_mb: int
) -> dict[str, Any]:
    """Probe the media (and parse the track); raises HTTPException 422 with the reason."""
    zipped = media.suffix.lower() == ".zip"
    sensor_dir = media.is_dir() and (media / VEHICLE_FILE).is_file()  # import_local of a folder
    if is_slam_name(media.name) or sensor_dir or (zipped and zip_is_sensor_folder(media)):
        if track is not None:
            if not takes_truth_csv(media.name) or track.suffix != ".csv":
                raise HTTPException(
                    422,
                    f"track: a SLAM log ({media.name}) takes no track file"
                    + (" but a truth CSV" if takes_truth_csv(media.name) else ""),
                )
            beside = media.parent / MATCHES_CSV  # where the npz reader finds its truth
            track.rename(beside)
            names[MATCHES_CSV] = names.pop(track.name, track.name)
            try:
                check_truth_csv(media, beside)
            except VizlocError as exc:
                raise HTTPException(422, _reason(exc, tmp, names)) from None
        return _validate_slam(tmp, media, names, limit_mb)
    if zipped:
        folder = tmp / "images"
        names["images"] = media.name
        unzip_images(media, folder, _is_image, lambda n: _safe_name(n, "zip member"), limit_mb)
        media = folder
    try:
        # decoded through once, frame by frame (memory stays flat): a drive whose frames do
        # not all decode is refused now, naming the first bad frame, not at its map build
        meta = probe(media, full=True)
        if track is not None:
            read_track(track)
    except VizlocError as exc:
        raise HTTPException(422, _reason(exc, tmp, names)) from None
    size = (
        sum(p.stat().st_size for p in media.iterdir()) if media.is_dir() else media.stat().st_size
    )
    return {
        "kind": meta.kind,
        "frames": meta.frames,
        "fps": meta.fps,
        "width": meta.width,
        "height": meta.height,
        "duration_s": meta.duration_s,
        "codec": meta.codec,
        "bytes": size,
        "media": media,
        "track": track,
    }


def ingest(
    state: AppState, tmp: Path, media: Path, track: Path | None, names: dict[str, str]
) -> SourceRow:
    """Validate an upload folder ``tmp`` (media + optional track), move it, catalogue it.

    Raises HTTPException 422 with the reason; the caller removes ``tmp`` on failure.
    """
    info = _validate(tmp, media, track, names, state.settings.max_upload_mb)
    sid = new_id("src")
    dest = state.source_dir(sid)
    tmp.rename(dest)
    media_path = dest / info.pop("media").relative_to(tmp)
    track_at = info.pop("track")
    return state.catalog.add_source(
        id=sid,
        name=media.name,
        path=str(media_path),
        track_path=None if track_at is None else str(dest / track_at.relative_to(tmp)),
        **info,
    )


def import_local(state: AppState, media: Path, track: Path | None = None) -> SourceRow:
    """Catalogue a video file (or image folder) and track from the local disk (copied)."""
    tmp = state.data_dir / "uploads" / new_id("up")
    tmp.mkdir()
    try:
        dst = tmp / media.name
        if media.is_dir():
            shutil.copytree(media, dst)
        else:
            shutil.copyfile(media, dst)
        tdst = None
        names: dict[str, str] = {}
        if track is not None:
            tdst = tmp / f"track{track.suffix.lower()}"
            shutil.copyfile(track, tdst)
            names[tdst.name] = track.name
        return ingest(state, tmp, dst, tdst, names)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


async def _save_part(part: UploadFile, dest: Path) -> None:
    with open(dest, "wb") as out:
        while chunk := await part.read(_CHUNK):
            out.write(chunk)


@router.post(
    "",
    status_code=201,
    response_model=SourceOut,
    responses={
        413: {"description": "over the upload limit (VIZLOC_MAX_UPLOAD_MB)"},
        422: {"description": "not a drive, not a SLAM log with a scan, a bad track or name"},
        507: {"description": "the data folder's disk is full"},
    },
)
async def upload_source(
    request: Request,
    state: StateDep,
    filename: Annotated[str | None, Query(description="name of a raw-body upload")] = None,
) -> SourceOut:
    """Upload a drive (raw body with ``?filename=`` or multipart ``file`` [+ ``track``]).

    A SLAM log (``.log``, ``.log.gz``, ``.npz``, or a ``.zip`` of a sensor folder with its
    ``vehicle.toml``) becomes a source of kind ``slam``.
    """
    request = limited_request(request, state.settings.max_upload_mb)
    require_free_space(state.data_dir, request)
    tmp = state.data_dir / "uploads" / new_id("up")
    tmp.mkdir()
    try:
        track: Path | None = None
        names: dict[str, str] = {}  # stored name -> uploaded name
        if request.headers.get("content-type", "").startswith("multipart/form-data"):
            async with request.form(max_files=2) as form:
                part = form.get("file")
                if not isinstance(part, UploadFile):
                    raise HTTPException(422, "multipart upload needs a 'file' part")
                name = _safe_name(part.filename, "file")
                media = tmp / name
                await _save_part(part, media)
                tpart = form.get("track")
                if isinstance(tpart, UploadFile) and tpart.filename:
                    tname = _safe_name(tpart.filename, "track")
                    if Path(tname).suffix.lower() not in _TRACK_EXTS:
                        raise HTTPException(422, f"track {tname!r}: expected .csv or .gpx")
                    track = tmp / f"track{Path(tname).suffix.lower()}"
                    names[track.name] = tname
                    await _save_part(tpart, track)
        else:
            name = _safe_name(filename, "filename")
            media = tmp / name
            written = 0
            with open(media, "wb") as out:
                async for chunk in request.stream():
                    if written // FREE_SPACE_EVERY != (written + len(chunk)) // FREE_SPACE_EVERY:
                        check_free_space(state.data_dir)
                    written += len(chunk)
                    out.write(chunk)
            if written == 0:
                raise HTTPException(422, f"{name}: the upload is empty")
        row = await run_in_threadpool(ingest, state, tmp, media, track, names)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return source_out(row, state)


@router.get("", response_model=list[SourceOut])
def list_sources(state: StateDep) -> list[SourceOut]:
    return [source_out(r, state) for r in state.catalog.list_sources()]


@router.get("/{source_id}", response_model=SourceOut, responses={404: {}})
def get_source(state: StateDep, row: SourceDep) -> SourceOut:
    return source_out(row, state)


@router.put(
    "/{source_id}/track",
    response_model=SourceOut,
    responses={
        404: {"description": "unknown source"},
        409: {"description": "a SLAM log that carries its own truth (CARMEN, sensor folder)"},
        413: {"description": "over the track or upload limit"},
        422: {"description": "not a readable CSV/GPX track, or a bad file name"},
        507: {"description": "the data folder's disk is full"},
    },
)
async def put_track(request: Request, state: StateDep, row: SourceDep, filename: str) -> SourceOut:
    """Attach (or replace) the source's track: a raw CSV/GPX body; validated first.

    For an Intel-style ``.npz`` SLAM log, the body is its truth CSV (``raw_scan_index,x_m,
    y_m,theta_rad``); runs started afterwards measure their error and ATE against it.
    """
    request = limited_request(request, min(state.settings.max_upload_mb, MAX_TRACK_BYTES >> 20))
    require_free_space(state.data_dir, request)
    is_log = row["kind"] not in IMAGE_SOURCES
    truth_csv = is_log and row["codec"] == "intel_raw"
    if is_log and not truth_csv:
        raise HTTPException(409, f"source {row['id']} is a SLAM log: its truth is in the log")
    name = _safe_name(filename, "filename")
    ext = Path(name).suffix.lower()
    if ext not in ((".csv",) if truth_csv else _TRACK_EXTS):
        raise HTTPException(
            422, f"track {name!r}: expected .csv" + ("" if truth_csv else " or .gpx")
        )
    dest = state.source_dir(row["id"])
    tmp = dest / f".track-upload{ext}"
    try:
        with open(tmp, "wb") as out:
            async for chunk in request.stream():
                out.write(chunk)
        try:
            if truth_csv:
                await run_in_threadpool(check_truth_csv, Path(row["path"]), tmp)
            else:
                await run_in_threadpool(read_track, tmp)
        except VizlocError as exc:
            raise HTTPException(422, _reason(exc, dest, {tmp.name: name})) from None
        final = Path(row["path"]).parent / MATCHES_CSV if truth_csv else dest / f"track{ext}"
        tmp.replace(final)
    finally:
        tmp.unlink(missing_ok=True)
    old = row["track_path"]
    if old and Path(old) != final:
        Path(old).unlink(missing_ok=True)
    state.catalog.update_source(row["id"], track_path=str(final))
    new = state.catalog.get_source(row["id"])
    assert new is not None
    return source_out(new, state)


@router.put(
    "/{source_id}/truth",
    response_model=SourceOut,
    responses={
        404: {"description": "unknown source"},
        409: {"description": "a SLAM log (its truth is a track)"},
        413: {"description": "over the track or upload limit"},
        422: {"description": "not a frame,ref_frame CSV or VPR-Bench .npy of this query"},
        507: {"description": "the data folder's disk is full"},
    },
)
async def put_truth(request: Request, state: StateDep, row: SourceDep, filename: str) -> SourceOut:
    """Attach (or replace) the query's truth table: a raw body, a ``frame,ref_frame`` CSV or
    VPR-Bench's ``ground_truth_new.npy`` (:mod:`vizloc.route.truthfiles`), checked against the
    source's frames first (its reference frames against the map when a run starts with
    ``truth: "table"``). A bad file is 422 naming its line; the table before stays."""
    request = limited_request(request, min(state.settings.max_upload_mb, MAX_TRACK_BYTES >> 20))
    require_free_space(state.data_dir, request)
    if row["kind"] not in IMAGE_SOURCES:
        raise HTTPException(409, f"source {row['id']} is a SLAM log: its truth is a track")
    name = _safe_name(filename, "filename")
    ext = Path(name).suffix.lower()
    if ext not in (".csv", ".npy"):
        raise HTTPException(422, f"truth {name!r}: expected a .csv or .npy file")
    dest = state.source_dir(row["id"])
    tmp = dest / f".truth-upload{ext}"
    try:
        with open(tmp, "wb") as out:
            async for chunk in request.stream():
                out.write(chunk)
        try:
            await run_in_threadpool(check_table, tmp, row["frames"])
        except VizlocError as exc:
            raise HTTPException(422, _reason(exc, dest, {tmp.name: name})) from None
        old = stored_table(dest)
        final = dest / f"truth{ext}"
        tmp.replace(final)
        if old is not None and old != final:
            old.unlink(missing_ok=True)
    finally:
        tmp.unlink(missing_ok=True)
    return source_out(row, state)


@router.delete("/{source_id}", status_code=204, responses={404: {}, 409: {"description": "in use"}})
def delete_source(state: StateDep, row: SourceDep) -> Response:
    users = state.catalog.delete_source(row["id"])  # refused, atomically, while in use
    if users:
        raise HTTPException(409, f"source {row['id']} is used by {', '.join(users)}")
    state.forget_source(row["id"])
    shutil.rmtree(state.source_dir(row["id"]), ignore_errors=True)
    return Response(status_code=204)


@router.get(
    "/{source_id}/frames/{index}.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, 404: {}, 409: {"description": "a SLAM log"}},
)
def source_frame(
    state: StateDep,
    row: SourceDep,
    index: int,
    width: Annotated[int | None, Query(ge=8, le=4096)] = None,
) -> Response:
    """One frame of the source as JPEG (a thumbnail with ``?width=``)."""
    data = jpeg_of_frame(state, row, index, width)
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})
