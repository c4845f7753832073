"""The viser layers of visual runs: a view of their recorded steps on the map, no algorithm.

Static layers are sent once per map (the route polyline, key-frame positions, key-frame camera
frustums with their thumbnails, at most ``MAX_FRUSTUMS``, under one group node that a follow
camera hides: :meth:`RouteLayers.declutter`) or once per run
(the trail buffers); per step only properties change: the particle cloud's points and colours
(coloured by normalised weight, dark blue → yellow), the estimate's pose with a vehicle box,
the trails, the red query frustum on the vehicle textured with the step's query frame
(``query_image``), the blue best-match frustum moved onto the step's best key frame and
textured with its thumbnail (both images sent only when they change), and the belief heat
line on the ground: the route cut into ``B`` cells of arc length (sent once per map as line segments), each
coloured per step by the particles' normalised weight in it (dark → red → yellow).

A trail is a fixed buffer of ``capacity`` segments (the run's step count), drawn as chunks
(:class:`app.scene.ChunkedTrail`): showing step k draws the chunks before k whole, k's own
with the segments after k collapsed onto the point of step k, and hides the later ones, so
scrubbing never adds nodes and a step sends one chunk's points, not the whole trail. Positions are local ENU metres (x east, y north,
z up); particles float ``PARTICLE_Z_M`` above the ground.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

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
    camera_wxyz,
    css,
    record_steps,
    segments,
    weight_colors,
    yaw_wxyz,
)
from vizloc.route.keyframes import KeyframeMap
from vizloc.run.store import RunStore

QueryImage = Callable[[int], "np.ndarray | None"]  # frame index → (h, w, 3) uint8 RGB

PARTICLE_Z_M = 0.4
TRAIL_Z_M = 0.2

_ROUTE_POINTS = 2000
_TRAIL_FIELDS = ("estimate_xy_m", "truth_s_m")
MAX_FRUSTUMS = 150  # key-frame frustums with thumbnails (evenly chosen on longer maps)
CAMERA_Z_M = 1.5
BEST_RGB = (37, 99, 235)
QUERY_RGB = EST_RGB = (220, 40, 40)
TRUTH_RGB = (30, 200, 80)
KEYFRAME_RGB = (40, 160, 60)
ROUTE_RGB = (90, 90, 90)
VEHICLE_M = (4.5, 1.8, 1.5)  # length, width, height of the estimate's vehicle
BELIEF_Z_M = 0.1  # the heat line lies just above the route (z = 0)
BELIEF_MAX_CELLS = 400  # cells of the belief line along the route
BELIEF_PX = 7.0  # its width on the screen
# heat ramp from no belief to the heaviest cell, RGB stops at t = 0, 1/3, 2/3, 1
_HEAT = np.array([[45, 45, 60], [150, 30, 110], [235, 80, 30], [255, 230, 70]], np.float64)
_HEAT_LOW, _HEAT_HIGH = (45, 45, 60), (255, 230, 70)


def belief_edges(kmap: KeyframeMap) -> np.ndarray:
    """``(B + 1,)`` arc-length cell edges [m] over the map's route, about one per key frame."""
    s0 = float(kmap.s_m[0]) if kmap.size else 0.0
    s1 = max(float(kmap.s_m[-1]) if kmap.size else 0.0, s0 + 1e-3)
    cells = int(np.clip(round((s1 - s0) / max(kmap.keyframe_spacing_m, 1e-3)), 1, BELIEF_MAX_CELLS))
    return np.linspace(s0, s1, cells + 1)


def belief_histogram(s_m: np.ndarray, log_w: np.ndarray, edges_m: np.ndarray) -> np.ndarray:
    """``(B,)`` share of the particle weight in each cell ``[edges[i], edges[i+1])``; sums to 1.

    s_m, log_w: ``(N,)`` particle arc lengths and log weights (unnormalised is fine); particles
    beyond the ends count in the end cells. With no finite weight every particle counts alike.
    """
    s = np.asarray(s_m, dtype=np.float64)
    lw = np.asarray(log_w, dtype=np.float64)
    cells = len(edges_m) - 1
    finite = np.isfinite(lw)
    if not finite.any():
        w = np.ones_like(lw)
    else:
        w = np.where(finite, np.exp(lw - np.max(lw[finite])), 0.0)  # w = exp(lw - max lw)
    idx = np.clip(np.searchsorted(edges_m, s, side="right") - 1, 0, cells - 1)
    hist = np.bincount(idx, weights=w, minlength=cells)[:cells]
    total = float(hist.sum())
    return hist / total if total > 0 else hist


def heat_colors(belief: np.ndarray) -> np.ndarray:
    """``(B, 3)`` uint8 colours of cells from their belief ``(B,)``, scaled to the heaviest."""
    b = np.asarray(belief, dtype=np.float64)
    peak = float(b.max()) if b.size else 0.0
    t = np.sqrt(b / peak) if peak > 0 else np.zeros_like(b)  # sqrt: thin tails stay visible
    x = t * (len(_HEAT) - 1)
    lo = np.minimum(x.astype(int), len(_HEAT) - 2)
    f = (x - lo)[:, None]
    return np.rint(_HEAT[lo] * (1 - f) + _HEAT[lo + 1] * f).astype(np.uint8)


def overview_camera(
    xy_m: np.ndarray, elevation_deg: float = 50.0
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(position, look_at)`` of a camera that frames the route ``xy_m (M, 2)`` in a wide view.

    The camera looks at the route's centre from the side of its main axis (its principal
    direction), tilted down ``elevation_deg``, so a long route lies across the landscape
    view instead of along its short side; the distance fits the route's length in the
    viewer's horizontal field of view.
    """
    pts = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return (0.0, -10.0, 10.0), (0.0, 0.0, 0.0)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    d = pts - pts.mean(axis=0)
    _, vecs = np.linalg.eigh(d.T @ d)
    axis = vecs[:, -1]  # the route's main direction
    side = np.array([-axis[1], axis[0]])
    along = d @ axis
    across = d @ side
    length = max(float(np.ptp(along)), 2.0 * float(np.ptp(across)), 5.0)
    dist = 0.5 * length + 3.0
    el = np.radians(elevation_deg)
    pos = centre - side * dist * np.cos(el)
    return (float(pos[0]), float(pos[1]), float(dist * np.sin(el))), (
        float(centre[0]),
        float(centre[1]),
        0.0,
    )


class RouteLayers:
    """The handles of the visual runs of one map in a viser scene (``/map/...``, ``/run/...``)."""

    def __init__(
        self,
        target: SceneTarget,
        map_key: str,
        kmap: KeyframeMap,
        query_image: QueryImage | None = None,
    ) -> None:
        self.target = target
        self._query_image = query_image
        self._query: viser.CameraFrustumHandle | None = None
        self._vehicle: viser.BoxHandle | None = None
        self._thumbs: dict[int, np.ndarray | None] = {}
        self._best_kf: int | None = None
        self._frame_shown: int | None = None
        self._focus = Focus(0.0, 0.0, 0.0, VEHICLE_M[0], overview_camera(kmap.xy_m))
        self._kmap = kmap
        self._map_key: str | None = None
        self._wanted_map = map_key
        self._run_id: str | None = None
        self._n = 0
        self._est_full = np.zeros((1, 2, 3), np.float32)
        self._truth_full: np.ndarray | None = None
        self._cloud: viser.PointCloudHandle | None = None
        self._est_trail: ChunkedTrail | None = None
        self._truth_trail: ChunkedTrail | None = None
        self._estimate: viser.FrameHandle | None = None
        self._trails_len = 0
        self._point_size = 0.5
        self._best: viser.CameraFrustumHandle | None = None
        self._frustum_of: set[int] = set()
        self._keyframes_cam: viser.FrameHandle | None = None
        self._decluttered = False
        self._belief: viser.LineSegmentsHandle | None = None
        self._belief_edges = np.zeros(2)

    # -- static layers ---------------------------------------------------------------------
    def _set_map(self, key: str, kmap: KeyframeMap) -> None:
        scene = self.target.scene
        xy = np.asarray(kmap.frames_xy_m, dtype=np.float64)
        if len(xy) > _ROUTE_POINTS:
            xy = xy[np.linspace(0, len(xy) - 1, _ROUTE_POINTS).round().astype(int)]
        scene.add_line_segments(
            "/map/route", segments(xy, 0.0), ROUTE_RGB, thickness=3.0, thickness_units="screen"
        )
        kf = np.concatenate([kmap.xy_m, np.full((kmap.size, 1), 0.05)], axis=1)
        scene.add_point_cloud(
            "/map/keyframes",
            kf.astype(np.float32),
            KEYFRAME_RGB,
            point_size=0.6,
            point_shape="circle",
        )
        self._add_frustums(kmap)
        lo, hi = kmap.xy_m.min(axis=0), kmap.xy_m.max(axis=0)
        extent = float(max(hi - lo).max()) if kmap.size else 10.0
        self._add_belief(kmap)
        self._point_size = max(0.4, extent / 120.0)
        self._map_key = key

    def _add_frustums(self, kmap: KeyframeMap) -> None:
        """Key-frame cameras with their thumbnails (sent once) and the best-match marker."""
        scene = self.target.scene
        scale = float(np.clip(kmap.keyframe_spacing_m * 0.6, 0.3, 5.0))
        chosen = np.unique(np.linspace(0, kmap.size - 1, min(kmap.size, MAX_FRUSTUMS)).round())
        aspect = 4 / 3
        # the group of the map's frustums: one visibility flag hides them all (declutter)
        self._keyframes_cam = scene.add_frame(
            "/map/keyframes_cam", show_axes=False, visible=not self._decluttered
        )
        for k in chosen.astype(int):
            thumb = cv2.imread(str(kmap.thumbnail_path(k)), cv2.IMREAD_COLOR)
            image = None if thumb is None else thumb[:, :, ::-1]
            if image is not None:
                aspect = image.shape[1] / image.shape[0]
            scene.add_camera_frustum(
                f"/map/keyframes_cam/{k:06d}",
                fov=1.0,
                aspect=aspect,
                scale=scale,
                color=(120, 120, 120),
                image=image,
                wxyz=camera_wxyz(float(kmap.yaw_rad[k])),
                position=(float(kmap.xy_m[k, 0]), float(kmap.xy_m[k, 1]), CAMERA_Z_M),
            )
        self._best = scene.add_camera_frustum(
            "/run/best_match",
            fov=1.0,
            aspect=aspect,
            scale=scale * 1.6,
            thickness=0.08,
            color=BEST_RGB,
            visible=False,
        )
        # the query frame at the estimate: a camera on the vehicle, textured per step
        self._query = scene.add_camera_frustum(
            "/run/query_frame",
            fov=1.0,
            aspect=aspect,
            scale=scale * 1.6,
            thickness=0.08,
            color=QUERY_RGB,
            visible=False,
        )
        self._frustum_of = {int(k) for k in chosen}

    def _add_belief(self, kmap: KeyframeMap) -> None:
        """The belief heat line: one ground segment per arc-length cell, all cold until a step."""
        edges = belief_edges(kmap)
        ends = kmap.point_at(edges)  # (B + 1, 2)
        z = np.full((len(edges), 1), BELIEF_Z_M)
        p = np.concatenate([ends, z], axis=1)
        segments = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)  # (B, 2, 3)
        colors = np.repeat(heat_colors(np.zeros(len(edges) - 1))[:, None, :], 2, axis=1)
        self._belief = self.target.scene.add_line_segments(
            "/run/belief",
            segments,
            colors,
            thickness=BELIEF_PX,
            thickness_units="screen",  # a world-wide band would fill a follow camera's view
        )
        self._belief_edges = edges

    def _set_run(self, run_id: str, kmap: KeyframeMap, store: RunStore, capacity: int) -> None:
        scene = self.target.scene
        n = len(store)
        est = np.full((max(capacity, n, 1), 2), np.nan)
        truth = np.full_like(est, np.nan)
        for k in range(n):
            rec = store.read(k, fields=_TRAIL_FIELDS)
            est[k] = rec["estimate_xy_m"]
            if rec.get("truth_s_m") is not None:
                truth[k] = kmap.point_at(np.array([rec["truth_s_m"]]))[0]
        self._fill_trails(est, truth, n)
        self._est_trail = ChunkedTrail(scene, "/run/estimate_trail", self._est_full, EST_RGB, 4.0)
        self._truth_trail = None
        if self._truth_full is not None:
            self._truth_trail = ChunkedTrail(
                scene, "/run/truth_trail", self._truth_full, TRUTH_RGB, 3.0
            )
        self._estimate = scene.add_frame(
            "/run/estimate", axes_length=3.0, axes_radius=0.25, origin_radius=0.6
        )
        length, width, height = VEHICLE_M
        self._vehicle = scene.add_box(
            "/run/estimate/vehicle",
            color=EST_RGB,
            dimensions=(length, width, height),
            position=(0.0, 0.0, height / 2),
            opacity=0.85,
        )
        self._cloud = None
        self._run_id = run_id
        self._est_xy, self._truth_xy = est, truth

    def _fill_trails(self, est: np.ndarray, truth: np.ndarray, n: int) -> None:
        """Trail buffers from the positions known so far (unknown ones repeat the last)."""
        est = est.copy()
        truth = truth.copy()
        last = max(n, 1)
        est[last:] = est[last - 1] if n else 0.0
        self._est_full = segments(np.nan_to_num(est), TRAIL_Z_M)
        has_truth = bool(np.isfinite(truth[:last, 0]).any())
        if has_truth:
            good = truth[:last]
            good = np.where(np.isfinite(good), good, np.nanmean(good, axis=0))
            truth[:last] = good
            truth[last:] = good[-1]
            self._truth_full = segments(truth, TRAIL_Z_M)
        else:
            self._truth_full = None
        self._trails_len = n

    def declutter(self, on: bool) -> None:
        """Hide (``on``) or show the map's key-frame frustums. A camera behind the vehicle looks
        along the route through every frustum standing on it, so the follow cameras hide them:
        the matched key frame stays (the blue best-match frustum with its thumbnail), and so do
        the key frames' positions on the ground (green points)."""
        if on == self._decluttered:
            return
        self._decluttered = on
        if self._keyframes_cam is not None:
            self._keyframes_cam.visible = not on

    # -- per step --------------------------------------------------------------------------
    def focus(self) -> Focus:
        """The estimate of the step shown last; the overview frames the map's route."""
        return self._focus

    def legend(self) -> list[LegendEntry]:
        out = [
            LegendEntry("estimate, its trail and the query frame", css(EST_RGB)),
            LegendEntry("truth trail", css(TRUTH_RGB)),
            LegendEntry("best-matching key frame", css(BEST_RGB)),
            LegendEntry("key frames of the map", css(KEYFRAME_RGB)),
            LegendEntry("mapped route", css(ROUTE_RGB)),
            WEIGHT_LEGEND,
            LegendEntry("belief along the route, none → most", css(_HEAT_LOW), css(_HEAT_HIGH)),
        ]
        if self._truth_trail is None:
            del out[1]
        return out

    def _thumb(self, k: int) -> np.ndarray | None:
        """Key frame ``k``'s thumbnail (RGB), read once."""
        if k not in self._thumbs:
            if len(self._thumbs) > 4 * MAX_FRUSTUMS:
                self._thumbs.clear()
            thumb = cv2.imread(str(self._kmap.thumbnail_path(k)), cv2.IMREAD_COLOR)
            self._thumbs[k] = None if thumb is None else np.ascontiguousarray(thumb[:, :, ::-1])
        return self._thumbs[k]

    def show(self, run_id: str, store: RunStore, k: int, capacity: int) -> int:
        """Show step ``k`` of run ``run_id``; the map's layers are sent on the first step."""
        kmap = self._kmap
        if self._map_key is None:
            self._set_map(self._wanted_map, kmap)
            self._run_id = None
        n = len(store)
        if run_id != self._run_id or capacity > len(self._est_full) + 1:
            self._set_run(run_id, kmap, store, capacity)
        elif n > self._trails_len:  # a live run grew: extend the buffers' known part
            for j in range(self._trails_len, n):
                rec = store.read(j, fields=_TRAIL_FIELDS)
                self._est_xy[j] = rec["estimate_xy_m"]
                if rec.get("truth_s_m") is not None:
                    self._truth_xy[j] = kmap.point_at(np.array([rec["truth_s_m"]]))[0]
            self._fill_trails(self._est_xy, self._truth_xy, n)
            if self._est_trail is not None:
                self._est_trail.set_full(self._est_full)
            if self._truth_trail is not None and self._truth_full is not None:
                self._truth_trail.set_full(self._truth_full)
        rec = store.read(k)
        s = np.asarray(rec["particles"][:, 0], dtype=np.float64)
        xy = kmap.point_at(s)
        pts = np.concatenate([xy, np.full((len(xy), 1), PARTICLE_Z_M)], axis=1)
        colors = weight_colors(rec["log_weights"])
        yaw = float(rec["estimate_yaw_rad"])
        ex, ey = (float(v) for v in rec["estimate_xy_m"])
        with self.target.atomic():
            if self._cloud is None or len(pts) != self._n:
                self._cloud = self.target.scene.add_point_cloud(
                    "/run/particles",
                    pts.astype(np.float32),
                    colors,
                    point_size=0.5,
                    point_shape="circle",
                    point_shading="flat",
                )
            else:
                self._cloud.points = pts.astype(np.float32)
                self._cloud.colors = colors
            assert self._est_trail is not None and self._estimate is not None
            self._est_trail.show(k)
            if self._truth_trail is not None:
                self._truth_trail.show(k)
            self._estimate.position = (ex, ey, TRAIL_Z_M)
            self._estimate.wxyz = yaw_wxyz(yaw)
            if self._best is not None and len(rec["top_idx"]):
                best = int(rec["top_idx"][0])
                self._best.position = (
                    float(kmap.xy_m[best, 0]),
                    float(kmap.xy_m[best, 1]),
                    CAMERA_Z_M + 0.5,  # above the key frame's own frustum
                )
                self._best.wxyz = camera_wxyz(float(kmap.yaw_rad[best]))
                if best != self._best_kf:
                    self._best.image = self._thumb(best)
                    self._best_kf = best
                self._best.visible = True
            if self._query is not None:
                self._query.position = (ex, ey, CAMERA_Z_M + 0.5)
                self._query.wxyz = camera_wxyz(yaw)
                frame = int(rec["frame_index"])
                if self._query_image is not None and frame != self._frame_shown:
                    self._query.image = self._query_image(frame)
                    self._frame_shown = frame
                self._query.visible = True
            if self._belief is not None:
                belief = belief_histogram(s, rec["log_weights"], self._belief_edges)
                self._belief.colors = np.repeat(heat_colors(belief)[:, None, :], 2, axis=1)
        self._n = len(pts)
        self._focus = Focus(ex, ey, yaw, VEHICLE_M[0], self._focus.overview)
        return self._n


def show_route(
    view: SceneView,
    run_id: str,
    map_key: str,
    kmap: KeyframeMap,
    store: RunStore,
    k: int,
    capacity: int,
    query_image: QueryImage | None = None,
) -> Shown:
    """Show step ``k`` of the visual run ``run_id`` on the map ``map_key`` (its static layers
    are sent again only when the map changes); ``query_image(frame_index)`` is the query
    frame (RGB, small) the query frustum shows."""
    return view.show(
        f"map:{map_key}",
        lambda target: RouteLayers(target, map_key, kmap, query_image),
        run_id,
        store,
        k,
        capacity,
    )


def record_run(
    kmap: KeyframeMap,
    store: RunStore,
    out_path: Path,
    fps: float = RECORD_FPS,
    max_frames: int = 600,
) -> int:
    """Write a ``.viser`` recording of a run (played by viser's client with ``?playbackPath=``),
    at most ``max_frames`` evenly chosen steps (:func:`record_steps`)."""
    n = len(store)

    def show(p: SceneView, k: int) -> None:
        show_route(p, "recording", "recording", kmap, store, k, n)

    return record_steps(n, show, out_path, fps, max_frames)
