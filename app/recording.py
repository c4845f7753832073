"""The ``.viser`` recording of a run: made once from its stored steps, kept in its folder.

:func:`recording_file` is the dashboard's (``GET /api/runs/{id}/recording.viser`` and the
bundle, through the run's adapter); :func:`record_store` records a run folder's store with no
dashboard state — ``vizloc bundle`` finds it through the ``vizloc.recorders`` entry point
(``pyproject.toml``), since the library has no viser.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from fastapi import HTTPException

from app.catalog import RunRow
from app.kinds import adapter_of
from app.scene_route import record_run
from app.scene_slam import record_slam_run
from app.state import AppState
from vizloc.route.keyframes import load_map
from vizloc.run.store import RunStore

RECORDING = "recording.viser"
_LOCK = threading.Lock()

# a run folder's store → its recording, by kind (the map of a visual run from its inputs)
_RECORDERS: dict[str, Callable[[RunStore, Path], int]] = {
    "visual": lambda store, path: record_run(load_map(store.meta["inputs"]["map"]), store, path),
    "slam": record_slam_run,
}


def record_store(store: RunStore, path: Path) -> int:
    """Write the ``.viser`` recording of the run in ``store`` to ``path``; its frame count."""
    return _RECORDERS[str(store.meta.get("kind", "visual"))](store, path)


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
            adapter_of(row).record(state, row, store, path)
    return path
