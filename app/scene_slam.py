"""The viser layers of a PF-SLAM run: a view of its recorded steps, no algorithm.

* the occupancy grid on the ground (``z = 0``), an image texture of its known part, upscaled
  nearest-neighbour so cells stay sharp (at most ``GRID_MAX_PX`` a side). Every scan changes
  the grid a little, and the image (rebuilt, PNG-encoded, sent) is most of a step's cost, so
  the layers show the grid of step ``k − k mod grid_every`` (and of the run's last stored step
  there): the image is sent once per ``grid_every`` steps while playing, never while the
  cursor moves within those steps, and re-created only when the known part grew. With
  ``grid_every = 1`` (recordings; ``VIZLOC_SCENE_GRID_EVERY=1`` in the dashboard) each step
  shows its own grid;
* the particles, a point cloud coloured by normalised weight (as visual runs), placed at the
  estimate with the points relative to it (viser sends points as float16);
* the SLAM (red), dead-reckoning (orange) and truth (green) trails: one segment per step, in
  chunks (:class:`app.scene.ChunkedTrail`): showing step k sends the chunk of k (its segments
  after k collapsed onto point k) and the visibility of the chunks it crossed, not the whole
  trail; a chunk whose segments changed (a loop closure bent the trajectory) is sent again. The
  SLAM trail is the trajectory as known at step k: the corrected poses of the last loop closure
  at or before k (``corrected_poses``), then the estimates after it;
* the current scan rays from the estimate to each beam's return (cyan), and the estimate's frame
  with the robot (a red box) on it.

Positions are map-frame metres (the first scan at the origin), z up. The grid image's rows are
north up (:func:`vizloc.slam.grid.probability_image`), which is the image's +y in viser.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import viser

from app.scene import (
    RECORD_FPS,
    WEIGHT_LEGEND,
    ChunkedTrail,
    Focus,
    LegendEntry,
    SceneTarget,
    SceneView,
    Shown,
    css,
    record_steps,
    segments,
    weight_colors,
    yaw_wxyz,
)
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.replay import grid_at, grid_image, known_part, scan_world

GRID_MAX_PX = 1024
PARTICLE_Z_M = 0.15
TRAIL_Z_M = 0.08
SCAN_Z_M = 0.05
SLAM_RGB = (217, 45, 32)
DR_RGB = (247, 144, 9)
TRUTH_RGB = (18, 183, 106)
SCAN_RGB = (6, 174, 212)
ROBOT_RGB = SLAM_RGB
ROBOT_M = (0.5, 0.35, 0.25)  # length, width, height of the robot drawn at the estimate
CAMERA_SCALE_M = 2.0  # the follow cameras' unit: a few metres, so the scan around stays in view
_TRAIL_FIELDS = ("best_pose", "dead_reckoning", "corrected_poses")


def grid_texture(units_img: np.ndarray) -> np.ndarray:
    """``(h, w, 3)`` uint8 RGB texture of a north-up grid image ``(H, W)`` uint8."""
    h, w = units_img.shape
    side = max(h, w)
    if side <= GRID_MAX_PX:
        f = max(1, GRID_MAX_PX // side)
        img = np.repeat(np.repeat(units_img, f, axis=0), f, axis=1)
    else:
        s = GRID_MAX_PX / side
        size = (max(1, round(w * s)), max(1, round(h * s)))
        img = cv2.resize(units_img, size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))


def _filled(xy: np.ndarray, n: int) -> np.ndarray:
    """Unknown rows (NaN, and rows past ``n``) repeat the last known point (or the first)."""
    out = xy.copy()
    good = np.isfinite(out[:, 0])
    good[n:] = False
    if not good.any():
        return np.zeros_like(out)
    idx = np.where(good, np.arange(len(out)), 0)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(good))
    idx[:first] = first
    return out[idx]


class SlamLayers:
    """The handles of one SLAM run in a viser scene (``/slam/...``)."""

    def __init__(self, target: SceneTarget, grid_every: int = 1) -> None:
        if grid_every < 1:
            raise ValueError("grid_every must be at least 1")
        self.target = target
        self.grid_every = grid_every
        self._robot: viser.BoxHandle | None = None
        self._focus = Focus(0.0, 0.0, 0.0, CAMERA_SCALE_M, ((0.0, -10.0, 20.0), (0.0, 0.0, 0.0)))
        self.capacity = 0
        self._known = 0
        self._xy: dict[str, np.ndarray] = {}
        self._full: dict[str, np.ndarray] = {}
        self._closures: list[tuple[int, np.ndarray]] = []  # (step, corrected xy of steps ≤ it)
        self._bent: tuple[int, np.ndarray] | None = None  # (closure index, its SLAM segments)
        self._trails: dict[str, ChunkedTrail] = {}
        self._has_truth = False  # the truth trail is drawn only for a run with truth
        self._grid: viser.ImageHandle | None = None
        self._grid_key: tuple[Any, ...] | None = None
        self._grid_step: int | None = None
        self._cloud: viser.PointCloudHandle | None = None
        self._rays: viser.LineSegmentsHandle | None = None
        self._estimate: viser.FrameHandle | None = None
        self._n = 0

    # -- trails ----------------------------------------------------------------------------
    def _read_trails(self, store: RunStore, start: int, n: int) -> None:
        for k in range(start, n):
            rec = store.read(k, fields=_TRAIL_FIELDS)
            self._xy["slam"][k] = np.asarray(rec["best_pose"])[:2]
            self._xy["dr"][k] = np.asarray(rec["dead_reckoning"])[:2]
            truth = rec.get("truth_map_pose")
            if truth is not None:
                self._xy["truth"][k] = truth[:2]
            corrected = rec.get("corrected_poses")
            if corrected is not None:
                self._closures.append((k, np.asarray(corrected, dtype=np.float64)[:, :2]))
        self._known = n

    def _set_trails(self, store: RunStore, capacity: int) -> None:
        n = len(store)
        self.capacity = max(capacity, n, 1)
        self._xy = {k: np.full((self.capacity, 2), np.nan) for k in ("slam", "dr", "truth")}
        self._closures = []
        self._read_trails(store, 0, n)
        self._refill(n)
        scene = self.target.scene
        for name, rgb, width in (
            ("truth", TRUTH_RGB, 3.0),
            ("dr", DR_RGB, 3.0),
            ("slam", SLAM_RGB, 4.0),
        ):
            self._trails[name] = ChunkedTrail(
                scene, f"/slam/trail_{name}", self._full[name], rgb, width
            )
        self._has_truth = bool(np.isfinite(self._xy["truth"][:, 0]).any())

    def _refill(self, n: int) -> None:
        self._full = {k: segments(_filled(v, n), TRAIL_Z_M) for k, v in self._xy.items()}
        self._bent = None

    def _trail(self, name: str, k: int) -> np.ndarray:
        """All segments of trail ``name`` as known at step ``k`` (see the module docstring)."""
        if name != "slam":
            return self._full[name]
        last = -1
        for i, (step, _) in enumerate(self._closures):
            if step <= k:
                last = i
        if last < 0:
            return self._full["slam"]
        if self._bent is None or self._bent[0] != last:
            xy = self._xy["slam"].copy()
            corrected = self._closures[last][1]
            xy[: len(corrected)] = corrected
            self._bent = (last, segments(_filled(xy, self._known), TRAIL_Z_M))
        return self._bent[1]

    # -- per step --------------------------------------------------------------------------
    def grid_step(self, k: int, n: int) -> int:
        """The step whose grid step ``k`` shows (``n``: the steps stored; module docstring)."""
        return k if k == n - 1 else k - k % self.grid_every

    def _show_grid(self, store: RunStore, k: int) -> None:
        g = self.grid_step(k, len(store))
        if self._grid_step == g:
            return  # the grid shown is that step's: no image is sent
        grid = known_part(grid_at(store, g))  # the unknown margin is not sent
        img = grid_texture(grid_image(grid, GridConfig(**store.meta["config"]["grid"])))
        h, w = grid.shape
        width_m, height_m = w * grid.cell_m, h * grid.cell_m
        key = (grid.shape, grid.origin_xy_m, grid.cell_m)
        centre = (grid.origin_xy_m[0] + width_m / 2, grid.origin_xy_m[1] + height_m / 2, 0.0)
        if self._grid is None or key != self._grid_key:
            self._grid = self.target.scene.add_image(
                "/slam/grid", img, width_m, height_m, format="png", position=centre
            )
            self._grid_key = key
        else:
            self._grid.image = img
        self._grid_step = g

    def show(self, run_id: str, store: RunStore, k: int, capacity: int) -> int:
        """Show step ``k`` (the layers are one run's); returns the number of particles shown."""
        n = len(store)
        if not self._trails or capacity > self.capacity:
            self._set_trails(store, capacity)
        elif n > self._known:  # a live run grew
            self._read_trails(store, self._known, n)
            self._refill(n)
            self._has_truth = bool(np.isfinite(self._xy["truth"][:, 0]).any())
        rec = store.read(
            k,
            fields=(
                "particles",
                "log_w",
                "best_pose",
                "scan_ranges_m",
                "scan_angles_rad",
                "scan_valid",
            ),
        )
        p = np.asarray(rec["particles"], dtype=np.float64)
        pose = np.asarray(rec["best_pose"], dtype=np.float64)
        # viser sends points as float16: relative to the estimate they keep millimetres
        rel = p[:, :2] - pose[:2]
        pts = np.concatenate([rel, np.zeros((len(p), 1))], axis=1).astype(np.float32)
        cloud_at = (float(pose[0]), float(pose[1]), PARTICLE_Z_M)
        colors = weight_colors(np.asarray(rec["log_w"]))
        rays = None
        if "scan_ranges_m" in rec:
            ends, hit = scan_world(rec, pose)
            e = ends[hit]
            start = np.broadcast_to([pose[0], pose[1], SCAN_Z_M], (len(e), 3))
            end = np.concatenate([e, np.full((len(e), 1), SCAN_Z_M)], axis=1)
            rays = np.stack([start, end], axis=1).astype(np.float32)
            if len(rays) == 0:
                rays = np.zeros((1, 2, 3), np.float32)
        scene = self.target.scene
        with self.target.atomic():
            self._show_grid(store, k)
            for name, trail in self._trails.items():
                if name == "truth" and not self._has_truth:
                    continue
                trail.set_full(self._trail(name, k))
                trail.show(k)
            if self._cloud is None or len(pts) != self._n:
                self._cloud = scene.add_point_cloud(
                    "/slam/particles",
                    pts,
                    colors,
                    point_size=0.08,
                    point_shape="circle",
                    point_shading="flat",
                    position=cloud_at,
                )
            else:
                self._cloud.points = pts
                self._cloud.colors = colors
                self._cloud.position = cloud_at
            if rays is not None:
                if self._rays is None or self._rays.points.shape != rays.shape:
                    self._rays = scene.add_line_segments(
                        "/slam/scan", rays, SCAN_RGB, thickness=1.0, thickness_units="screen"
                    )
                else:
                    self._rays.points = rays
            if self._estimate is None:
                self._estimate = scene.add_frame(
                    "/slam/estimate", axes_length=0.6, axes_radius=0.04, origin_radius=0.08
                )
                length, width, height = ROBOT_M
                self._robot = scene.add_box(
                    "/slam/estimate/robot",
                    color=ROBOT_RGB,
                    dimensions=(length, width, height),
                    position=(0.0, 0.0, height / 2),
                    opacity=0.9,
                )
            yaw = float(pose[2])
            self._estimate.position = (float(pose[0]), float(pose[1]), TRAIL_Z_M)
            self._estimate.wxyz = yaw_wxyz(yaw)
        self._n = len(pts)
        self._focus = Focus(float(pose[0]), float(pose[1]), yaw, CAMERA_SCALE_M, self._overview())
        return self._n

    def _overview(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """A camera over the part of the map the run covers (tilted a little, north up)."""
        xy = self._xy["slam"][: max(self._known, 1)]
        good = xy[np.isfinite(xy[:, 0])]
        if len(good) == 0:
            return (0.0, -10.0, 20.0), (0.0, 0.0, 0.0)
        lo, hi = good.min(axis=0) - 5.0, good.max(axis=0) + 5.0
        centre = (lo + hi) / 2
        extent = float(max(hi - lo))
        look = (float(centre[0]), float(centre[1]), 0.0)
        return (float(centre[0]), float(centre[1] - 0.3 * extent), 1.8 * extent + 5.0), look

    def focus(self) -> Focus:
        """The estimate of the step shown last; the overview frames the run's trajectory."""
        return self._focus

    def legend(self) -> list[LegendEntry]:
        out = [
            LegendEntry("SLAM estimate, its trajectory and the robot", css(SLAM_RGB)),
            LegendEntry("dead reckoning", css(DR_RGB)),
            LegendEntry("truth", css(TRUTH_RGB)),
            LegendEntry("scan rays", css(SCAN_RGB)),
            WEIGHT_LEGEND,
            LegendEntry("occupancy grid: free, occupied", "#ffffff", "#000000"),
        ]
        if not self._has_truth:
            del out[2]
        return out


def show_slam(
    view: SceneView, run_id: str, store: RunStore, k: int, capacity: int, grid_every: int = 1
) -> Shown:
    """Show step ``k`` of the SLAM run ``run_id`` (a new run clears the scene); its grid is
    that of step ``k − k mod grid_every`` (:meth:`SlamLayers.grid_step`)."""
    return view.show(
        f"slam:{run_id}",
        lambda target: SlamLayers(target, grid_every),
        run_id,
        store,
        k,
        capacity,
    )


def record_slam_run(
    store: RunStore, out_path: Path, fps: float = RECORD_FPS, max_frames: int = 600
) -> int:
    """A ``.viser`` recording of a SLAM run (as :func:`app.scene_route.record_run` for visual runs):
    at most ``max_frames`` evenly chosen steps (:func:`app.scene.record_steps`). Returns the
    number of frames recorded."""
    n = len(store)

    def show(p: SceneView, k: int) -> None:
        show_slam(p, "recording", store, k, n)

    return record_steps(n, show, out_path, fps, max_frames)
