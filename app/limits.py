"""Limits on what a client can make the server hold: body sizes, zip archives, disk space.

* :func:`limited_request` — a request whose body is cut off with **413** once it passes the
  limit (checked on ``Content-Length`` first, then on every chunk, so a chunked or lying body
  is stopped too). Multipart bodies go through it before starlette spools them.
* :func:`require_free_space` — **507** before writing when the data folder's disk cannot hold
  the announced body plus :data:`FREE_SPACE_RESERVE` (the catalogue must stay writable).
  :func:`check_free_space` repeats the check every :data:`FREE_SPACE_EVERY` bytes written.
* :func:`unzip_images` — an image-folder zip extracted flat (no archive path reaches the disk;
  ``..``, absolute and ``C:\\`` names lose their folders), refusing symlink members, archives
  of more than :data:`MAX_ZIP_MEMBERS` images, members that expand more than
  :data:`MAX_ZIP_RATIO` times (a zip bomb: JPEG/PNG data barely deflates), and a total over the
  upload limit (413).
* :func:`install_disk_full_handler` — a write that still fails with ``ENOSPC`` / ``EDQUOT``
  (or SQLite's "database or disk is full") answers **507** naming the data folder instead of
  500; the route's own cleanup has already removed its partial files.
"""

from __future__ import annotations

import errno
import shutil
import sqlite3
import stat
import zipfile
from collections.abc import Callable
from pathlib import Path

from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse
from starlette.types import Message

FREE_SPACE_RESERVE = 16 << 20  # bytes kept free for the catalogue and run stores
FREE_SPACE_EVERY = 8 << 20  # bytes written between two free-space checks
MAX_ZIP_MEMBERS = 200_000
MAX_ZIP_RATIO = 50  # uncompressed / compressed of one member (JPEG/PNG: about 1)
_RATIO_FLOOR = 1 << 20  # members smaller than this are never called bombs
_CHUNK = 1 << 20

_FULL = "the data folder's disk is full"


def too_large(limit_mb: int) -> HTTPException:
    return HTTPException(413, f"upload exceeds {limit_mb} MB")


def limited_request(request: Request, limit_mb: int) -> Request:
    """``request`` with a body limit of ``limit_mb`` MiB (413 past it)."""
    limit = limit_mb << 20
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise too_large(limit_mb)
    seen = 0
    receive = request.receive

    async def counted() -> Message:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                raise too_large(limit_mb)
        return message

    return Request(request.scope, counted)


def require_free_space(folder: Path, request: Request) -> None:
    """507 if the announced body would not fit on ``folder``'s disk (with the reserve)."""
    length = request.headers.get("content-length")
    needed = int(length) if length is not None and length.isdigit() else 0
    free = shutil.disk_usage(folder).free
    if needed + FREE_SPACE_RESERVE > free:
        raise HTTPException(
            507,
            f"{_FULL}: {free >> 20} MiB free, the upload needs {needed >> 20} MiB "
            f"+ {FREE_SPACE_RESERVE >> 20} MiB reserve",
        )


def check_free_space(folder: Path) -> None:
    """507 once ``folder``'s disk is down to the reserve (called while a body streams in)."""
    free = shutil.disk_usage(folder).free
    if free < FREE_SPACE_RESERVE:
        raise HTTPException(507, f"{_FULL}: {free >> 20} MiB left; nothing was kept")


def member_name(name: str) -> str:
    """The last part of a zip member's path, whichever separator the archiver used."""
    return name.replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def unzip_images(
    archive: Path,
    dest: Path,
    is_image: Callable[[str], bool],
    safe_name: Callable[[str], str],
    limit_mb: int,
) -> None:
    """Extract the image members of ``archive`` into the new folder ``dest``, flat.

    Member ``i`` becomes ``dest / f"{i:08d}_{safe_name(base name)}"``. Raises HTTPException
    (422 for a bad archive, 413 past the size limit, 507 if the disk cannot hold it).
    """
    label = archive.name
    try:
        with zipfile.ZipFile(archive) as zf:
            members = [
                m for m in zf.infolist() if not m.is_dir() and is_image(member_name(m.filename))
            ]
            if not members:
                raise HTTPException(422, f"{label}: the zip holds no images")
            if len(members) > MAX_ZIP_MEMBERS:
                raise HTTPException(
                    422, f"{label}: {len(members)} images, the limit is {MAX_ZIP_MEMBERS}"
                )
            check_members(label, members, limit_mb, archive.parent)
            dest.mkdir()
            for i, m in enumerate(members):
                target = dest / f"{i:08d}_{safe_name(member_name(m.filename))}"
                with zf.open(m) as src, open(target, "wb") as out:
                    shutil.copyfileobj(src, out, _CHUNK)
    except zipfile.BadZipFile as exc:
        raise HTTPException(422, f"{label}: not a zip file ({exc})") from None
    except (zipfile.LargeZipFile, NotImplementedError, RuntimeError) as exc:
        # an encrypted member, an unknown compression method, zip64 oddities
        raise HTTPException(422, f"{label}: cannot extract ({exc})") from None
    archive.unlink()


def is_disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    if isinstance(exc, sqlite3.OperationalError):
        return "disk is full" in str(exc) or "disk I/O error" in str(exc)
    return False


def install_disk_full_handler(app: FastAPI) -> None:
    """Answer 507 (not 500) for a write that failed because the disk is full."""

    async def disk_full(request: Request, exc: Exception) -> JSONResponse:
        if not is_disk_full(exc):
            raise exc
        why = exc.strerror if isinstance(exc, OSError) else str(exc)
        return JSONResponse({"detail": f"{_FULL} ({why}); nothing was kept"}, status_code=507)

    app.add_exception_handler(OSError, disk_full)
    app.add_exception_handler(sqlite3.OperationalError, disk_full)


def check_members(label: str, members: list[zipfile.ZipInfo], limit_mb: int, folder: Path) -> None:
    """Refuse archive ``members`` before extracting any: symbolic links and zip bombs (422),
    more than ``limit_mb`` expanded (413), more than ``folder``'s disk holds (507)."""
    total = 0
    for m in members:
        if stat.S_ISLNK(m.external_attr >> 16):
            raise HTTPException(422, f"{label}: member {m.filename!r} is a symbolic link")
        if m.file_size > _RATIO_FLOOR and m.file_size > MAX_ZIP_RATIO * max(m.compress_size, 1):
            raise HTTPException(
                422,
                f"{label}: member {m.filename!r} expands {m.file_size / max(m.compress_size, 1):.0f}"
                f" times (over {MAX_ZIP_RATIO}): a zip bomb",
            )
        total += m.file_size
    if total > limit_mb << 20:
        raise HTTPException(
            413, f"{label}: expands to {total >> 20} MiB, over the {limit_mb} MB limit"
        )
    free = shutil.disk_usage(folder).free
    if total + FREE_SPACE_RESERVE > free:
        raise HTTPException(
            507, f"{_FULL}: {free >> 20} MiB free, {label} expands to {total >> 20} MiB"
        )
