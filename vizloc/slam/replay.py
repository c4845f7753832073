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

from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from vizloc.errors import InputError
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig, OccupancyGrid, beam_endpoints, probability_image
from vizloc.slam.pf_slam import SlamStep
from vizloc.slam.types import ScanInput

SNAPSHOT_KEY = "grid_snapshot"
SCAN_KEYS = ("scan_ranges_m", "scan_angles_rad", "scan_valid")
GRID_FIELDS = (SNAPSHOT_KEY, "grid_delta_gaps", "grid_delta_units")  # what grid_at decodes
COMPRESSED = ("grid_snapshot", "grid_delta_gaps", "grid_delta_units", *SCAN_KEYS)
DEFAULT_SNAPSHOT_EVERY = 50


def step_record(
    step: SlamStep,
    grid: OccupancyGrid,
    k: int,
    snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
    scan: ScanInput | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The store record of ``step``, step ``k`` of its run, whose delta produced ``grid``.

    It holds the grid snapshot when ``k`` is a multiple of ``snapshot_every`` or the grid grew,
    the scan (:func:`scan_fields`) when given, and ``extra`` fields, which may not replace the
    step's own. Store it with ``compress=COMPRESSED``.
    """
    rec: dict[str, Any] = step.to_record()
    more = dict(extra or {})
    if scan is not None:
        more.update(scan_fields(scan))
    clash = sorted(set(more) & set(rec))
    if clash:
        raise ValueError(f"extra fields would replace the step's own: {clash}")
    rec.update(more)
    if step.grid_delta.grew or k % max(1, snapshot_every) == 0:
        rec[SNAPSHOT_KEY] = np.ascontiguousarray(grid.units, dtype=np.int16)
        rec["grid_cell_m"] = float(grid.cell_m)
    return rec


def append_step(
    store: RunStore,
    step: SlamStep,
    grid: OccupancyGrid,
    snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
    extra: Mapping[str, Any] | None = None,
) -> int:
    """Append ``step`` (whose delta produced ``grid``) to ``store``; returns the step number."""
    rec = step_record(step, grid, len(store), snapshot_every, extra=extra)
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
        rec = store.read(j, fields=GRID_FIELDS)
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


def scan_fields(scan: ScanInput) -> dict[str, Any]:
    """The scan of a step as extra record fields (``(B,)`` ranges, angles, valid; max range)."""
    return {
        "scan_ranges_m": np.asarray(scan.ranges_m, dtype=np.float32),
        "scan_angles_rad": np.asarray(scan.angles_rad, dtype=np.float32),
        "scan_valid": np.asarray(scan.valid, dtype=np.uint8),
        "scan_max_range_m": float(scan.max_range_m),
    }


def scan_world(rec: Mapping[str, Any], pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beam end points ``(B, 2)`` in the map frame of a record's scan seen from ``pose`` ``(3,)``,
    and ``(B,)`` bool hits. A beam without a return ends at ``scan_max_range_m``.

    Raises KeyError when the record holds no scan (stores written without :func:`scan_fields`).
    """
    ranges = np.asarray(rec["scan_ranges_m"], dtype=np.float64)
    hit = np.asarray(rec["scan_valid"], dtype=bool)
    max_r = float(rec["scan_max_range_m"])
    r = np.where(hit, ranges, max_r)
    r = np.where(np.isfinite(r), np.minimum(r, max_r), max_r)
    ends = beam_endpoints(np.asarray(pose, dtype=np.float64), r, rec["scan_angles_rad"])
    return ends, hit


@lru_cache(maxsize=8)
def image_lut(cfg: GridConfig) -> np.ndarray:
    """``(max_units − min_units + 1,)`` uint8: the probability image value of every unit."""
    units = np.arange(cfg.min_units, cfg.max_units + 1, dtype=np.int16)[None, :]
    lut = probability_image(OccupancyGrid(units, (0.0, 0.0), cfg.cell_m), cfg)[0]
    lut.flags.writeable = False
    return lut


def grid_image(grid: OccupancyGrid, cfg: GridConfig) -> np.ndarray:
    """:func:`vizloc.slam.grid.probability_image` by table look-up (the same values, many times
    faster): ``(H, W)`` uint8, north up, free white, occupied black, unknown grey."""
    lut = image_lut(cfg)
    units = np.clip(grid.units[::-1], cfg.min_units, cfg.max_units)
    if lut.size <= 256:  # OpenCV's 8-bit table look-up
        idx8 = (units - np.int16(cfg.min_units)).astype(np.uint8)
        table = np.zeros(256, np.uint8)
        table[: lut.size] = lut
        return np.ascontiguousarray(cv2.LUT(idx8, table))
    return np.ascontiguousarray(lut[(units - np.int16(cfg.min_units)).astype(np.intp)])


def _png_params() -> list[int]:
    """PNG options for grid images: deflate level 1 with run-length matching and no row
    filter. A grid image is a few dozen grey levels in long runs: against OpenCV's default
    (adaptive filters, level 1) this encodes an 1800 × 1800 grid ~3× faster (13 against 41 ms)
    into a smaller file (285 against 411 kB). PNG is lossless: the pixels are the same."""
    params = [
        cv2.IMWRITE_PNG_COMPRESSION,
        1,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV ≥ 4.11
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    return params


PNG_PARAMS = _png_params()


def grid_png(img: np.ndarray) -> bytes:
    """A grid image (:func:`grid_image`, ``(H, W)`` uint8) as PNG bytes, encoded fast."""
    ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
    if not ok:
        raise ValueError(f"PNG encoding of a {img.shape} {img.dtype} image failed")
    return buf.tobytes()


def known_part(grid: OccupancyGrid) -> OccupancyGrid:
    """The smallest part of ``grid`` holding every known cell (units ≠ 0), at least 1×1, with
    its own origin (a view of the same cells)."""
    known = grid.units != 0
    rows = np.flatnonzero(known.any(axis=1))
    cols = np.flatnonzero(known.any(axis=0))
    if rows.size == 0:
        return OccupancyGrid(grid.units[:1, :1], grid.origin_xy_m, grid.cell_m)
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    origin = (grid.origin_xy_m[0] + c0 * grid.cell_m, grid.origin_xy_m[1] + r0 * grid.cell_m)
    return OccupancyGrid(grid.units[r0:r1, c0:c1], origin, grid.cell_m)
