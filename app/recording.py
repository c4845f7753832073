"""The ``.viser`` recording of a run: made once from its stored steps, kept in its folder.

:func:`recording_file` is the dashboard's (``GET /api/runs/{id}/recording.viser`` and the
bundle, through the run's adapter); :func:`record_store` records a run folder's store with no
dashboard state — ``vizloc bundle`` finds it through the ``vizloc.recorders`` entry point
(``pyproject.toml``), since the library has no viser.

The number of frames a recording holds is kept beside it (``recording.viser.json``), so a
bundle made from a recording kept by an earlier request says it. A recording kept without that
file (made before it was written) has its count read from the recording itself: viser's file
starts with a msgpack header whose ``durationSeconds`` is the frames' sleeps, ``1 / fps`` each
(:func:`app.scene.record_steps`, at :data:`app.scene.RECORD_FPS`).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import zstandard
from fastapi import HTTPException

from app.catalog import RunRow
from app.kinds import adapter_of
from app.scene import RECORD_FPS
from app.scene_route import record_run
from app.scene_slam import record_slam_run
from app.state import AppState
from vizloc.route.keyframes import load_map
from vizloc.run.store import RunStore

RECORDING = "recording.viser"
_LOCK = threading.Lock()
_HEADER_MAX = 64 << 20  # a header longer than this is no recording of ours

# a run folder's store → its recording, by kind (the map of a visual run from its inputs)
_RECORDERS: dict[str, Callable[[RunStore, Path], int]] = {
    "visual": lambda store, path: record_run(load_map(store.meta["inputs"]["map"]), store, path),
    "slam": record_slam_run,
}


def record_store(store: RunStore, path: Path) -> int:
    """Write the ``.viser`` recording of the run in ``store`` to ``path``; its frame count."""
    return _RECORDERS[str(store.meta.get("kind", "visual"))](store, path)


def frames_path(recording: Path) -> Path:
    """Where the frame count of ``recording`` is kept (``recording.viser.json``)."""
    return recording.with_name(recording.name + ".json")


def keep_frames(recording: Path, frames: int, steps: int | None) -> None:
    """Write the frame count beside ``recording`` (atomically; ``steps``: the run's steps
    recorded, None when not known)."""
    side = frames_path(recording)
    tmp = side.with_name(f".{side.name}.partial")
    tmp.write_text(json.dumps({"frames": frames, "steps": steps, "fps": RECORD_FPS}) + "\n")
    tmp.replace(side)


def header_of(recording: Path) -> dict[str, Any]:
    """The msgpack header of a ``.viser`` file (its messages included; the binary buffers after
    it are not read): a zstd stream of [8-byte header length][header][buffers], after the
    8-byte uncompressed size."""
    with open(recording, "rb") as fh:
        fh.read(8)
        with zstandard.ZstdDecompressor().stream_reader(fh) as z:
            n = int.from_bytes(z.read(8), "little")
            if not 0 < n <= _HEADER_MAX:
                raise ValueError(f"{recording.name}: not a .viser recording (header {n} bytes)")
            data = b""
            while len(data) < n and (chunk := z.read(n - len(data))):
                data += chunk
    header = msgspec.msgpack.decode(data)
    if not isinstance(header, dict) or "durationSeconds" not in header:
        raise ValueError(f"{recording.name}: not a .viser recording")
    return header


def recording_frames(recording: Path) -> int:
    """The frames of a kept recording: from the file beside it, else from the recording's own
    duration (and then kept beside it)."""
    side = frames_path(recording)
    try:
        return int(json.loads(side.read_text(encoding="utf-8"))["frames"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    frames = round(float(header_of(recording)["durationSeconds"]) * RECORD_FPS)
    keep_frames(recording, frames, None)
    return frames


def recording_file(state: AppState, row: RunRow) -> Path:
    """The run's recording in its folder, made on first call after the run ended; 409 when the
    run is still computing, has no steps, or the 3-D view is disabled."""
    if row["status"] not in ("done", "failed", "interrupted"):
        raise HTTPException(409, f"run {row['id']} is {row['status']}: record it once it ends")
    if not state.settings.viser:
        raise HTTPException(409, "the 3-D view is disabled (VIZLOC_VISER=false)")
    path = state.run_dir(row["id"]) / RECORDING
    with _LOCK:
        if not path.is_file():
            store = state.store(row["id"])
            if store is None or len(store) == 0:
                raise HTTPException(409, f"run {row['id']} has no steps")
            frames = adapter_of(row).record(state, row, store, path)
            keep_frames(path, frames, len(store))
    return path
