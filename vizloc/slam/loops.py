"""Loop closure for PF-SLAM: find where a scan revisits old map, bend the trajectory, redraw.

The particle filter (:mod:`vizloc.slam.pf_slam`) keeps one map; what it drew while drifting
(a long exploration before the first loop, e.g. CARMEN aces: 240 scans 1 m apart) stays in it,
and as the loop comes into view the filter pulls its estimate onto the old map over a few
steps, so the drift is never undone. This module keeps the map pose and the scan of every step
(:class:`History`; distances along the route are path lengths, so that the parameters mean
the same at 0.1 m or 1 m between scans) and, every ``every_m`` of path:

1. **Candidate**: the scan at least ``min_gap_m`` of path back whose pose is nearest the
   current estimate, within ``radius_m``.
2. **Match** the current scan against a *map of old scans only* (those within ``submap_m``
   of path either side of the candidate, their beam end points rasterised) over a wide
   window (``search``: ±1.4 m, ±0.15 rad on ``search_cell_m`` cells), then a fine window at
   its peak; the matched pose is the mean of ``exp(fine_beta·C/255)`` over the fine window.
3. **Accept** when the match explains the scan (mean field per beam ≥ ``min_score``) and has
   no rival (the best score farther than ``rival_m`` from the peak is below
   ``max_ambiguity`` × the peak's): a corridor's length is not a loop. With ``verify``, nor
   may a twin beyond the wide window: over a window seven times as wide on coarse cells
   (``verify_search``: ±10 m on 0.4 m cells), the best score more than ``rival_m`` past the
   wide window's reach must stay below ``verify_max_ambiguity`` × the score at the match. Where
   the drift exceeds the wide window (MIT's infinite corridor after 700 m: 14 m), a corridor of
   repeating doors otherwise offers a false loop at the nearest twin.
4. **Redo the last steps' relative poses** (the last ``rederive_m`` of path, each step once)
   by matching each scan against the ``local_scans`` before it from the odometry's guess:
   the filter's own relative poses there hold its pull onto the old map, which would hide
   the loop's error (they are kept where the two agree on the current pose).
5. **Correct** when an edge added since the last optimisation is off by more than
   ``min_correction_m`` / ``min_correction_rad``: the pose graph of every step's relative pose
   from the one before (``sigma_chain_*``) and every accepted loop (``sigma_loop_*``) is
   optimised (:mod:`vizloc.slam.pose_graph`, the first pose fixed); the map is redrawn from the
   last stored grid before the first pose that moved, every later scan integrated again at its
   corrected pose (the filter's grid rules, in the same order); the particles move rigidly
   with the current pose.

This is the pose-graph back end of graph SLAM (G. Grisetti, R. Kümmerle, C. Stachniss,
W. Burgard, *A Tutorial on Graph-Based SLAM*, IEEE ITS Magazine 2(4), 2010) on top of the
seed's single-map particle filter, whose estimates give the graph's consecutive edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from vizloc.errors import ConfigError
from vizloc.slam.grid import GridConfig, GridDelta, OccupancyGrid, empty_grid, integrate_scans
from vizloc.slam.history import History
from vizloc.slam.motion import between, compose
from vizloc.slam.pose_graph import Edges, optimize, residuals
from vizloc.slam.scan_match import (
    MatchConfig,
    MatchResult,
    apply_shift,
    correlate,
    field_of,
    window_distance,
)
from vizloc.slam.types import ScanInput


@dataclass(frozen=True)
class LoopConfig:
    """When and how loops are closed (see the module docstring)."""

    enabled: bool = True
    every_m: float = 2.0
    min_gap_m: float = 40.0
    radius_m: float = 8.0
    submap_m: float = 8.0
    submap_max: int = 20
    search_cell_m: float = 0.1
    search: MatchConfig = field(
        default_factory=lambda: MatchConfig(
            shifts_xy=15,
            step_xy_cells=2,
            shifts_yaw=31,
            step_yaw_rad=0.01,
            sigma_m=0.2,
            beam_stride=2,
        )
    )
    local: MatchConfig = field(
        default_factory=lambda: MatchConfig(
            shifts_xy=11,
            step_xy_cells=1,
            shifts_yaw=31,
            step_yaw_rad=0.01,
            sigma_m=0.2,
            beam_stride=2,
        )
    )
    verify: bool = True
    verify_cell_m: float = 0.4
    verify_max_ambiguity: float = 0.97
    verify_search: MatchConfig = field(
        default_factory=lambda: MatchConfig(
            shifts_xy=51,
            step_xy_cells=1,
            shifts_yaw=31,
            step_yaw_rad=0.01,
            sigma_m=0.4,
            beam_stride=4,
        )
    )
    local_scans: int = 5
    rederive_m: float = 25.0
    fine: MatchConfig = field(default_factory=MatchConfig)
    fine_beta: float = 5.0
    min_score: float = 0.55
    max_ambiguity: float = 0.9
    rival_m: float = 0.5
    min_correction_m: float = 0.25
    min_correction_rad: float = 0.025
    sigma_chain_xy_m: float = 0.05
    sigma_chain_yaw_rad: float = 0.005
    sigma_loop_xy_m: float = 0.05
    sigma_loop_yaw_rad: float = 0.005
    snapshot_every: int = 100
    redraw_m: float = 0.025
    redraw_rad: float = 0.0025

    def __post_init__(self) -> None:
        for name in ("local_scans", "submap_max", "snapshot_every"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ConfigError(f"loops.{name}", f"must be an integer ≥ 1, got {v!r}")
        positive = (
            "radius_m",
            "search_cell_m",
            "verify_cell_m",
            "fine_beta",
            "rival_m",
            "sigma_chain_xy_m",
            "sigma_chain_yaw_rad",
            "sigma_loop_xy_m",
            "sigma_loop_yaw_rad",
            "redraw_m",
            "redraw_rad",
        )
        for name in positive:
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ConfigError(f"loops.{name}", f"must be a finite number > 0, got {v!r}")
        for name in ("min_score", "max_ambiguity", "verify_max_ambiguity"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"loops.{name}", f"must be in [0, 1], got {v!r}")
        for name in (
            "every_m",
            "min_gap_m",
            "submap_m",
            "rederive_m",
            "min_correction_m",
            "min_correction_rad",
        ):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"loops.{name}", f"must be a finite number ≥ 0, got {v!r}")


@dataclass(frozen=True)
class Closure:
    """An accepted loop that moved the trajectory: the old step matched, the corrected poses
    of every step so far (the current one last), the map redrawn up to the previous step."""

    old_step: int
    poses: np.ndarray
    grid: OccupancyGrid
    history: History


def endpoint_grid(
    scans: tuple[ScanInput, ...],
    poses: np.ndarray,
    center: np.ndarray,
    size_m: float,
    cfg: GridConfig,
) -> OccupancyGrid:
    """A grid of ``size_m`` around ``center`` with only the scans' beam end points occupied."""
    g = empty_grid(replace(cfg, initial_size_m=size_m), (float(center[0]), float(center[1])))
    units = g.units.copy()
    h, w = units.shape
    for scan, pose in zip(scans, poses, strict=True):
        r = np.asarray(scan.ranges_m, dtype=np.float64)
        hit = np.asarray(scan.valid, dtype=bool) & np.isfinite(r) & (r > 0) & (r < scan.max_range_m)
        a = pose[2] + np.asarray(scan.angles_rad, dtype=np.float64)[hit]
        xy = np.stack([pose[0] + r[hit] * np.cos(a), pose[1] + r[hit] * np.sin(a)], axis=-1)
        c = g.cell_of(xy)
        ok = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        units[c[ok, 1], c[ok, 0]] = cfg.occupied_units
    return OccupancyGrid(units, g.origin_xy_m, g.cell_m)


@dataclass(frozen=True)
class Match:
    """A loop match: the scan's pose in the old scans' frame, its score per beam in [0, 1]
    and the best rival's score relative to the peak's."""

    pose: np.ndarray
    score: float
    ambiguity: float
    far_rival: float = 0.0


def match_scans(
    scans: tuple[ScanInput, ...],
    poses: np.ndarray,
    guess: np.ndarray,
    points: np.ndarray,
    search: MatchConfig,
    cfg: LoopConfig,
    grid_cfg: GridConfig,
) -> Match | None:
    """Match a scan (body ``points``) against the end points of ``scans`` drawn at ``poses``:
    the ``search`` window around ``guess`` (every ``beam_stride``-th beam), then ``cfg.fine``
    at its peak; None without enough points."""
    if points.shape[0] < 10 or len(scans) == 0:
        return None
    reach = float(np.max(np.hypot(points[:, 0], points[:, 1])))
    p = np.asarray(guess, dtype=np.float64)[None]
    wide = _search_end_points(scans, poses, p, points, search, cfg.search_cell_m, grid_cfg)
    scores = wide.scores[0].astype(np.float64)
    peak = float(wide.score[0])
    if peak <= 0:
        return None
    xy = search.xy_offsets_cells() * cfg.search_cell_m
    far = (xy[None, :, None] - wide.shift[0, 1]) ** 2 + (xy[None, None, :] - wide.shift[0, 0]) ** 2
    rivals = np.where(np.broadcast_to(far > cfg.rival_m**2, scores.shape), scores, 0.0)
    ambiguity = float(rivals.max()) / peak
    far = 0.0
    if cfg.verify and search is cfg.search:
        far = _far_rival(scans, poses, p, points, wide.shift[0], cfg, grid_cfg)
    centre = apply_shift(p, wide.shift)
    fine_size = 2.0 * (reach + cfg.fine.shifts_xy * cfg.fine.step_xy_cells * grid_cfg.cell_m + 1.0)
    sub = endpoint_grid(scans, poses, centre[0], fine_size, grid_cfg)
    dist, corner = window_distance(sub, centre, points, cfg.fine)
    fine = correlate(centre, points, field_of(dist, corner, sub, cfg.fine.sigma_m), cfg.fine)
    logq = (cfg.fine_beta / 255.0) * fine.scores.reshape(-1).astype(np.float64)
    q = np.exp(logq - logq.max())
    q /= q.sum()
    fxy = cfg.fine.xy_offsets_cells() * grid_cfg.cell_m
    kk, jj, ii = np.meshgrid(cfg.fine.yaw_offsets_rad(), fxy, fxy, indexing="ij")
    offs = np.stack([ii.reshape(-1), jj.reshape(-1), kk.reshape(-1)], axis=-1)
    matched = apply_shift(centre, (q @ offs)[None])[0]
    score = float(fine.score[0]) / (255.0 * points.shape[0])
    return Match(matched, score, ambiguity, far)


def _search_end_points(
    scans: tuple[ScanInput, ...],
    poses: np.ndarray,
    p: np.ndarray,
    points: np.ndarray,
    search: MatchConfig,
    cell_m: float,
    grid_cfg: GridConfig,
) -> MatchResult:
    """The ``search`` window around pose ``p`` ``(1, 3)`` (every ``beam_stride``-th beam)
    against the end points of ``scans`` drawn at ``poses`` on ``cell_m`` cells."""
    reach = float(np.max(np.hypot(points[:, 0], points[:, 1])))
    size = 2.0 * (reach + search.shifts_xy * search.step_xy_cells * cell_m + 1.0)
    sub = endpoint_grid(scans, poses, p[0], size, replace(grid_cfg, cell_m=cell_m))
    few = points[:: search.beam_stride]
    dist, corner = window_distance(sub, p, few, search)
    return correlate(p, few, field_of(dist, corner, sub, search.sigma_m), search)


def _far_rival(
    scans: tuple[ScanInput, ...],
    poses: np.ndarray,
    p: np.ndarray,
    points: np.ndarray,
    shift: np.ndarray,
    cfg: LoopConfig,
    grid_cfg: GridConfig,
) -> float:
    """The best score more than ``rival_m`` beyond the wide search's reach from its peak
    ``shift``, over the much wider, coarser ``verify_search``, relative to the score there."""
    v = cfg.verify_search
    res = _search_end_points(scans, poses, p, points, v, cfg.verify_cell_m, grid_cfg)
    scores = res.scores[0].astype(np.float64)
    xy = v.xy_offsets_cells() * cfg.verify_cell_m
    d2 = (xy[None, :, None] - shift[1]) ** 2 + (xy[None, None, :] - shift[0]) ** 2
    d2 = np.broadcast_to(d2, scores.shape)
    near = cfg.rival_m + cfg.verify_cell_m
    here = float(np.where(d2 <= near**2, scores, 0.0).max())
    w = cfg.search.shifts_xy // 2 * cfg.search.step_xy_cells * cfg.search_cell_m
    far = float(np.where(d2 > (w + cfg.rival_m) ** 2, scores, 0.0).max())
    return far / here if here > 0 else 1.0


def _edges(
    chain: np.ndarray, loops: tuple[tuple[int, int, np.ndarray], ...], cfg: LoopConfig
) -> Edges:
    n = chain.shape[0]
    i = np.arange(n)
    info_chain = np.diag(
        [cfg.sigma_chain_xy_m**-2, cfg.sigma_chain_xy_m**-2, cfg.sigma_chain_yaw_rad**-2]
    )
    info_loop = np.diag(
        [cfg.sigma_loop_xy_m**-2, cfg.sigma_loop_xy_m**-2, cfg.sigma_loop_yaw_rad**-2]
    )
    li = np.array([lp[0] for lp in loops], dtype=np.int64)
    lj = np.array([lp[1] for lp in loops], dtype=np.int64)
    lz = np.array([lp[2] for lp in loops], dtype=np.float64).reshape(-1, 3)
    return Edges(
        i=np.concatenate([i, li]).astype(np.int64),
        j=np.concatenate([i + 1, lj]).astype(np.int64),
        z=np.vstack([chain, lz]),
        info=np.concatenate(
            [np.broadcast_to(info_chain, (n, 3, 3)), np.broadcast_to(info_loop, (len(loops), 3, 3))]
        ),
    )


def redraw(
    hist: History, poses: np.ndarray, first_moved: int, grid_cfg: GridConfig, cfg: LoopConfig
) -> tuple[OccupancyGrid, tuple[tuple[int, OccupancyGrid], ...]]:
    """The map after the last stored step, with steps from ``first_moved`` on drawn at
    ``poses``; the stored grids are redrawn too (those before ``first_moved`` are kept)."""
    keep = tuple(s for s in hist.snapshots if s[0] < first_moved)
    start, grid = keep[-1] if keep else (-1, empty_grid(grid_cfg))
    snaps = list(keep)
    n, every = hist.poses.shape[0], cfg.snapshot_every
    k = start + 1
    while k < n:
        snap = -(-k // every) * every  # the first stored step at or after k
        end = min(snap, n - 1) + 1
        grid = integrate_scans(grid, hist.scans[k:end], poses[k:end], grid_cfg)
        if snap < n:
            snaps.append((snap, grid))
        k = end
    return grid, tuple(snaps)


def rederived_chain(
    hist: History,
    chain: np.ndarray,
    scan: ScanInput,
    points: np.ndarray,
    cfg: LoopConfig,
    grid_cfg: GridConfig,
) -> np.ndarray:
    """``chain`` (every step's, the current one last) with the edges of the last ``rederive_m``
    of path not yet redone replaced by scan-to-scan matching (each scan against the
    ``local_scans`` before it, chained from the odometry's guess): where the filter pulled its
    estimate onto old map as the loop came into view, its relative poses hold that pull; these
    do not. Where both put the current step within ``min_correction_*`` of each other, there
    was no pull and the filter's edges (scan-to-map, the more precise) stay."""
    k = hist.poses.shape[0]
    here = hist.travel[-1] + float(np.hypot(chain[-1, 0], chain[-1, 1]))
    first = int(np.searchsorted(hist.travel, here - cfg.rederive_m, side="left"))
    start = max(hist.rederived + 1, first, 1)
    if start > k:
        return chain
    q = np.vstack([hist.poses, hist.poses[-1:]])  # q[k] is filled below
    out = chain.copy()
    scans = (*hist.scans, scan)
    for i in range(start, k + 1):
        guess = compose(q[i - 1], np.asarray(scans[i].odom_increment, dtype=np.float64))
        pts = points if i == k else hist.points[i]
        lo = max(0, i - cfg.local_scans)
        m = match_scans(scans[lo:i], q[lo:i], guess, pts, cfg.local, cfg, grid_cfg)
        if m is not None and m.score >= cfg.min_score:
            q[i] = m.pose
            out[i - 1] = between(q[i - 1], q[i])
        else:
            q[i] = compose(q[i - 1], chain[i - 1])
    # the filter's last pose seen from where the window starts, by its own edges and by these
    own = hist.poses[start - 1]
    for z in chain[start - 1 : k]:
        own = compose(own, z)
    pull = between(own, q[k])
    if np.hypot(pull[0], pull[1]) < cfg.min_correction_m and abs(pull[2]) < cfg.min_correction_rad:
        return chain  # no pull worth a correction: the filter's edges are the better ones
    return out


def try_close(
    hist: History,
    pose: np.ndarray,
    chain_z: np.ndarray,
    scan: ScanInput,
    points: np.ndarray,
    cfg: LoopConfig,
    grid_cfg: GridConfig,
) -> tuple[History, Closure | None, np.ndarray]:
    """Look for a loop at the current step (estimate ``pose``, relative pose ``chain_z`` from the
    previous step, body ``points``), see the module docstring. Returns the history (with the try
    and any accepted loop recorded; poses optimised), the closure when the map was redrawn and
    the current step's edge from the previous one (``chain_z``, or redone)."""
    k = hist.poses.shape[0]  # the current step's index
    here = hist.travel[-1] + float(np.hypot(chain_z[0], chain_z[1]))  # path length so far
    if here - hist.travel[hist.last_try] < cfg.every_m:
        return hist, None, chain_z
    n_old = int(np.searchsorted(hist.travel, here - cfg.min_gap_m, side="right"))
    if n_old == 0:
        return hist, None, chain_z
    hist = replace(hist, last_try=k)
    d = np.hypot(hist.poses[:n_old, 0] - pose[0], hist.poses[:n_old, 1] - pose[1])
    old = int(np.argmin(d))
    if d[old] > cfg.radius_m:
        return hist, None, chain_z
    lo = int(np.searchsorted(hist.travel, hist.travel[old] - cfg.submap_m, side="left"))
    hi = min(
        n_old, int(np.searchsorted(hist.travel, hist.travel[old] + cfg.submap_m, side="right"))
    )
    # at most submap_max scans, evenly along the path: the old map's density (how easily a
    # wrong pose fits it) must not depend on how many scans the log takes per metre
    pick = np.unique(np.linspace(lo, hi - 1, min(hi - lo, cfg.submap_max)).round().astype(int))
    sub_scans = tuple(hist.scans[j] for j in pick)
    m = match_scans(sub_scans, hist.poses[pick], pose, points, cfg.search, cfg, grid_cfg)
    if m is None or m.score < cfg.min_score or m.ambiguity > cfg.max_ambiguity:
        return hist, None, chain_z
    if m.far_rival > cfg.verify_max_ambiguity:
        return hist, None, chain_z
    hist = replace(hist, loops=(*hist.loops, (old, k, between(hist.poses[old], m.pose))))
    poses = np.vstack([hist.poses, np.asarray(pose, dtype=np.float64)[None]])
    chain = np.vstack([hist.chain, np.asarray(chain_z, dtype=np.float64)[None]])
    if cfg.rederive_m > 0:
        chain = rederived_chain(hist, chain, scan, points, cfg, grid_cfg)
        hist = replace(hist, chain=chain[:-1], rederived=k)
        chain_z = chain[-1]
    edges = _edges(chain, hist.loops, cfg)
    n_chain, n_loops = hist.optimised
    new_edges = np.r_[
        np.arange(n_chain, chain.shape[0]), chain.shape[0] + np.arange(n_loops, len(hist.loops))
    ]
    r = residuals(poses, edges)[new_edges]
    if not (
        np.any(np.hypot(r[:, 0], r[:, 1]) > cfg.min_correction_m)
        or np.any(np.abs(r[:, 2]) > cfg.min_correction_rad)
    ):
        return hist, None, chain_z
    new, _ = optimize(poses, edges, fixed=0)
    hist = replace(hist, optimised=(chain.shape[0], len(hist.loops)))
    shift = np.abs(between(poses, new))
    moved = np.nonzero(
        (np.hypot(shift[:, 0], shift[:, 1]) > cfg.redraw_m) | (shift[:, 2] > cfg.redraw_rad)
    )[0]
    if moved.size == 0:
        return replace(hist, poses=new[:k]), None, chain_z
    grid, snaps = redraw(hist, new, int(moved[0]), grid_cfg, cfg)
    hist = replace(hist, poses=new[:k], snapshots=snaps)
    return hist, Closure(old, new, grid, hist), chain_z


def moved_rigidly(particles: np.ndarray, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Particles ``(N, 3)`` moved by the rigid motion taking pose ``before`` to ``after``."""
    rel = between(
        np.asarray(before, dtype=np.float64)[None], np.asarray(particles, dtype=np.float64)
    )
    return compose(np.broadcast_to(np.asarray(after, dtype=np.float64), rel.shape), rel)


def grid_change(old: OccupancyGrid, new: OccupancyGrid) -> GridDelta:
    """The cells of ``new`` that differ from ``old`` (every cell when shape or origin differ)."""
    h, w = new.shape
    flat = new.units.reshape(-1)
    if old.shape == new.shape and old.origin_xy_m == new.origin_xy_m:
        changed = np.nonzero(flat != old.units.reshape(-1))[0]
        grew = False
    else:
        changed = np.arange(flat.size)
        grew = True
    return GridDelta(
        changed.astype(np.int32), flat[changed].astype(np.int16), (h, w), new.origin_xy_m, grew
    )
