"""Helpers shared by the app tests: polling the API until a condition, uploading a drive and
building its map through the API, and Chromium screenshots (the ``browser`` fixture is in
conftest.py).

Screenshots go to ``test-artifacts/`` (git-ignored). Chromium renders WebGL in software
(SwiftShader), flags as in STACK_NOTES; the browser is pointed at 127.0.0.1 only.
"""

from __future__ import annotations

import io
import itertools
import mimetypes
import signal
import struct
import subprocess
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import httpx
import numpy as np

if TYPE_CHECKING:
    from playwright.sync_api import Page

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
FLAGS = [
    "--headless",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--no-sandbox",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
]


# -- the API ---------------------------------------------------------------------------------
def poll(api: httpx.Client, url: str, ok: Callable[[Any], bool], timeout_s: float = 60) -> Any:
    """GET ``url`` every 50 ms until ``ok(body)`` holds; fails with the last body after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        body = api.get(url).json()
        if ok(body):
            return body
        assert time.monotonic() < deadline, f"{url} stuck at {body}"
        time.sleep(0.05)


def wait_status(
    api: httpx.Client, url: str, statuses: str | tuple[str, ...], timeout_s: float = 90
) -> dict[str, Any]:
    """The job at ``url`` once its status is one of ``statuses``; a job that fails while
    something else is waited for fails the test at once."""
    want = (statuses,) if isinstance(statuses, str) else statuses

    def ok(body: dict[str, Any]) -> bool:
        assert body["status"] in want or body["status"] != "failed", body
        return body["status"] in want

    return dict(poll(api, url, ok, timeout_s))


def upload(api: httpx.Client, video: Path, track: Path | None = None) -> dict[str, Any]:
    """POST a video (and its track) to ``/api/sources`` as a form; the catalogued source."""
    files: dict[str, Any] = {"file": (video.name, video.read_bytes(), _mime(video))}
    if track is not None:
        files["track"] = (track.name, track.read_bytes(), _mime(track))
    res = api.post("/api/sources", files=files)
    assert res.status_code == 201, res.text
    return dict(res.json())


def _mime(path: Path) -> str:
    return mimetypes.guess_type(path.name)[0] or "application/octet-stream"


def make_map(
    api: httpx.Client, source_id: str, timeout_s: float = 90, **config: Any
) -> dict[str, Any]:
    """Build a map of ``source_id`` through the API (``config``: the map fields); the done map."""
    res = api.post("/api/maps", json={"source_id": source_id, **config})
    assert res.status_code == 202, res.text
    return wait_status(api, f"/api/maps/{res.json()['id']}", "done", timeout_s)


def map_and_query(api: httpx.Client, drive: Path, **config: Any) -> tuple[str, str]:
    """The generated drive's map and query videos with their tracks uploaded and the map
    built (``config``: its fields): (map id, query source id)."""
    src = upload(api, drive / "map.mp4", drive / "map_track.csv")
    query = upload(api, drive / "query.mp4", drive / "query_track.csv")
    return make_map(api, src["id"], **config)["id"], query["id"]


# -- screenshots -----------------------------------------------------------------------------
def shot(page: Page, name: str) -> Path:
    """A full-page screenshot into ``test-artifacts/name``."""
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path), full_page=True)
    return path


def settled(take: Callable[[], bytes], ok: Callable[[bytes], bool], timeout_s: float = 40) -> bytes:
    """Screenshots ``take()`` a second apart until ``ok`` holds (software WebGL is slow); the
    last one after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        time.sleep(1.0)
        png = take()
        if ok(png) or time.monotonic() > deadline:
            return png


def decode(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a PNG"
    return img.astype(np.int32)


def non_background_fraction(png: bytes) -> float:
    """Fraction of pixels that differ clearly from the most common colour."""
    flat = decode(png).reshape(-1, 3)
    keys = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    values, counts = np.unique(keys, return_counts=True)
    bg = values[np.argmax(counts)]
    bg_rgb = np.array([(bg >> 16) & 255, (bg >> 8) & 255, bg & 255])
    return float(np.mean(np.abs(flat - bg_rgb).sum(axis=1) > 30))


def changed_fraction(a: bytes, b: bytes) -> float:
    ia, ib = decode(a), decode(b)
    return float(np.mean(np.abs(ia - ib).sum(axis=2) > 30))


def png_header_only(w: int, h: int) -> bytes:
    """A valid 1-bit grey PNG of ``w``×``h`` whose pixel data deflates to almost nothing."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    z = zlib.compressobj(9)
    row = b"\0" * (1 + (w + 7) // 8)
    idat = b"".join(z.compress(row) for _ in range(h)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def zipped(members: dict[str, bytes], method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def interruptible_popen(args: list[str], **kw: Any) -> subprocess.Popen[Any]:
    """``subprocess.Popen`` of a child that takes Ctrl-C as from a terminal: SIGINT is reset to
    its default disposition in the child. A test run started in the background (CI) has SIGINT
    ignored, which children inherit, and Python then never raises KeyboardInterrupt."""
    return subprocess.Popen(
        args, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **kw
    )


def count_then_mark(path: str) -> Iterator[int]:
    """Yields 0, 1, 2, … for ever; writes ``path`` when closed (a child's clean-up, seen from
    outside)."""
    try:
        yield from itertools.count()
    finally:
        Path(path).write_text("closed")


def counted_items(path: str, n: int, size: int) -> Iterator[bytes]:
    """``n`` items of ``size`` bytes (item i filled with i % 256); writes to ``path`` how many
    it has handed over so far (how far a child ran ahead of its reader, seen from outside)."""
    for i in range(n):
        yield bytes([i % 256]) * size
        Path(path).write_text(str(i + 1))
