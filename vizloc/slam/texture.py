"""Texture mapping from a stereo camera: disparity → depth → 3-D points → colours on ground cells.

Stereo model (seed 001, section VI). A rectified pair, the right camera ``b`` metres along the
left camera's optical +x axis; a point ``(x, y, z)`` in the left optical frame (x right, y down,
z forward) projects to::

    u_L = f s_u · x / z + c_u,   v_L = f s_v · y / z + c_v,   d = u_L − u_R = f s_u · b / z

so, per pixel with disparity ``d > 0`` (semi-global block matching, OpenCV ``StereoSGBM``)::

    z = fx · b / d,   x = (u − cx) · z / fx,   y = (v − cy) · z / fy

Frames. The body frame has x forward, y left, z up, its origin on the ground; the camera is
mounted at ``(x_m, y_m, z_m)`` on the body with roll/pitch/yaw (ZYX, positive pitch looks
down) of its x-forward/y-left/z-up frame, followed by the fixed optical rotation
``R_regular_optical = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]`` (optical z = forward). A body pose
``(x_m, y_m, yaw_rad)`` on the ground plane then takes body points to the world::

    p_body = R_body_cam · p_cam + t_body_cam,   p_world = R_z(yaw) · p_body + (x_m, y_m, 0)

Colouring. Points with ``|z_world| ≤ max_height_m`` are ground; each one adds its RGB to the
:class:`TextureGrid` cell under it (``np.bincount``), and the texture image is the mean colour
per cell. The grid uses the occupancy grid's indexing: cell ``(row, col)`` covers
``x ∈ [x0 + col·c, x0 + (col+1)·c)``, ``y ∈ [y0 + row·c, y0 + (row+1)·c)`` (row grows with y;
flip the rows for a north-up picture), the indexing of :mod:`vizloc.slam.grid`. The texture
grid does not grow: build it from the final occupancy grid's origin and shape and paint the
frames afterwards along the estimated trajectory (:func:`texture_from_frames`).

Accuracy. Depth error grows as ``δz = z² δd / (fx b)``; SGBM's sub-pixel fit is biased towards
whole pixels (about ±0.25 px on a fronto-parallel plane), so points beyond ``max_depth_m``
(default 12 m, where 0.25 px ≈ 0.2 m with fx = 320 px, b = 0.5 m) are not painted. SGBM
leaves the first ``min + num_disparities_px`` columns empty; with ``pad_left`` both images are
padded on the left first, so a pixel in column u keeps any disparity ``d ≤ u`` (matched fraction
on a plane at 5 m: 0.80 → 0.90).

Reference: seed 001 section VI; H. Hirschmüller, "Stereo processing by semiglobal matching and
mutual information", IEEE TPAMI 30(2), 2008.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from vizloc.errors import ConfigError

R_REGULAR_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rotation_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """``R_z(yaw) R_y(pitch) R_x(roll)`` ``(3, 3)``."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair: pinhole intrinsics of the left camera, baseline and mount."""

    fx_px: float = 320.0
    fy_px: float = 320.0
    cx_px: float = 160.0
    cy_px: float = 120.0
    baseline_m: float = 0.5
    width_px: int = 320
    height_px: int = 240
    x_m: float = 1.0
    y_m: float = 0.0
    z_m: float = 1.5
    roll_rad: float = 0.0
    pitch_rad: float = 0.15
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px", "baseline_m", "width_px", "height_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(name, f"must be > 0, got {getattr(self, name)}")

    def K(self) -> np.ndarray:
        """Intrinsic matrix ``(3, 3)``."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    def R_body_camera(self) -> np.ndarray:
        """Rotation ``(3, 3)`` from the left optical frame to the body frame."""
        return rotation_zyx(self.roll_rad, self.pitch_rad, self.yaw_rad) @ R_REGULAR_OPTICAL

    def t_body_camera(self) -> np.ndarray:
        """Left optical centre ``(3,)`` in the body frame, metres."""
        return np.array([self.x_m, self.y_m, self.z_m])


@dataclass(frozen=True)
class SgbmConfig:
    """Semi-global block matching parameters (OpenCV ``StereoSGBM``), in pixels."""

    min_disparity_px: int = 0
    num_disparities_px: int = 64
    block_size_px: int = 5
    uniqueness_ratio_pct: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    disp12_max_diff_px: int = 1
    pad_left: bool = True

    def __post_init__(self) -> None:
        if self.num_disparities_px <= 0 or self.num_disparities_px % 16:
            raise ConfigError("num_disparities_px", "must be a positive multiple of 16")
        if self.block_size_px < 1 or self.block_size_px % 2 == 0:
            raise ConfigError("block_size_px", "must be odd and ≥ 1")


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        raise ConfigError("image", f"expected uint8 pixels, got {img.dtype}")
    return img


def disparity(left: np.ndarray, right: np.ndarray, cfg: SgbmConfig | None = None) -> np.ndarray:
    """Disparity ``(H, W)`` float32 in pixels of a rectified pair (uint8, grey or RGB).

    Pixels without a match are NaN.
    """
    cfg = cfg or SgbmConfig()
    lg, rg = _gray(left), _gray(right)
    if lg.shape != rg.shape:
        raise ConfigError("right", f"shape {rg.shape} differs from left {lg.shape}")
    bs = cfg.block_size_px
    matcher = cv2.StereoSGBM.create(
        minDisparity=cfg.min_disparity_px,
        numDisparities=cfg.num_disparities_px,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=cfg.disp12_max_diff_px,
        uniquenessRatio=cfg.uniqueness_ratio_pct,
        speckleWindowSize=cfg.speckle_window_px,
        speckleRange=cfg.speckle_range_px,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    pad = cfg.min_disparity_px + cfg.num_disparities_px if cfg.pad_left else 0
    if pad:  # SGBM leaves the first `pad` columns empty; pad so they can match short disparities
        lg = cv2.copyMakeBorder(lg, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        rg = cv2.copyMakeBorder(rg, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(lg, rg)[:, pad:]  # int16, 4 fractional bits
    disp = raw.astype(np.float32) / 16.0
    u = np.arange(disp.shape[1], dtype=np.float32)
    disp[disp > u[None, :]] = np.nan  # would match inside the padding: no real correspondence
    disp[raw < (cfg.min_disparity_px * 16)] = np.nan
    disp[disp <= 0] = np.nan
    return disp


def disparity_valid(disp: np.ndarray) -> np.ndarray:
    """Mask ``(H, W)`` of pixels with a usable (finite, positive) disparity."""
    return np.isfinite(disp) & (disp > 0)


def points_from_disparity(disp: np.ndarray, K: np.ndarray, baseline_m: float) -> np.ndarray:
    """3-D points ``(P, 3)`` in the left optical frame, metres.

    One point per pixel where :func:`disparity_valid` holds, in row-major order, so the
    colours are ``image[disparity_valid(disp)]``.
    """
    mask = disparity_valid(disp)
    v, u = np.nonzero(mask)
    d = disp[mask].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = fx * baseline_m / d
    x = (u - cx) * z / fx
    y = (v - cy) * z / fy
    return np.stack([x, y, z], axis=-1)


def camera_to_world(
    points_cam: np.ndarray, pose: tuple[float, float, float] | np.ndarray, camera: StereoCamera
) -> np.ndarray:
    """Points ``(P, 3)`` from the left optical frame to the world, for body ``pose`` (x, y, yaw)."""
    p_body = points_cam @ camera.R_body_camera().T + camera.t_body_camera()
    x, y, yaw = (float(v) for v in pose)
    c, s = np.cos(yaw), np.sin(yaw)
    r_wb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return p_body @ r_wb.T + np.array([x, y, 0.0])


class TextureGrid:
    """RGB accumulation on the cells of a 2-D grid aligned with the occupancy grid.

    ``origin_xy_m`` is the world position of the corner of cell (0, 0); ``shape`` is
    ``(rows, cols)``; ``sum_rgb`` ``(rows, cols, 3)`` float64 and ``count`` ``(rows, cols)`` int64.
    """

    def __init__(
        self,
        origin_xy_m: tuple[float, float],
        cell_size_m: float,
        shape: tuple[int, int],
        max_height_m: float = 0.15,
    ) -> None:
        if not cell_size_m > 0:
            raise ConfigError("cell_size_m", f"must be > 0, got {cell_size_m}")
        if len(shape) != 2 or min(shape) <= 0:
            raise ConfigError("shape", f"must be two positive ints, got {shape}")
        self.origin_xy_m = (float(origin_xy_m[0]), float(origin_xy_m[1]))
        self.cell_size_m = float(cell_size_m)
        self.shape = (int(shape[0]), int(shape[1]))
        self.max_height_m = float(max_height_m)
        self.sum_rgb = np.zeros((*self.shape, 3), dtype=np.float64)
        self.count = np.zeros(self.shape, dtype=np.int64)

    def cell_of(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, cols)`` int arrays ``(P,)`` of the cells under points ``(P, 2+)``."""
        col = np.floor((xy_m[:, 0] - self.origin_xy_m[0]) / self.cell_size_m).astype(np.int64)
        row = np.floor((xy_m[:, 1] - self.origin_xy_m[1]) / self.cell_size_m).astype(np.int64)
        return row, col

    def add_points(self, points_world: np.ndarray, colours: np.ndarray) -> int:
        """Add ground points ``(P, 3)`` with RGB ``(P, 3)``; return how many landed in the grid.

        Points higher or lower than ``max_height_m`` from the ground, or outside the grid, are
        ignored.
        """
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        rgb = np.asarray(colours, dtype=np.float64).reshape(-1, 3)
        if pts.shape[0] != rgb.shape[0]:
            raise ConfigError("colours", f"{rgb.shape[0]} colours for {pts.shape[0]} points")
        row, col = self.cell_of(pts)
        keep = (
            (np.abs(pts[:, 2]) <= self.max_height_m)
            & (row >= 0)
            & (row < self.shape[0])
            & (col >= 0)
            & (col < self.shape[1])
        )
        flat = row[keep] * self.shape[1] + col[keep]
        n_cells = self.shape[0] * self.shape[1]
        self.count += np.bincount(flat, minlength=n_cells).reshape(self.shape)
        for ch in range(3):  # three channels, not a per-point loop
            self.sum_rgb[..., ch] += np.bincount(
                flat, weights=rgb[keep, ch], minlength=n_cells
            ).reshape(self.shape)
        return int(flat.size)

    def image(self, empty_rgb: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
        """Mean colour per cell ``(rows, cols, 3)`` uint8; cells never seen get ``empty_rgb``."""
        seen = self.count > 0
        out = np.empty((*self.shape, 3), dtype=np.uint8)
        out[:] = np.asarray(empty_rgb, dtype=np.uint8)
        mean = self.sum_rgb[seen] / self.count[seen][:, None]
        out[seen] = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
        return out


def texture_from_stereo(
    grid: TextureGrid,
    left: np.ndarray,
    right: np.ndarray,
    pose: tuple[float, float, float] | np.ndarray,
    camera: StereoCamera,
    cfg: SgbmConfig | None = None,
    max_depth_m: float = 12.0,
) -> int:
    """One stereo pair (RGB uint8 ``(H, W, 3)``) at body ``pose`` onto ``grid``; points added."""
    disp = disparity(left, right, cfg)
    pts_cam = points_from_disparity(disp, camera.K(), camera.baseline_m)
    colours = np.asarray(left).reshape(-1, 3)[disparity_valid(disp).reshape(-1)]
    near = pts_cam[:, 2] <= max_depth_m
    return grid.add_points(camera_to_world(pts_cam[near], pose, camera), colours[near])


def texture_from_frames(
    grid: TextureGrid,
    frames: Iterable[tuple[float, np.ndarray, np.ndarray]],
    trajectory_t_s: np.ndarray,
    trajectory_poses: np.ndarray,
    camera: StereoCamera,
    cfg: SgbmConfig | None = None,
    max_depth_m: float = 12.0,
) -> int:
    """Paint stereo frames ``(t_s, left, right)`` at poses interpolated in a trajectory.

    ``trajectory_t_s`` ``(N,)`` increasing, ``trajectory_poses`` ``(N, 3)`` (x_m, y_m, yaw_rad) —
    the truth, dead reckoning or the SLAM estimate. Yaw is unwrapped before interpolating;
    frames outside the trajectory's time span are skipped. Returns the points added.
    """
    t = np.asarray(trajectory_t_s, dtype=np.float64)
    poses = np.asarray(trajectory_poses, dtype=np.float64).reshape(-1, 3)
    if t.shape[0] != poses.shape[0] or t.shape[0] == 0:
        raise ConfigError("trajectory_poses", f"{poses.shape[0]} poses for {t.shape[0]} times")
    yaw = np.unwrap(poses[:, 2])
    added = 0
    for t_s, left, right in frames:
        if not t[0] <= t_s <= t[-1]:
            continue
        pose = (
            np.interp(t_s, t, poses[:, 0]),
            np.interp(t_s, t, poses[:, 1]),
            np.interp(t_s, t, yaw),
        )
        added += texture_from_stereo(grid, left, right, pose, camera, cfg, max_depth_m)
    return added
