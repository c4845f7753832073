"""Log-odds occupancy grid with Bresenham ray updates, vectorised over beams.

Cell ``(row, col) = (iy, ix)`` covers world ``x ∈ [ox + ix·c, ox + (ix+1)·c)``,
``y ∈ [oy + iy·c, oy + (iy+1)·c)`` with ``(ox, oy) = origin_xy_m`` and ``c = cell_m``; rows grow
with +y (flip vertically to draw north-up).

Log odds are stored as integers: ``l = log_odds_unit · units`` (int16). One scan update
(Thrun et al., *Probabilistic Robotics*, §9.2, with the seed's 2:1 occupied:free ratio)::

    l(c) ← clip(l(c) − free_units,     min_units, max_units)   every cell a beam passes
    l(c) ← clip(l(c) + occupied_units, min_units, max_units)   the end cell of a beam with a return

Each cell is updated at most once per scan (a hit wins over a pass). Beams without a return
(``valid`` False, or range ≥ ``max_range_m``) clear free space up to ``min(max_range_m,
free_ray_max_m)`` and mark nothing. Integer units make the grid exact to replay from deltas.

Rays are traced with Bresenham's integer line (J. E. Bresenham, IBM Systems Journal 4(1), 1965):
along the major axis one cell per step, the minor offset is ``⌊(2 k m + L) / (2 L)⌋`` (round half
up) for step ``k``, major length ``L`` and minor length ``m``; all beams of a scan at once, as a
``(B, L_max)`` array.

The grid grows when a ray leaves it: it is padded by whole chunks of ``grow_chunk_m`` on the
side that overflowed, the origin moving by whole cells.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from vizloc.errors import ConfigError
from vizloc.slam.types import ScanInput


@dataclass(frozen=True)
class GridConfig:
    """Cell size, integer log-odds increments and clipping (``l = log_odds_unit · units``)."""

    cell_m: float = 0.05
    log_odds_unit: float = 0.1
    occupied_units: int = 8
    free_units: int = 4
    min_units: int = -100
    max_units: int = 100
    free_ray_max_m: float = 30.0
    initial_size_m: float = 20.0
    grow_chunk_m: float = 10.0

    def __post_init__(self) -> None:
        positive = ("cell_m", "log_odds_unit", "free_ray_max_m", "initial_size_m", "grow_chunk_m")
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(name, f"must be a finite number > 0, got {value!r}")
        for name in ("occupied_units", "free_units"):
            value = getattr(self, name)
            if int(value) != value or not 0 <= value <= 1000:
                raise ConfigError(name, f"must be an integer in [0, 1000], got {value!r}")
        if not -32000 <= self.min_units < 0 < self.max_units <= 32000:
            raise ConfigError("min_units", "need -32000 ≤ min_units < 0 < max_units ≤ 32000")


@dataclass(frozen=True)
class OccupancyGrid:
    """A log-odds grid value. ``units``: ``(H, W)`` int16; never mutated after construction."""

    units: np.ndarray
    origin_xy_m: tuple[float, float]
    cell_m: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.units.shape[0]), int(self.units.shape[1]))

    def cell_of(self, xy_m: np.ndarray) -> np.ndarray:
        """Integer cells ``(..., 2)`` as ``(ix, iy)`` of world points ``(..., 2)``."""
        xy = np.asarray(xy_m, dtype=np.float64)
        origin = np.asarray(self.origin_xy_m)
        return np.floor((xy - origin) / self.cell_m).astype(np.int64)

    def center_of(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """World centres ``(..., 2)`` of cells."""
        x = self.origin_xy_m[0] + (np.asarray(ix) + 0.5) * self.cell_m
        y = self.origin_xy_m[1] + (np.asarray(iy) + 0.5) * self.cell_m
        return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class GridDelta:
    """The cells one update changed: flat indices into the (possibly grown) new grid.

    ``index``: ``(K,)`` int32 sorted row-major indices; ``units``: ``(K,)`` int16 new values.
    ``grew`` is True when the grid changed shape or origin (then the delta alone cannot be
    applied to the previous grid).
    """

    index: np.ndarray
    units: np.ndarray
    shape: tuple[int, int]
    origin_xy_m: tuple[float, float]
    grew: bool


def empty_grid(cfg: GridConfig, center_xy_m: tuple[float, float] = (0.0, 0.0)) -> OccupancyGrid:
    """A square unknown grid of ``initial_size_m`` centred on ``center_xy_m``."""
    n = int(np.ceil(cfg.initial_size_m / cfg.cell_m))
    origin = (center_xy_m[0] - n * cfg.cell_m / 2.0, center_xy_m[1] - n * cfg.cell_m / 2.0)
    return OccupancyGrid(np.zeros((n, n), dtype=np.int16), origin, cfg.cell_m)


def bresenham(
    x0: int, y0: int, x1: np.ndarray, y1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells of the lines from ``(x0, y0)`` to each ``(x1[b], y1[b])``, both ends included.

    Returns ``(xs, ys, offsets)``: the cells of every beam one after the other, beam ``b``'s
    being ``xs[offsets[b]:offsets[b + 1]]`` (``ys`` likewise), its end cell last; ``offsets``
    is ``(B + 1,)``. (Ragged, not padded to the longest beam: a scan's ranges vary a lot.)
    """
    x1 = np.asarray(x1, dtype=np.int64).reshape(-1)
    y1 = np.asarray(y1, dtype=np.int64).reshape(-1)
    dx, dy = x1 - x0, y1 - y0
    adx, ady = np.abs(dx), np.abs(dy)
    length = np.maximum(adx, ady)
    offsets = np.zeros(length.size + 1, dtype=np.int64)
    np.cumsum(length + 1, out=offsets[1:])
    beam = np.repeat(np.arange(length.size), length + 1)
    k = (np.arange(offsets[-1]) - offsets[beam]).astype(np.float64)
    # step k moves round-half-up(k·|d|/L) cells along each axis (k along the major one), away
    # from the start: floor((k·|d|)/L + ½) in float64 is exact (a quotient of integers this
    # small is never within an ulp of a half) and far faster than integer floor division
    denom = np.maximum(length, 1).astype(np.float64)[beam]
    off_x = np.floor(k * adx[beam] / denom + 0.5).astype(np.int64)
    off_y = np.floor(k * ady[beam] / denom + 0.5).astype(np.int64)
    xs = x0 + np.sign(dx)[beam] * off_x
    ys = y0 + np.sign(dy)[beam] * off_y
    return xs, ys, offsets


def beam_endpoints(pose: np.ndarray, ranges_m: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """World endpoints ``(B, 2)`` of beams ``(B,)`` from a sensor at ``pose`` ``(3,)``."""
    a = pose[2] + np.asarray(angles_rad, dtype=np.float64)
    r = np.asarray(ranges_m, dtype=np.float64)
    return np.stack([pose[0] + r * np.cos(a), pose[1] + r * np.sin(a)], axis=-1)


def _grown(grid: OccupancyGrid, lo: np.ndarray, hi: np.ndarray, cfg: GridConfig) -> OccupancyGrid:
    """``grid`` padded (whole chunks) so that cells ``lo..hi`` (``(ix, iy)``) fit."""
    h, w = grid.shape
    chunk = max(1, round(cfg.grow_chunk_m / cfg.cell_m))

    def pad(need: int) -> int:
        return 0 if need <= 0 else int(np.ceil(need / chunk)) * chunk

    left, bottom = pad(-int(lo[0])), pad(-int(lo[1]))
    right, top = pad(int(hi[0]) - (w - 1)), pad(int(hi[1]) - (h - 1))
    if left == right == bottom == top == 0:
        return grid
    units = np.pad(grid.units, ((bottom, top), (left, right)))
    origin = (grid.origin_xy_m[0] - left * grid.cell_m, grid.origin_xy_m[1] - bottom * grid.cell_m)
    return OccupancyGrid(units, origin, grid.cell_m)


def _scan_cells(
    grid: OccupancyGrid,
    pose: np.ndarray,
    ranges_m: np.ndarray,
    angles_rad: np.ndarray,
    valid: np.ndarray,
    max_range_m: float,
    cfg: GridConfig,
) -> tuple[OccupancyGrid, np.ndarray, np.ndarray]:
    """The grid (grown if a ray leaves it) and the flat indices of the cells one scan passes
    (``free``) and ends in (``occupied``); a cell may repeat."""
    pose = np.asarray(pose, dtype=np.float64)
    r = np.asarray(ranges_m, dtype=np.float64)
    hit = np.asarray(valid, dtype=bool) & np.isfinite(r) & (r < max_range_m) & (r > 0)
    free_len = min(float(max_range_m), cfg.free_ray_max_m)
    r_used = np.where(hit, r, free_len)
    ends = beam_endpoints(pose, r_used, angles_rad)
    start = grid.cell_of(pose[:2])
    end_cells = grid.cell_of(ends)
    pts = np.vstack([end_cells, start[None, :]])
    grown = _grown(grid, pts.min(axis=0), pts.max(axis=0), cfg)
    if grown is not grid:
        start = grown.cell_of(pose[:2])
        end_cells = grown.cell_of(ends)
    w = grown.shape[1]
    xs, ys, offsets = bresenham(int(start[0]), int(start[1]), end_cells[:, 0], end_cells[:, 1])
    flat = ys * w + xs
    free = np.ones(flat.size, dtype=bool)
    free[offsets[1:][hit] - 1] = False  # a hit beam's end cell is occupied, not free
    free_idx = flat[free]
    occ_idx = (end_cells[:, 1] * w + end_cells[:, 0])[hit]
    return grown, free_idx, occ_idx


def integrate_scan(
    grid: OccupancyGrid,
    pose: np.ndarray,
    ranges_m: np.ndarray,
    angles_rad: np.ndarray,
    valid: np.ndarray,
    max_range_m: float,
    cfg: GridConfig,
) -> tuple[OccupancyGrid, GridDelta]:
    """Add one scan seen from ``pose`` ``(3,)``; returns the new grid and the changed cells.

    ``ranges_m``, ``angles_rad``, ``valid``: ``(B,)``. The input grid is not modified.
    """
    grown, free_idx, occ_idx = _scan_cells(
        grid, pose, ranges_m, angles_rad, valid, max_range_m, cfg
    )
    h, w = grown.shape
    old = grown.units.reshape(-1)
    new = old.copy()
    lo, hi = cfg.min_units, cfg.max_units
    new[free_idx] = np.clip(old[free_idx].astype(np.int32) - cfg.free_units, lo, hi)
    new[occ_idx] = np.clip(old[occ_idx].astype(np.int32) + cfg.occupied_units, lo, hi)
    new_grid = OccupancyGrid(new.reshape(h, w), grown.origin_xy_m, grown.cell_m)

    touched = np.concatenate([free_idx, occ_idx])
    if touched.size:
        cand = np.unique(touched)
        changed = cand[new[cand] != old[cand]]
    else:
        changed = touched
    delta = GridDelta(
        index=changed.astype(np.int32),
        units=new[changed].astype(np.int16),
        shape=(h, w),
        origin_xy_m=grown.origin_xy_m,
        grew=grown is not grid,
    )
    return new_grid, delta


def integrate_scans(
    grid: OccupancyGrid,
    scans: Iterable[ScanInput],
    poses: Iterable[np.ndarray],
    cfg: GridConfig,
) -> OccupancyGrid:
    """Every scan integrated at its pose in order, exactly as repeated :func:`integrate_scan`,
    without the per-scan copy and delta (for redrawing a map). ``grid`` is not modified."""
    cur = OccupancyGrid(grid.units.copy(), grid.origin_xy_m, grid.cell_m)
    lo, hi = cfg.min_units, cfg.max_units
    for scan, pose in zip(scans, poses, strict=True):
        grown, free_idx, occ_idx = _scan_cells(
            cur, pose, scan.ranges_m, scan.angles_rad, scan.valid, scan.max_range_m, cfg
        )
        flat = grown.units.reshape(-1)
        occ = np.clip(flat[occ_idx].astype(np.int32) + cfg.occupied_units, lo, hi)
        flat[free_idx] = np.clip(flat[free_idx].astype(np.int32) - cfg.free_units, lo, hi)
        flat[occ_idx] = occ
        cur = grown
    return cur


def apply_delta(units: np.ndarray, delta: GridDelta) -> None:
    """Write a delta into ``units`` ``(H, W)`` int16 in place (same shape as the delta's grid)."""
    units.reshape(-1)[delta.index] = delta.units


def probability(grid: OccupancyGrid, cfg: GridConfig) -> np.ndarray:
    """Occupancy probability ``(H, W)`` float32: ``p = 1 − 1 / (1 + exp(l))``."""
    lo = grid.units.astype(np.float32) * np.float32(cfg.log_odds_unit)
    return (1.0 - 1.0 / (1.0 + np.exp(lo))).astype(np.float32)


def probability_image(grid: OccupancyGrid, cfg: GridConfig) -> np.ndarray:
    """``(H, W)`` uint8 image, north up: free white, occupied black, unknown grey (128)."""
    img = np.round(255.0 * (1.0 - probability(grid, cfg))).astype(np.uint8)
    return np.ascontiguousarray(img[::-1])


def free_space_image(grid: OccupancyGrid) -> np.ndarray:
    """Binary free-space map ``(H, W)`` uint8, north up: 255 where the cell is free (l < 0)."""
    img = np.where(grid.units < 0, 255, 0).astype(np.uint8)
    return np.ascontiguousarray(img[::-1])


def map_from_poses(
    scans: Iterable[ScanInput], poses: Iterable[np.ndarray], cfg: GridConfig
) -> OccupancyGrid:
    """Mapping with known poses: integrate each scan at its pose ``(3,)`` (e.g. the truth)."""
    grid = empty_grid(cfg)
    for scan, pose in zip(scans, poses, strict=True):
        grid, _ = integrate_scan(
            grid,
            np.asarray(pose),
            scan.ranges_m,
            scan.angles_rad,
            scan.valid,
            scan.max_range_m,
            cfg,
        )
    return grid
