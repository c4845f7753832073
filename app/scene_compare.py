"""The viser layers of a comparison: several runs of one input in one scene, a colour each.

What the compare page (``compare.html``) draws on its 2-D map, in 3-D: the mapped route of a
visual run (grey) or the final occupancy grid of the first SLAM run on the ground; the truth
of the first run (green); and for every run its estimate trail up to the cursor and a marker
at its estimate there, in the run's colour (:data:`RUN_COLORS`, the colours of
``GET /api/compare`` too). The cursor is an *input* (query frame, scan index): a run shows its
last step at or before it, so runs that skipped inputs stay aligned.

Where runs agree, their trails lie on one another: each run's trail is drawn thinner and a
little higher than the one before, so all colours show. Trails are chunked
(:class:`app.scene.ChunkedTrail`): moving the cursor sends each run the chunk of its step (the
segments after it collapsed onto it) and the visibility of the chunks it crossed. Positions
are local metres (x east, y north, z up), from :func:`vizloc.run.kinds.track_of`.
"""

from __future__ import annotations

import numpy as np
import viser

from app.scene import (
    ChunkedTrail,
    Focus,
    LegendEntry,
    SceneTarget,
    SceneView,
    Shown,
    segments,
)
from app.scene_route import overview_camera
from app.scene_slam import grid_texture
from vizloc.run.compare import Track
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.replay import grid_at, grid_image, known_part

RUN_COLORS = (
    "#d92d20",
    "#2563eb",
    "#7a5af8",
    "#f79009",
    "#0e9384",
    "#c11574",
    "#475467",
    "#067647",
)
TRUTH_RGB = (18, 183, 106)
ROUTE_RGB = (150, 150, 150)
TRAIL_Z_M = 0.25  # each run a little higher than the one before, so equal trails stay visible
TRAIL_STEP_Z_M = 0.05
TRAIL_PX = 3.0  # the last run's trail width; each run before it TRAIL_STEP_PX wider
TRAIL_STEP_PX = 3.0


def run_color(i: int) -> str:
    """The colour of the ``i``-th run of a comparison."""
    return RUN_COLORS[i % len(RUN_COLORS)]


def _rgb(color: str) -> tuple[int, int, int]:
    return int(color[1:3], 16), int(color[3:5], 16), int(color[5:7], 16)


def _filled(xy: np.ndarray) -> np.ndarray:
    """``(T, 2)`` with NaN rows replaced by the last finite one (or the first finite one)."""
    good = np.isfinite(xy[:, 0])
    if not good.any():
        return np.zeros_like(xy)
    idx = np.where(good, np.arange(len(xy)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: int(np.argmax(good))] = int(np.argmax(good))
    return xy[idx]


class CompareLayers:
    """The handles of one comparison (``/compare/...``); ``names``: the runs' labels."""

    def __init__(
        self,
        target: SceneTarget,
        tracks: list[Track],
        names: list[str],
        first_store: RunStore | None = None,
    ) -> None:
        self.target = target
        self.tracks = tracks
        self.names = names
        self._full = [segments(_filled(t.xy_m), TRAIL_Z_M + i * TRAIL_STEP_Z_M)
                      for i, t in enumerate(tracks)]  # fmt: skip
        self._truth_full = None
        truth = tracks[0].truth_xy_m
        if np.isfinite(truth[:, 0]).any():
            self._truth_full = segments(_filled(truth), TRAIL_Z_M - 0.1)
        pts = np.concatenate([t.xy_m for t in tracks] + [truth])
        route = tracks[0].route_xy_m
        if route is not None:
            pts = np.concatenate([pts, route])
        pts = pts[np.isfinite(pts[:, 0])]
        self._box = pts if len(pts) else np.zeros((1, 2))
        extent = float(np.ptp(self._box, axis=0).max()) if len(self._box) > 1 else 10.0
        self._scale_m = float(np.clip(extent / 60.0, 0.3, 5.0))
        self._focus = Focus(0.0, 0.0, 0.0, self._scale_m, overview_camera(self._box))
        scene = target.scene
        if route is not None:
            scene.add_line_segments(
                "/compare/route", segments(route, 0.0), ROUTE_RGB, thickness=3.0,
                thickness_units="screen",
            )  # fmt: skip
        elif first_store is not None and len(first_store):
            self._add_grid(first_store)
        self._truth = None
        if self._truth_full is not None:
            self._truth = ChunkedTrail(scene, "/compare/truth", self._truth_full, TRUTH_RGB, 3.0)
        self._trails: list[ChunkedTrail] = []
        self._marks: list[viser.IcosphereHandle] = []
        for i, full in enumerate(self._full):
            rgb = _rgb(run_color(i))
            # where runs agree their trails lie on one another: the first thickest, each next
            # one thinner and higher, so every colour shows as a stripe
            width = TRAIL_PX + TRAIL_STEP_PX * (len(tracks) - 1 - i)
            self._trails.append(ChunkedTrail(scene, f"/compare/run{i}/trail", full, rgb, width))
            self._marks.append(
                scene.add_icosphere(
                    f"/compare/run{i}/estimate", radius=self._scale_m * 0.6, color=rgb
                )
            )

    def _add_grid(self, store: RunStore) -> None:
        grid = known_part(grid_at(store, len(store) - 1))
        img = grid_texture(grid_image(grid, GridConfig(**store.meta["config"]["grid"])))
        h, w = grid.shape
        width_m, height_m = w * grid.cell_m, h * grid.cell_m
        centre = (grid.origin_xy_m[0] + width_m / 2, grid.origin_xy_m[1] + height_m / 2, 0.0)
        self.target.scene.add_image(
            "/compare/grid", img, width_m, height_m, format="png", position=centre
        )

    def show(self, run_id: str, store: RunStore, k: int, capacity: int) -> int:
        """Show every run at input ``k`` (``run_id``, ``store``, ``capacity`` are unused: the
        layers hold the runs' tracks); returns 0 (no particles)."""
        heading_of = None
        with self.target.atomic():
            for i, t in enumerate(self.tracks):
                upto = int(np.searchsorted(t.align, k, side="right"))  # steps at inputs ≤ k
                j = max(upto - 1, 0)
                self._trails[i].show(j)
                xy = _filled(t.xy_m)
                x, y = (float(v) for v in xy[j])
                self._marks[i].position = (x, y, TRAIL_Z_M + i * TRAIL_STEP_Z_M)
                self._marks[i].visible = upto > 0
                if heading_of is None:
                    back = xy[max(j - 3, 0)]
                    yaw = float(np.arctan2(y - back[1], x - back[0])) if j else 0.0
                    heading_of = (x, y, yaw)
            if self._truth is not None:
                t0 = self.tracks[0]
                j0 = max(int(np.searchsorted(t0.align, k, side="right")) - 1, 0)
                self._truth.show(j0)
        if heading_of is not None:
            x, y, yaw = heading_of
            self._focus = Focus(x, y, yaw, self._scale_m, self._focus.overview)
        return 0

    def focus(self) -> Focus:
        """The first run's estimate at the cursor (heading from its last few steps)."""
        return self._focus

    def legend(self) -> list[LegendEntry]:
        out = [LegendEntry(n, run_color(i)) for i, n in enumerate(self.names)]
        if self._truth is not None:
            out.append(LegendEntry("truth", "#12b76a"))
        if self.tracks[0].route_xy_m is not None:
            out.append(LegendEntry("mapped route", "#969696"))
        return out


def show_compare(
    view: SceneView,
    key: str,
    tracks: list[Track],
    names: list[str],
    first_store: RunStore,
    k: int,
) -> Shown:
    """Show the comparison ``key`` (its runs' ``tracks``) at input ``k``."""
    return view.show(
        key,
        lambda target: CompareLayers(target, tracks, names, first_store),
        key,
        first_store,
        k,
        0,
    )
