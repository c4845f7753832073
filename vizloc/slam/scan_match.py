"""Scan-to-map correlation over a (dx, dy, dyaw) window, vectorised over particles × shifts × beams.

The map is turned into a likelihood field (Thrun et al., *Probabilistic Robotics*, §6.4): with
``d(c)`` the distance from cell ``c`` to the nearest occupied cell (``units ≥
occupied_min_units``), ``F(c) = round(255 · exp(−d(c)² / (2 σ²)))`` (uint8). The correlation of a
scan with endpoints ``e_b`` (body frame, returns only) at pose ``(x, y, θ)`` shifted by
``(i·s_xy, j·s_xy, k·s_yaw)`` is::

    C_p(i, j, k) = Σ_b F( cell( (x, y) + R(θ + k·s_yaw) e_b ) + (i, j) )

the seed's "map correlation" with a smoothed map. With ``refine``, the best shift is refined
below the step on each axis by a parabola through the peak and its two neighbours. Translations are whole cells
(``s_xy = step_xy_cells · cell_m``), so each (particle, yaw) pair needs one rotation and the
translations are index offsets: the whole window is one gather of ``N·Y·S²·B`` field values.

The best shift per particle is returned; :mod:`vizloc.slam.pf_slam` moves the particle there and
weights it by ``exp(β · C_best / 255)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vizloc.errors import ConfigError
from vizloc.slam.grid import OccupancyGrid


@dataclass(frozen=True)
class MatchConfig:
    """The search window and the likelihood field."""

    shifts_xy: int = 9
    step_xy_cells: int = 1
    shifts_yaw: int = 9
    step_yaw_rad: float = 0.01
    sigma_m: float = 0.1
    occupied_min_units: int = 1
    beam_stride: int = 1
    refine: bool = False

    def __post_init__(self) -> None:
        for name in ("shifts_xy", "shifts_yaw"):
            v = getattr(self, name)
            if int(v) != v or v < 1 or v % 2 == 0:
                raise ConfigError(name, f"must be an odd integer ≥ 1, got {v!r}")
        for name in ("step_xy_cells", "beam_stride", "occupied_min_units"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ConfigError(name, f"must be an integer ≥ 1, got {v!r}")
        for name in ("step_yaw_rad", "sigma_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(name, f"must be a finite number > 0, got {v!r}")

    def xy_offsets_cells(self) -> np.ndarray:
        """``(S,)`` int64 cell offsets, centred on 0."""
        h = self.shifts_xy // 2
        return np.arange(-h, h + 1, dtype=np.int64) * self.step_xy_cells

    def yaw_offsets_rad(self) -> np.ndarray:
        """``(Y,)`` float64 yaw offsets, centred on 0."""
        h = self.shifts_yaw // 2
        return np.arange(-h, h + 1, dtype=np.float64) * self.step_yaw_rad


@dataclass(frozen=True)
class LikelihoodField:
    """``field``: ``(H, W)`` uint8 over cells ``[col0, col0+W) × [row0, row0+H)`` of a grid."""

    field: np.ndarray
    col0: int
    row0: int
    origin_xy_m: tuple[float, float]
    cell_m: float


@dataclass(frozen=True)
class MatchResult:
    """Best shift of each particle: ``shift`` ``(N, 3)`` (dx_m, dy_m, dyaw_rad, world frame),
    ``score`` ``(N,)`` the correlation there, ``scores`` ``(N, Y, S, S)`` the whole window
    (axes: yaw, dy, dx)."""

    shift: np.ndarray
    score: np.ndarray
    scores: np.ndarray


def distance_map(
    grid: OccupancyGrid, cfg: MatchConfig, window: tuple[int, int, int, int] | None = None
) -> tuple[np.ndarray, tuple[int, int]]:
    """Distance in cells ``(H', W')`` float32 to the nearest occupied cell, over the grid cells
    ``window = (col0, row0, col1, row1)`` (exclusive ends; may extend past the grid, where the
    map is unknown); ``inf``-like (1e6) where there is no obstacle at all. Default: whole grid."""
    h, w = grid.shape
    c0, r0, c1, r1 = window if window is not None else (0, 0, w, h)
    occ = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
    gc0, gr0, gc1, gr1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
    if gc1 > gc0 and gr1 > gr0:
        sub = grid.units[gr0:gr1, gc0:gc1] >= cfg.occupied_min_units
        occ[gr0 - r0 : gr1 - r0, gc0 - c0 : gc1 - c0] = sub
    if not occ.any():
        return np.full(occ.shape, 1e6, dtype=np.float32), (c0, r0)
    dist = cv2.distanceTransform(np.where(occ > 0, 0, 255).astype(np.uint8), cv2.DIST_L2, 5)
    return dist, (c0, r0)


def field_from_distance(dist_cells: np.ndarray, cell_m: float, sigma_m: float) -> np.ndarray:
    """``round(255 · exp(−(d · cell_m)² / (2 σ²)))`` as uint8, same shape as ``dist_cells``."""
    k = np.float32(-0.5 * (cell_m / sigma_m) ** 2)
    d = np.minimum(dist_cells, np.float32(1e3))
    return np.round(cv2.exp((d * d) * k) * 255.0).astype(np.uint8)


def likelihood_field(
    grid: OccupancyGrid, cfg: MatchConfig, window: tuple[int, int, int, int] | None = None
) -> LikelihoodField:
    """The field of the grid cells ``window`` (see :func:`distance_map`). Default: whole grid."""
    dist, (c0, r0) = distance_map(grid, cfg, window)
    field = field_from_distance(dist, grid.cell_m, cfg.sigma_m)
    return LikelihoodField(field, c0, r0, grid.origin_xy_m, grid.cell_m)


def scan_points(
    ranges_m: np.ndarray, angles_rad: np.ndarray, keep: np.ndarray, stride: int = 1
) -> np.ndarray:
    """Body-frame endpoints ``(B', 2)`` of the beams where ``keep``, every ``stride``-th beam."""
    r = np.asarray(ranges_m, dtype=np.float64)[::stride]
    a = np.asarray(angles_rad, dtype=np.float64)[::stride]
    k = np.asarray(keep, dtype=bool)[::stride]
    return np.stack([r[k] * np.cos(a[k]), r[k] * np.sin(a[k])], axis=-1)


def endpoint_cells(
    poses: np.ndarray,
    points: np.ndarray,
    yaw_offsets: np.ndarray,
    origin_xy_m: tuple[float, float],
    cell_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Grid cells ``(ix, iy)``, each ``(N, Y, B)`` int64, of body points ``(B, 2)`` seen from
    poses ``(N, 3)`` rotated by each yaw offset ``(Y,)``."""
    th = poses[:, 2:3] + yaw_offsets[None, :]  # (N, Y)
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    px, py = points[None, None, :, 0], points[None, None, :, 1]
    wx = poses[:, 0, None, None] + c * px - s * py
    wy = poses[:, 1, None, None] + s * px + c * py
    ix = np.floor((wx - origin_xy_m[0]) / cell_m).astype(np.int64)
    iy = np.floor((wy - origin_xy_m[1]) / cell_m).astype(np.int64)
    return ix, iy


def field_reach_cells(sigma_m: float, cell_m: float) -> int:
    """Cells from an obstacle beyond which the field (:func:`field_from_distance`) is 0."""
    return int(np.ceil(sigma_m * np.sqrt(2.0 * np.log(510.0)) / cell_m))


def match_window(
    poses: np.ndarray,
    points: np.ndarray,
    cell_m: float,
    origin_xy_m: tuple[float, float],
    cfg: MatchConfig,
    before: MatchConfig | None = None,
) -> tuple[int, int, int, int]:
    """Grid-cell window ``(col0, row0, col1, row1)`` holding every shifted endpoint of every
    pose ``(N, 3)`` (after the shifts of a search ``before`` this one too, e.g. a coarse
    centring), plus the reach of the widest field read off it, so that the field at every
    endpoint is the whole map's.

    The endpoints' box is the poses' box plus the box of the body points rotated over the
    poses' yaw span and the window's (sampled every 0.05 rad, plus the arcs' bulge past the
    samples): a scan's end points fill about a fifth of the square of its longest beam."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    extra_cells, extra_yaw_rad, sigma = 0, 0.0, cfg.sigma_m
    if before is not None:
        extra_cells = int(before.xy_offsets_cells().max())
        extra_yaw_rad = float(before.yaw_offsets_rad().max())
        sigma = max(sigma, before.sigma_m)
    margin = int(cfg.xy_offsets_cells().max()) + extra_cells + field_reach_cells(sigma, cell_m)
    margin += 2
    lo = poses[:, :2].min(axis=0)
    hi = poses[:, :2].max(axis=0)
    if points.size:
        reach = float(np.hypot(points[:, 0], points[:, 1]).max())
        rel = (poses[:, 2] - poses[0, 2] + np.pi) % (2 * np.pi) - np.pi
        half = float(cfg.yaw_offsets_rad().max()) + extra_yaw_rad
        a0 = poses[0, 2] + rel.min() - half
        a1 = poses[0, 2] + rel.max() + half
        if a1 - a0 >= np.pi / 2:
            lo, hi = lo - reach, hi + reach
        else:
            n = max(2, int(np.ceil((a1 - a0) / 0.05)) + 1)
            a = np.linspace(a0, a1, n)[:, None]
            c, s = np.cos(a), np.sin(a)
            wx = c * points[None, :, 0] - s * points[None, :, 1]
            wy = s * points[None, :, 0] + c * points[None, :, 1]
            bulge = reach * (1.0 - np.cos(0.5 * (a1 - a0) / (n - 1)))
            lo = lo + np.array([wx.min(), wy.min()]) - bulge
            hi = hi + np.array([wx.max(), wy.max()]) + bulge
    c_lo = np.floor((lo - np.asarray(origin_xy_m)) / cell_m)
    c_hi = np.ceil((hi - np.asarray(origin_xy_m)) / cell_m)
    return (
        int(c_lo[0]) - margin,
        int(c_lo[1]) - margin,
        int(c_hi[0]) + margin + 1,
        int(c_hi[1]) + margin + 1,
    )


def window_distance(
    grid: OccupancyGrid,
    poses: np.ndarray,
    points: np.ndarray,
    cfg: MatchConfig,
    before: MatchConfig | None = None,
) -> tuple[np.ndarray, tuple[int, int]]:
    """:func:`distance_map` over the :func:`match_window` of ``poses`` (clipped to the grid)."""
    c0, r0, c1, r1 = match_window(poses, points, grid.cell_m, grid.origin_xy_m, cfg, before)
    h, w = grid.shape
    window = (max(c0, 0), max(r0, 0), max(min(c1, w), 1), max(min(r1, h), 1))
    return distance_map(grid, cfg, window)


def field_of(
    dist: np.ndarray, corner: tuple[int, int], grid: OccupancyGrid, sigma_m: float
) -> LikelihoodField:
    """The likelihood field of a distance map whose first cell is ``corner`` (col, row)."""
    f = field_from_distance(dist, grid.cell_m, sigma_m)
    return LikelihoodField(f, corner[0], corner[1], grid.origin_xy_m, grid.cell_m)


def correlate(
    poses: np.ndarray,
    points: np.ndarray,
    lf: LikelihoodField,
    cfg: MatchConfig,
    penalty: np.ndarray | None = None,
) -> MatchResult:
    """Correlation of a scan's body points ``(B, 2)`` for particle poses ``(N, 3)`` over the window.

    Every shifted endpoint should fall inside ``lf`` (build it with :func:`match_window`);
    endpoints outside are clamped onto the field's zero border and score 0. ``penalty``
    ``(N, Y, S, S)`` (score units, e.g. a motion prior) is subtracted before the arg-max; the
    returned ``score`` is the correlation alone at the chosen shift.

    Layout: the field is expanded to ``G[r, c, i] = F[r, c + dx_i]`` (``(H, W, S)`` uint8, read
    as one ``S``-byte record per cell), so one gather of ``B × N × Y × S`` records fetches all
    ``S²`` translations, and the sum over beams runs over the outermost, contiguous axis.
    """
    poses = np.asarray(poses, dtype=np.float64)
    n = poses.shape[0]
    yaw_off = cfg.yaw_offsets_rad()
    xy_off = cfg.xy_offsets_cells()
    s, ny = xy_off.size, yaw_off.size
    b = points.shape[0]
    if b == 0:
        scores = np.zeros((n, ny, s, s), dtype=np.int64)
    else:
        reach = int(xy_off.max())
        m = 2 * reach + 1  # zero border: clamped endpoints read only zeros
        h, w = lf.field.shape
        fp = np.zeros((h + 2 * m, w + 2 * m), dtype=np.uint8)
        fp[m:-m, m:-m] = lf.field
        hp, wp = fp.shape
        fx = np.pad(fp, ((0, 0), (reach, reach)))
        g = np.lib.stride_tricks.sliding_window_view(fx, 2 * reach + 1, axis=1)
        g = np.ascontiguousarray(g[:, :, xy_off + reach])  # (Hp, Wp, S): G[r, c, i] = fp[r, c+dx_i]
        records = g.reshape(-1).view(np.dtype((np.void, s)))
        ix, iy = endpoint_cells(poses, points, yaw_off, lf.origin_xy_m, lf.cell_m)
        cx = np.clip(ix - lf.col0 + m, 0, wp - 1)
        cy = np.clip(iy - lf.row0 + m, reach, hp - 1 - reach)
        base = np.ascontiguousarray((cy * wp + cx).astype(np.int32).transpose(2, 0, 1))  # (B,N,Y)
        idx = base[..., None] + (xy_off * wp).astype(np.int32)  # (B, N, Y, S) over dy
        vals = np.take(records, idx).view(np.uint8).reshape(b, n * ny * s * s)
        acc = np.uint16 if b * 255 < 65536 else np.uint32
        scores = np.add.reduce(vals, axis=0, dtype=acc).reshape(n, ny, s, s).astype(np.int64)
    flat = scores.reshape(n, -1)
    objective = flat if penalty is None else flat - np.asarray(penalty).reshape(n, -1)
    best = np.argmax(objective, axis=1)
    k, j, i = np.unravel_index(best, (ny, s, s))
    shift = np.stack([xy_off[i] * lf.cell_m, xy_off[j] * lf.cell_m, yaw_off[k]], axis=-1)
    if cfg.refine:
        obj = objective.reshape(n, ny, s, s).astype(np.float64)
        rows = np.arange(n)
        step_xy = cfg.step_xy_cells * lf.cell_m
        shift[:, 0] += step_xy * _vertex(obj, rows, (k, j, i), axis=2)
        shift[:, 1] += step_xy * _vertex(obj, rows, (k, j, i), axis=1)
        shift[:, 2] += cfg.step_yaw_rad * _vertex(obj, rows, (k, j, i), axis=0)
    return MatchResult(
        shift=shift, score=flat[np.arange(n), best].astype(np.float64), scores=scores
    )


def _vertex(obj: np.ndarray, rows: np.ndarray, at: tuple[np.ndarray, ...], axis: int) -> np.ndarray:
    """Sub-step peak offset ``(N,)`` in steps, from a parabola through the best cell of
    ``obj`` ``(N, Y, S, S)`` and its two neighbours along ``axis`` (0 = yaw, 1 = dy, 2 = dx):
    ``δ = (f₋ − f₊) / (2 (f₋ − 2 f₀ + f₊))``, clipped to ±½; 0 at the window's edge or on a
    flat or non-concave triple."""
    size = obj.shape[axis + 1]
    idx = list(at)
    centre = idx[axis]
    ok = (centre > 0) & (centre < size - 1)
    lo, hi = idx.copy(), idx.copy()
    lo[axis] = np.clip(centre - 1, 0, size - 1)
    hi[axis] = np.clip(centre + 1, 0, size - 1)
    f0 = obj[(rows, *idx)]
    fm = obj[(rows, *lo)]
    fp = obj[(rows, *hi)]
    curv = fm - 2.0 * f0 + fp
    ok &= curv < 0
    delta = np.where(ok, 0.5 * (fm - fp) / np.where(ok, curv, -1.0), 0.0)
    return np.clip(delta, -0.5, 0.5)


def apply_shift(poses: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Poses ``(N, 3)`` moved by world-frame shifts ``(N, 3)`` (yaw about the particle itself)."""
    out = np.asarray(poses, dtype=np.float64) + shift
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out
