"""A generated 2-D world for simulated drives: a street block, its loop, ray casting and rendering.

World. An outer rectangle of walls around an inner block leaves a ring-shaped street
``corridor_m`` wide; pillars (small squares) and boxes (rectangles) stand in the street beside
the driving line. Every obstacle is a set of vertical wall segments ``(M, 4)`` rows
``(x0, y0, x1, y1)`` metres, all ``wall_height_m`` tall, standing on the ground plane ``z = 0``.

Loop. The driving line is the street's centre line with corners rounded to ``corner_radius_m``:
four straights and four counter-clockwise quarter arcs. Pose at arc length ``s`` along a piece
that starts at ``P`` with heading ``h``: straight ``P + s (cos h, sin h)``; arc, centre
``C = P + R (−sin h, cos h)``, ``φ = s / R``: ``C + R (sin(h+φ), −cos(h+φ))``, heading ``h + φ``.
Headings are unwrapped (they grow by 2π a lap), which keeps wheel distances exact.

Ray casting (LiDAR, camera). A ray ``o + r u`` meets segment ``p + λ q`` where
``r = (w × q) / (u × q)``, ``λ = (w × u) / (u × q)``, ``w = p − o``, ``a × b = a_x b_y − a_y b_x``;
a hit needs ``r > 0`` and ``0 ≤ λ ≤ 1``. Rays × segments is one broadcast array.

Rendering. A pinhole camera's pixel ``(u, v)`` looks along ``R_world_cam K⁻¹ [u, v, 1]ᵀ``; with that
unnormalised direction the ray parameter *is* the optical depth z. The first wall along the ray's
horizontal direction is hit if the ray is between 0 and ``wall_height_m`` there (walls are taller
than the camera, so a ray that passes over the first wall sees sky); the ground is hit at
``t = −o_z / D_z``. Colours come from procedural textures (multi-octave value noise, fixed texel
size) sampled bilinearly with ``cv2.remap``, so the left and right views of a surface point agree
and the disparity of the pair is exact up to interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vizloc.errors import ConfigError
from vizloc.slam.texture import StereoCamera


@dataclass(frozen=True)
class WorldConfig:
    """Size and contents of the generated street block."""

    length_range_m: tuple[float, float] = (50.0, 66.0)
    width_range_m: tuple[float, float] = (34.0, 44.0)
    corridor_m: float = 10.0
    corner_radius_m: float = 4.0
    wall_height_m: float = 4.0
    n_pillars: int = 30
    pillar_size_m: float = 0.5
    n_boxes: int = 20
    box_size_range_m: tuple[float, float] = (0.8, 1.6)
    texel_m: float = 0.025
    wall_texture_period_m: float = 12.0
    max_wall_textures: int = 64

    def __post_init__(self) -> None:
        if not 0 < self.corner_radius_m < self.corridor_m / 2:
            raise ConfigError("corner_radius_m", "must be in (0, corridor_m / 2)")
        for name in ("length_range_m", "width_range_m"):
            lo, hi = getattr(self, name)
            if not 2 * self.corridor_m + 2.0 <= lo <= hi:
                raise ConfigError(name, "needs 2·corridor_m + 2 ≤ low ≤ high (an inner block)")


@dataclass(frozen=True)
class World:
    """Wall segments ``(M, 4)`` and the loop: centre-line rectangle ``(x0, y0, x1, y1)``."""

    segments: np.ndarray
    wall_height_m: float
    bounds_m: tuple[float, float, float, float]
    loop_rect_m: tuple[float, float, float, float]
    corner_radius_m: float

    @property
    def loop_length_m(self) -> float:
        """Length of one lap of the rounded-rectangle loop."""
        x0, y0, x1, y1 = self.loop_rect_m
        r = self.corner_radius_m
        return 2.0 * (x1 - x0 + y1 - y0) - 8.0 * r + 2.0 * np.pi * r


def _rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Four segments ``(4, 4)`` of an axis-aligned rectangle."""
    return np.array([[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]])


def make_world(rng: np.random.Generator, cfg: WorldConfig | None = None) -> World:
    """Generate a street block: outer walls, inner block, pillars and boxes beside the loop."""
    cfg = cfg or WorldConfig()
    length = float(rng.uniform(*cfg.length_range_m))
    width = float(rng.uniform(*cfg.width_range_m))
    c, r = cfg.corridor_m, cfg.corner_radius_m
    half = c / 2.0
    segs = [_rectangle(0.0, 0.0, length, width), _rectangle(c, c, length - c, width - c)]
    loop = (half, half, length - half, width - half)
    # the four straights: start point, direction, length (counter-clockwise)
    straights = [
        ((loop[0] + r, loop[1]), (1.0, 0.0), loop[2] - loop[0] - 2 * r),
        ((loop[2], loop[1] + r), (0.0, 1.0), loop[3] - loop[1] - 2 * r),
        ((loop[2] - r, loop[3]), (-1.0, 0.0), loop[2] - loop[0] - 2 * r),
        ((loop[0], loop[3] - r), (0.0, -1.0), loop[3] - loop[1] - 2 * r),
    ]
    lengths = np.array([s[2] for s in straights])
    sizes = [cfg.pillar_size_m] * cfg.n_pillars + list(
        rng.uniform(*cfg.box_size_range_m, size=cfg.n_boxes)
    )
    for size in sizes:
        k = int(rng.choice(4, p=lengths / lengths.sum()))
        (px, py), (dx, dy), seg_len = straights[k]
        along = rng.uniform(1.0, seg_len - 1.0)
        side = 1.0 if rng.random() < 0.5 else -1.0
        lateral = side * rng.uniform(2.2, half - 0.4 - size / 2)
        cx, cy = px + along * dx - lateral * dy, py + along * dy + lateral * dx
        hs = size / 2
        segs.append(_rectangle(cx - hs, cy - hs, cx + hs, cy + hs))
    return World(
        segments=np.concatenate(segs, axis=0),
        wall_height_m=cfg.wall_height_m,
        bounds_m=(0.0, 0.0, length, width),
        loop_rect_m=loop,
        corner_radius_m=r,
    )


def loop_pose(world: World, s_m: np.ndarray) -> np.ndarray:
    """Poses ``(N, 3)`` (x_m, y_m, unwrapped yaw_rad) at arc lengths ``s_m`` ``(N,)`` on the loop.

    ``s = 0`` is the start of the bottom straight, heading +x.
    """
    x0, y0, x1, y1 = world.loop_rect_m
    r = world.corner_radius_m
    lx, ly, arc = x1 - x0 - 2 * r, y1 - y0 - 2 * r, np.pi * r / 2
    piece_len = np.array([lx, arc, ly, arc, lx, arc, ly, arc])
    starts = np.concatenate([[0.0], np.cumsum(piece_len)])
    lap = starts[-1]
    s = np.asarray(s_m, dtype=np.float64)
    laps = np.floor(s / lap)
    u = s - laps * lap
    k = np.clip(np.searchsorted(starts, u, side="right") - 1, 0, 7)
    u = u - starts[k]
    heading = (k // 2) * (np.pi / 2)
    # start point of each piece
    pts = np.array(
        [
            [x0 + r, y0],
            [x1 - r, y0],
            [x1, y0 + r],
            [x1, y1 - r],
            [x1 - r, y1],
            [x0 + r, y1],
            [x0, y1 - r],
            [x0, y0 + r],
        ]
    )
    px, py = pts[k, 0], pts[k, 1]
    ch, sh = np.cos(heading), np.sin(heading)
    is_arc = (k % 2) == 1
    phi = np.where(is_arc, u / r, 0.0)
    cx, cy = px - r * sh, py + r * ch
    x = np.where(is_arc, cx + r * np.sin(heading + phi), px + u * ch)
    y = np.where(is_arc, cy - r * np.cos(heading + phi), py + u * sh)
    return np.stack([x, y, heading + phi + 2 * np.pi * laps], axis=-1)


def cast_rays(
    segments: np.ndarray, origins_xy: np.ndarray, dirs_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of 2-D rays against segments ``(M, 4)``.

    ``origins_xy`` ``(..., 2)`` broadcasts against directions ``dirs_xy`` ``(..., 2)`` (not
    necessarily unit length; the result is in units of the direction's length). Returns the ray
    parameter ``(...)`` (inf without a hit), the segment index ``(...)`` (−1) and ``λ`` ``(...)``.
    """
    p = segments[:, :2]
    q = segments[:, 2:] - segments[:, :2]
    o = np.asarray(origins_xy, dtype=np.float64)[..., None, :]
    d = np.asarray(dirs_xy, dtype=np.float64)[..., None, :]
    wx, wy = p[:, 0] - o[..., 0], p[:, 1] - o[..., 1]
    denom = d[..., 0] * q[:, 1] - d[..., 1] * q[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * q[:, 1] - wy * q[:, 0]) / denom
        lam = (wx * d[..., 1] - wy * d[..., 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t > 1e-9) & (lam >= 0.0) & (lam <= 1.0)
    t = np.where(hit, t, np.inf)
    idx = np.argmin(t, axis=-1)
    t_min = np.take_along_axis(t, idx[..., None], axis=-1)[..., 0]
    lam_min = np.take_along_axis(lam, idx[..., None], axis=-1)[..., 0]
    idx = np.where(np.isfinite(t_min), idx, -1)
    return t_min, idx, np.where(np.isfinite(t_min), lam_min, 0.0)


@dataclass(frozen=True)
class WorldTextures:
    """Ground texture ``(Hg, Wg, 3)`` (row ↔ y, col ↔ x from the world's corner) and a wall
    atlas ``(S·Hw, Ww, 3)`` of S textures: segment m is painted with slot ``wall_slot[m]``, rows
    ``[slot·Hw, (slot+1)·Hw)``, row 0 at the wall's top, column = (distance along the segment
    mod period) / texel. RGB uint8. The first S segments have their own slot, later ones
    (obstacle faces beyond the atlas) reuse a random one."""

    ground: np.ndarray
    walls: np.ndarray
    texel_m: float
    wall_rows: int
    origin_xy_m: tuple[float, float]
    wall_slot: np.ndarray


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: int) -> np.ndarray:
    """Smooth noise ``shape`` float32 in [0, 1]: random values every ``cell`` texels, cubic."""
    small = rng.random((shape[0] // cell + 3, shape[1] // cell + 3)).astype(np.float32)
    big = cv2.resize(
        small, (small.shape[1] * cell, small.shape[0] * cell), interpolation=cv2.INTER_CUBIC
    )
    return big[cell : cell + shape[0], cell : cell + shape[1]]


def _texture(rng: np.random.Generator, shape: tuple[int, int], base_rgb: np.ndarray) -> np.ndarray:
    """Textured surface ``(*shape, 3)`` uint8: base colour × multi-scale luminance + tint."""
    lum = np.zeros(shape, dtype=np.float32)
    for cell, weight in ((2, 0.35), (6, 0.3), (20, 0.2), (60, 0.15)):
        lum += weight * _value_noise(rng, shape, cell)
    tint = np.stack([_value_noise(rng, shape, 60) for _ in range(3)], axis=-1)
    rgb = base_rgb.astype(np.float32) * (0.35 + 1.3 * lum[..., None]) + 40.0 * (tint - 0.5)
    return np.clip(rgb, 0, 255).astype(np.uint8)


_PALETTE = np.array(
    [[150, 82, 60], [165, 160, 150], [120, 130, 150], [170, 150, 105], [110, 140, 100]]
)


def make_textures(
    world: World, rng: np.random.Generator, cfg: WorldConfig | None = None
) -> WorldTextures:
    """Procedural textures for the ground and every wall segment of ``world``."""
    cfg = cfg or WorldConfig()
    x0, y0, x1, y1 = world.bounds_m
    tex = cfg.texel_m
    ground_shape = (int(np.ceil((y1 - y0) / tex)) + 2, int(np.ceil((x1 - x0) / tex)) + 2)
    ground = _texture(rng, ground_shape, np.array([105, 105, 110]))
    rows = int(np.ceil(world.wall_height_m / tex)) + 2
    cols = int(np.ceil(cfg.wall_texture_period_m / tex))
    m = world.segments.shape[0]
    n_slots = min(m, cfg.max_wall_textures, 32000 // rows - 1)  # cv2.remap: < 32767 rows
    if n_slots < 1 or cols >= 32000:
        raise ConfigError("texel_m", "wall atlas too large for cv2.remap; use a larger texel")
    choice = np.atleast_1d(rng.integers(0, len(_PALETTE), size=n_slots))
    walls = np.concatenate(
        [_texture(rng, (rows, cols), _PALETTE[int(c)]) for c in choice.tolist()], axis=0
    )
    slot = np.concatenate([np.arange(n_slots), rng.integers(0, n_slots, size=m - n_slots)])
    return WorldTextures(ground, walls, tex, rows, (x0, y0), slot.astype(np.int64))


def render_view(
    world: World,
    textures: WorldTextures,
    centre_m: np.ndarray,
    R_world_cam: np.ndarray,
    K: np.ndarray,
    size_px: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a pinhole view: RGB ``(H, W, 3)`` uint8, depth z ``(H, W)`` m (inf on sky),
    surface ``(H, W)`` int (−1 sky, −2 ground, m ≥ 0 wall segment m). ``size_px = (W, H)``."""
    width, height = size_px
    o = np.asarray(centre_m, dtype=np.float64)
    if not 0 < o[2] < world.wall_height_m:
        raise ConfigError("z_m", "camera must be above the ground and below the wall tops")
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], axis=-1).reshape(-1, 2)
    r = np.asarray(R_world_cam, dtype=np.float64)
    d = rays[:, :1] * r[:, 0] + rays[:, 1:2] * r[:, 1] + r[:, 2]  # (HW, 3) = R·ray, z_opt = 1
    t_wall, seg, lam = _first_walls(world.segments, o[:2], d[:, :2], 8 * width)
    z_wall = o[2] + t_wall * d[:, 2]
    t_wall = np.where((z_wall >= 0) & (z_wall <= world.wall_height_m), t_wall, np.inf)
    with np.errstate(divide="ignore"):
        t_ground = np.where(d[:, 2] < -1e-12, -o[2] / d[:, 2], np.inf)
    ground = t_ground < t_wall
    depth = np.where(ground, t_ground, t_wall)
    surface = np.where(ground, -2, np.where(np.isfinite(t_wall), seg, -1))
    hit = o + np.where(np.isfinite(depth), depth, 0.0)[:, None] * d
    tex = textures.texel_m
    gx = ((hit[:, 0] - textures.origin_xy_m[0]) / tex).astype(np.float32)
    gy = ((hit[:, 1] - textures.origin_xy_m[1]) / tex).astype(np.float32)
    seg_len = np.hypot(*(world.segments[:, 2:] - world.segments[:, :2]).T)
    s0 = np.maximum(seg, 0)
    cols = textures.walls.shape[1]
    wx = (np.mod(lam * seg_len[s0], cols * tex) / tex).astype(np.float32)
    row0 = textures.wall_slot[s0] * textures.wall_rows + 1
    wy = (row0 + (world.wall_height_m - hit[:, 2]) / tex).astype(np.float32)
    shape = (height, width)
    g_rgb = cv2.remap(
        textures.ground,
        gx.reshape(shape),
        gy.reshape(shape),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    w_rgb = cv2.remap(
        textures.walls,
        wx.reshape(shape),
        wy.reshape(shape),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    surf = surface.reshape(shape)
    sky = np.array([185, 205, 230], dtype=np.uint8)
    rgb = np.where((surf == -2)[..., None], g_rgb, np.where((surf >= 0)[..., None], w_rgb, sky))
    return rgb.astype(np.uint8), depth.reshape(shape), surf


def _first_walls(
    segments: np.ndarray, o_xy: np.ndarray, dirs_xy: np.ndarray, n_table: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cast_rays` for many rays ``(N, 2)`` from one origin, via an azimuth table.

    The first segment along a horizontal direction depends on its azimuth only: cast
    ``n_table`` azimuths spanning the rays, then intersect each ray exactly with the segments
    found at the two table entries around its azimuth (exact except for an object narrower
    than one table step, ≈ FOV / n_table).
    """
    n = dirs_xy.shape[0]
    h = dirs_xy[0] + dirs_xy[-1]  # first + last pixel (opposite corners): about the middle ray
    h = h / np.hypot(h[0], h[1])
    heading = float(np.arctan2(h[1], h[0]))
    rel = np.arctan2(h[0] * dirs_xy[:, 1] - h[1] * dirs_xy[:, 0], dirs_xy @ h)  # (N,)
    a_min, a_max = float(rel.min()), float(rel.max())
    vis = _visible_segments(segments, o_xy, a_min + heading, a_max + heading)
    if vis.size == 0:
        return np.full(n, np.inf), np.full(n, -1), np.zeros(n)
    segs = segments[vis]
    az = heading + np.linspace(a_min, a_max, n_table)
    _, tab, _ = cast_rays(segs, o_xy, np.stack([np.cos(az), np.sin(az)], axis=-1))
    f = (rel - a_min) * ((n_table - 1) / max(a_max - a_min, 1e-12))
    i0 = np.clip(f.astype(np.int64), 0, n_table - 1)
    c0, c1 = tab[i0], tab[np.minimum(i0 + 1, n_table - 1)]
    t, lam = _hit_one(segs, o_xy, dirs_xy, c0)
    two = np.nonzero(c1 != c0)[0]  # rays near a change of first segment: try the other one
    t1, lam1 = _hit_one(segs, o_xy, dirs_xy[two], c1[two])
    better = t1 < t[two]
    t[two[better]], lam[two[better]], c0[two[better]] = t1[better], lam1[better], c1[two[better]]
    found = np.isfinite(t)
    seg = np.where(found, vis[np.maximum(c0, 0)], -1)
    return t, seg, np.where(found, lam, 0.0)


def _hit_one(
    segs: np.ndarray, o_xy: np.ndarray, dirs_xy: np.ndarray, cand: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter ``(N,)`` (inf if missed) and ``λ`` of rays against one segment each."""
    sc = segs[np.maximum(cand, 0)]  # (N, 4)
    qx, qy = sc[:, 2] - sc[:, 0], sc[:, 3] - sc[:, 1]
    wx, wy = sc[:, 0] - o_xy[0], sc[:, 1] - o_xy[1]
    ux, uy = dirs_xy[:, 0], dirs_xy[:, 1]
    denom = ux * qy - uy * qx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * qy - wy * qx) / denom
        lam = (wx * uy - wy * ux) / denom
    ok = (cand >= 0) & (np.abs(denom) > 1e-12) & (t > 1e-9) & (lam >= -1e-9) & (lam <= 1 + 1e-9)
    return np.where(ok, t, np.inf), np.clip(np.where(ok, lam, 0.0), 0.0, 1.0)


def _visible_segments(
    segments: np.ndarray, o_xy: np.ndarray, az_min_rad: float, az_max_rad: float
) -> np.ndarray:
    """Indices of segments meeting the wedge of azimuths ``[az_min, az_max]`` (< π wide) at ``o``.

    A segment meets the wedge if an end point lies inside it or a boundary ray crosses it.
    """
    mid, half = 0.5 * (az_min_rad + az_max_rad), 0.5 * (az_max_rad - az_min_rad) + 1e-3
    ends = segments.reshape(-1, 2, 2) - o_xy  # (M, 2, 2)
    rel_end = np.angle(np.exp(1j * (np.arctan2(ends[..., 1], ends[..., 0]) - mid)))
    inside = (np.abs(rel_end) <= half).any(axis=1)
    a = np.array([mid - half, mid + half])
    u = np.stack([np.cos(a), np.sin(a)], axis=-1)[:, None, :]  # (2, 1, 2) boundary rays
    p = segments[:, :2]
    q = segments[:, 2:] - p
    wx, wy = p[:, 0] - o_xy[0], p[:, 1] - o_xy[1]
    denom = u[..., 0] * q[:, 1] - u[..., 1] * q[:, 0]  # (2, M)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * q[:, 1] - wy * q[:, 0]) / denom
        lam = (wx * u[..., 1] - wy * u[..., 0]) / denom
    crosses = ((t > 0) & (lam >= 0) & (lam <= 1)).any(axis=0)
    return np.nonzero(inside | crosses)[0]


def camera_pose_world(
    pose: np.ndarray, camera: StereoCamera
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left centre ``(3,)``, right centre ``(3,)`` and ``R_world_cam`` ``(3, 3)`` for a body pose."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    r_wb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    r_wc = r_wb @ camera.R_body_camera()
    left = np.array([pose[0], pose[1], 0.0]) + r_wb @ camera.t_body_camera()
    return left, left + r_wc @ np.array([camera.baseline_m, 0.0, 0.0]), r_wc


def render_stereo(
    world: World, textures: WorldTextures, pose: np.ndarray, camera: StereoCamera
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left RGB, right RGB ``(H, W, 3)`` uint8 and left depth ``(H, W)`` m for a body pose."""
    left_c, right_c, r_wc = camera_pose_world(np.asarray(pose, dtype=np.float64), camera)
    size = (camera.width_px, camera.height_px)
    left, depth, _ = render_view(world, textures, left_c, r_wc, camera.K(), size)
    right, _, _ = render_view(world, textures, right_c, r_wc, camera.K(), size)
    return left, right, depth
