"""The SLAM grid at any step, stored as key snapshots plus per-step deltas in a RunStore.

Every step record (:meth:`vizloc.slam.pf_slam.SlamStep.to_record`) carries the cells that
step changed: ``grid_delta_gaps`` (int32 gaps between sorted flat indices, so that the first
is the index itself and ``index = cumsum(gaps)``) and ``grid_delta_units`` (int16 new values).
A step also carries ``grid_snapshot`` (the whole ``(H, W)`` int16 grid after the step) and
``grid_cell_m`` when its index is a multiple of ``snapshot_every`` or the grid grew (a grown
grid has a new shape and origin, so deltas before it do not apply). All three arrays are
zlib-compressed in the store.

Rebuilding step ``k`` reads back from ``k`` to the nearest snapshot ``s ≤ k`` and writes the
deltas of ``s+1 … k`` into a copy of it: at most ``snapshot_every − 1`` small writes. Because
the log odds are integers, the rebuilt grid equals the live grid exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vizloc.errors import InputError
from vizloc.slam.grid import OccupancyGrid
from vizloc.slam.pf_slam import SlamStep
from vizloc.store import RunStore

SNAPSHOT_KEY = "grid_snapshot"
COMPRESSED = ("grid_snapshot", "grid_delta_gaps", "grid_delta_units")
DEFAULT_SNAPSHOT_EVERY = 50


def append_step(
    store: RunStore,
    step: SlamStep,
    grid: OccupancyGrid,
    snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
) -> int:
    """Append ``step`` (whose delta produced ``grid``) to ``store``; returns the step number."""
    rec: dict[str, Any] = step.to_record()
    k = len(store)
    if step.grid_delta.grew or k % max(1, snapshot_every) == 0:
        rec[SNAPSHOT_KEY] = np.ascontiguousarray(grid.units, dtype=np.int16)
        rec["grid_cell_m"] = float(grid.cell_m)
    return store.append(rec, compress=COMPRESSED)


def _delta_index(rec: dict[str, Any]) -> np.ndarray:
    return np.cumsum(np.asarray(rec["grid_delta_gaps"], dtype=np.int64))


def grid_at(store: RunStore, k: int) -> OccupancyGrid:
    """The grid after step ``k`` (0 ≤ k < len(store)), rebuilt from snapshot + deltas."""
    n = len(store)
    if not 0 <= k < n:
        raise IndexError(f"step {k} outside 0…{n - 1}")
    pending: list[dict[str, Any]] = []
    j = k
    while True:
        rec = store.read(j)
        if SNAPSHOT_KEY in rec and rec[SNAPSHOT_KEY] is not None:
            break
        pending.append(rec)
        j -= 1
        if j < 0:
            raise InputError(store.path, f"no grid snapshot at or before step {k}")
    units = np.array(rec[SNAPSHOT_KEY], dtype=np.int16)
    shape = units.shape
    flat = units.reshape(-1)
    for d in reversed(pending):
        if tuple(d["grid_shape"]) != shape:
            raise InputError(
                store.path, f"step {d['index']}: grid shape changed without a snapshot"
            )
        flat[_delta_index(d)] = np.asarray(d["grid_delta_units"], dtype=np.int16)
    origin = (float(rec["grid_origin_xy_m"][0]), float(rec["grid_origin_xy_m"][1]))
    return OccupancyGrid(units, origin, float(rec["grid_cell_m"]))
