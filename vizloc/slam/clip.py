"""Video frames of a PF-SLAM run's steps: the clip painter of the SLAM kind.

One frame per stored step (numpy and OpenCV): the occupancy grid after the step, north up, in
a view fixed for the whole clip (the known part of the grid at the clip's last step and every
trajectory up to it), with the trajectories as known at the step — SLAM's estimate (red; after
a loop closure the corrected one), dead reckoning (orange), the truth (green) —, the particles
(coloured by weight), the scan from the estimate (cyan) and the robot. Layouts as the visual
painter's (:mod:`vizloc.route.clip`): ``present`` (a band of big numbers: step, time, error,
ESS, speed; the grid large) and ``panels`` (the grid, the step's numbers, error and ESS over
the clip with a cursor).

The grid is rebuilt incrementally while the steps are painted in order (the step's snapshot or
its delta on the previous grid, :mod:`vizloc.slam.replay`), so a frame never replays from the
last snapshot.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from vizloc.media import draw
from vizloc.media.draw import Box, Figure
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig, OccupancyGrid
from vizloc.slam.replay import (
    GRID_FIELDS,
    SNAPSHOT_KEY,
    grid_at,
    grid_image,
    image_lut,
    known_part,
    scan_world,
)

SIZE = (1280, 720)  # (width, height)
_TABLE_FIELDS = ("best_pose", "dead_reckoning", "corrected_poses", "loop_step")


class SlamPainter:
    """Paints step ``k`` of a SLAM run as a ``SIZE`` frame (see the module docstring);
    ``steps`` is the clip's first and last step. Fastest in increasing ``k``."""

    size = SIZE

    def __init__(self, store: RunStore, layout: str, steps: tuple[int, int]) -> None:
        self.store, self.layout, self.steps = store, layout, steps
        self.cfg = GridConfig(**store.meta["config"]["grid"])
        last = steps[1]
        n = last + 1
        self.online = np.full((n, 2), np.nan)
        self.dr = np.full((n, 2), np.nan)
        self.truth = np.full((n, 2), np.nan)
        self.t_s = np.zeros(n)
        self.ess = np.zeros(n)
        self.closures: list[tuple[int, np.ndarray]] = []  # (step, corrected xy of steps 0…step)
        for k in range(n):
            rec = store.read(k, fields=_TABLE_FIELDS)
            self.online[k] = np.asarray(rec["best_pose"], dtype=np.float64)[:2]
            self.dr[k] = np.asarray(rec["dead_reckoning"], dtype=np.float64)[:2]
            if rec.get("truth_map_pose") is not None:
                self.truth[k] = np.asarray(rec["truth_map_pose"], dtype=np.float64)[:2]
            self.t_s[k], self.ess[k] = float(rec["t_s"]), float(rec["ess"])
            if rec.get("corrected_poses") is not None:
                xy = np.asarray(rec["corrected_poses"], dtype=np.float64)[:, :2]
                self.closures.append((k, xy))
        self.error = np.hypot(*(self.online - self.truth).T)
        self.n_particles = int(store.meta["config"]["n_particles"])
        self._grid: OccupancyGrid | None = None
        self._grid_k = -2
        self._img = np.zeros((1, 1), np.uint8)
        self._bg: np.ndarray | None = None  # the static parts (_background)
        self._box: dict[str, Any] = {}
        self._view = self._view_bounds(grid_at(store, last))
        self._unknown = int(
            grid_image(OccupancyGrid(np.zeros((1, 1), np.int16), (0, 0), 1), self.cfg)[0, 0]
        )

    def close(self) -> None:
        self._grid = None

    def _view_bounds(self, grid: OccupancyGrid) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` m: every trajectory of the clip with a margin (at least 4 m, a
        quarter of its extent), within the known part of the grid (long beams into the
        unknown would leave the paths small)."""
        g = known_part(grid)
        h, w = g.shape
        gx0, gy0 = g.origin_xy_m
        gx1, gy1 = gx0 + w * g.cell_m, gy0 + h * g.cell_m
        allp = np.concatenate([self.online, self.dr, self.truth])
        allp = allp[np.isfinite(allp).all(axis=1)]
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        pad = max(4.0, 0.25 * float(np.max(hi - lo)))
        return (
            float(max(lo[0] - pad, min(gx0, lo[0]))),
            float(max(lo[1] - pad, min(gy0, lo[1]))),
            float(min(hi[0] + pad, max(gx1, hi[0]))),
            float(min(hi[1] + pad, max(gy1, hi[1]))),
        )

    # -- the grid --------------------------------------------------------------------------
    def grid(self, k: int) -> OccupancyGrid:
        """The grid after step ``k``: the previous one plus step k's delta when painting in
        order (its image, ``self._img``, is updated at the changed cells only)."""
        if self._grid is not None and k == self._grid_k + 1:
            rec = self.store.read(k, fields=GRID_FIELDS)
            if rec.get(SNAPSHOT_KEY) is not None:
                units = np.array(rec[SNAPSHOT_KEY], dtype=np.int16)
                origin = (float(rec["grid_origin_xy_m"][0]), float(rec["grid_origin_xy_m"][1]))
                self._set_grid(OccupancyGrid(units, origin, float(rec["grid_cell_m"])))
            elif tuple(rec["grid_shape"]) == self._grid.shape:
                h, w = self._grid.shape
                idx = np.cumsum(np.asarray(rec["grid_delta_gaps"], dtype=np.int64))
                new = np.asarray(rec["grid_delta_units"], dtype=np.int16)
                self._grid.units.reshape(-1)[idx] = new  # the painter's own copy
                c = self.cfg
                lut = image_lut(c)
                self._img[h - 1 - idx // w, idx % w] = lut[
                    np.clip(new, c.min_units, c.max_units) - c.min_units
                ]
            else:
                self._set_grid(grid_at(self.store, k))
        elif k != self._grid_k:
            self._set_grid(grid_at(self.store, k))
        self._grid_k = k
        assert self._grid is not None
        return self._grid

    def _set_grid(self, g: OccupancyGrid) -> None:
        self._grid = OccupancyGrid(np.array(g.units), g.origin_xy_m, g.cell_m)
        self._img = np.array(grid_image(self._grid, self.cfg))  # (H, W), top row = highest y

    def _map(self, img: np.ndarray, k: int, rec: dict[str, Any], inner: Box) -> None:
        x, y, w, h = inner
        vx0, vy0, vx1, vy1 = self._view
        scale = min(w / (vx1 - vx0), h / (vy1 - vy0))  # px per m
        tw, th = round((vx1 - vx0) * scale), round((vy1 - vy0) * scale)
        ox, oy = x + (w - tw) // 2, y + (h - th) // 2

        def px(p: np.ndarray) -> np.ndarray:
            p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
            return np.stack([ox + (p[:, 0] - vx0) * scale, oy + (vy1 - p[:, 1]) * scale], axis=1)

        g = self.grid(k)
        gh, gw = g.shape
        # the view in image cells (north up), padded with unknown where it leaves the grid
        c0 = math.floor((vx0 - g.origin_xy_m[0]) / g.cell_m)
        c1 = math.ceil((vx1 - g.origin_xy_m[0]) / g.cell_m)
        r0 = gh - math.ceil((vy1 - g.origin_xy_m[1]) / g.cell_m)
        r1 = gh - math.floor((vy0 - g.origin_xy_m[1]) / g.cell_m)
        crop = np.full((r1 - r0, c1 - c0), self._unknown, np.uint8)
        a0, a1, b0, b1 = max(r0, 0), min(r1, gh), max(c0, 0), min(c1, gw)
        if a0 < a1 and b0 < b1:
            crop[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0] = self._img[a0:a1, b0:b1]
        # area averaging keeps one-cell walls visible when the view shrinks the grid
        interp = cv2.INTER_AREA if tw < crop.shape[1] else cv2.INTER_NEAREST
        view = cv2.resize(crop, (tw, th), interpolation=interp)
        img[oy : oy + th, ox : ox + tw] = cv2.cvtColor(view, cv2.COLOR_GRAY2BGR)
        self._overlay(img, k, rec, px, (x, y))

    def _path(self, k: int) -> np.ndarray:
        """SLAM's trajectory as known at step ``k``: the last loop closure's corrected poses up
        to it, the online estimates after."""
        best = None
        for step, xy in self.closures:
            if step > k:
                break
            best = xy
        if best is None:
            return self.online[: k + 1]
        m = len(best) - 1
        return np.concatenate([best[:m], self.online[m : k + 1]])

    def _overlay(
        self,
        img: np.ndarray,
        k: int,
        rec: dict[str, Any],
        px: Any,
        o: tuple[int, int],
    ) -> None:
        for xy, color in (
            (self.truth[: k + 1], draw.GREEN),
            (self.dr[: k + 1], draw.ORANGE),
            (self._path(k), draw.RED),
        ):
            p = px(xy)
            draw.polyline(img, p[:, 0], p[:, 1], color, 2)
        pose = np.asarray(rec["best_pose"], dtype=np.float64)
        if "scan_ranges_m" in rec:
            ends, hit = scan_world(rec, pose)
            e = np.rint(px(ends[hit])).astype(np.int64)
            h, w = img.shape[:2]
            ok = (e[:, 0] >= 1) & (e[:, 0] < w - 1) & (e[:, 1] >= 1) & (e[:, 1] < h - 1)
            for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
                img[e[ok, 1] + dy, e[ok, 0] + dx] = draw.CYAN
        parts = np.asarray(rec["particles"], dtype=np.float64)
        lw = np.asarray(rec["log_w"], dtype=np.float64)
        pp = np.rint(px(parts[:, :2])).astype(np.int64)
        finite = np.isfinite(lw)
        wts = np.where(finite, np.exp(lw - (lw[finite].max() if finite.any() else 0.0)), 0.0)
        cols = np.rint(
            np.array([120, 40, 30]) + np.sqrt(wts)[:, None] * np.array([-120, 170, 225])
        ).astype(np.uint8)
        h, w = img.shape[:2]
        ok = (pp[:, 0] >= 1) & (pp[:, 0] < w - 1) & (pp[:, 1] >= 1) & (pp[:, 1] < h - 1)
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            img[pp[ok, 1] + dy, pp[ok, 0] + dx] = cols[ok]
        c = px(pose[:2])[0]
        yaw = float(pose[2])
        size = 18.0
        tri = np.array(
            [
                [c[0] + size * np.cos(yaw), c[1] - size * np.sin(yaw)],
                [c[0] + 0.6 * size * np.cos(yaw + 2.5), c[1] - 0.6 * size * np.sin(yaw + 2.5)],
                [c[0] + 0.6 * size * np.cos(yaw - 2.5), c[1] - 0.6 * size * np.sin(yaw - 2.5)],
            ]
        )
        cv2.fillPoly(img, [np.rint(tri).astype(np.int32)], draw.RED, cv2.LINE_AA)
        cv2.polylines(img, [np.rint(tri).astype(np.int32)], True, draw.INK, 1, cv2.LINE_AA)
        self._legend(img, o)

    def _legend(self, img: np.ndarray, o: tuple[int, int]) -> None:
        x, y = o[0] + 8, o[1] + 8
        img[y : y + 96, x : x + 190] = (img[y : y + 96, x : x + 190] * 0.3).astype(np.uint8)
        for i, (label, color) in enumerate(
            (
                ("SLAM estimate", draw.RED),
                ("dead reckoning", draw.ORANGE),
                ("truth", draw.GREEN),
                ("scan", draw.CYAN),
            )
        ):
            yy = y + 18 + i * 22
            cv2.line(img, (x + 8, yy - 5), (x + 34, yy - 5), color, 3, cv2.LINE_AA)
            draw.text(img, label, (x + 42, yy), 0.5, draw.INK)

    # -- numbers ---------------------------------------------------------------------------
    def _speed(self, k: int) -> float:
        if k == 0:
            return float("nan")
        dt = self.t_s[k] - self.t_s[k - 1]
        d = float(np.hypot(*(self.online[k] - self.online[k - 1])))
        return d / dt if dt > 0 else float("nan")

    def _closures_at(self, k: int) -> int:
        return sum(1 for step, _ in self.closures if step <= k)

    def paint(self, k: int) -> np.ndarray:
        rec = self.store.read(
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
        if self._bg is None:
            self._bg = self._background()
        img = self._bg.copy()
        box = self._box
        self._map(img, k, rec, box["map"])
        figs = self._figures(k)
        if self.layout == "present":
            draw.number_band(img, box["band"], figs, 1.15, "values")
            return img
        inner = box["table"]
        for i, f in enumerate(figs):
            draw.text(img, f.value, (inner[0] + 200, inner[1] + 26 + i * 40), 0.8, f.color)
        draw.cursor(img, box["error"], k)
        draw.cursor(img, box["ess"], k)
        return img

    def _figures(self, k: int) -> list[Figure]:
        return [
            Figure("step", f"{k} / {len(self.store) - 1}"),
            Figure("time", f"{draw.fmt(self.t_s[k], 1)} s"),
            Figure("error", f"{draw.fmt(float(self.error[k]), 2)} m"),
            Figure("ESS", f"{draw.fmt(self.ess[k], 1)} / {self.n_particles}"),
            Figure("speed", f"{draw.fmt(self._speed(k), 2)} m/s"),
            Figure("loop closures", str(self._closures_at(k))),
        ]

    def _background(self) -> np.ndarray:
        """The frame's static parts, drawn once: panels, titles, labels, the time series of
        the whole clip (a frame starts as a copy of it)."""
        bg = draw.canvas(*SIZE)
        lo, hi = self.steps
        title = "occupancy grid, north up"
        box: dict[str, Any] = {}
        if self.layout == "present":
            box["band"] = (10, 8, 1260, 92)
            draw.number_band(bg, box["band"], self._figures(lo), 1.15, "labels")
            box["map"] = draw.panel(bg, (10, 108, 1260, 604), title)
        else:
            box["map"] = draw.panel(bg, (10, 10, 760, 700), title)
            box["table"] = inner = draw.panel(bg, (780, 10, 490, 300), "step")
            for i, f in enumerate(self._figures(lo)):
                draw.text(bg, f.label, (inner[0] + 8, inner[1] + 26 + i * 40), 0.65, draw.DIM)
            err = [(self.error, draw.RED)]
            box["error"] = draw.series_chart(
                bg, (780, 318, 490, 190), "error to the truth (m)", err, (lo, hi)
            )
            ess = [(self.ess, draw.GREEN)]
            box["ess"] = draw.series_chart(bg, (780, 516, 490, 196), "ESS", ess, (lo, hi))
        self._box = box
        bg.flags.writeable = False
        return bg


# The run player's numbers of a step (static/run.html, slam_player.js), for the offline
# bundle's page: (label, column, format, digits); formats in vizloc.media.bundle.
STEP_NUMBERS = (
    ("step", "step", "int", 0),
    ("scan", "scan_index", "int", 0),
    ("t (s)", "t_s", "num", 2),
    ("SLAM x, y (m) · yaw (°)", "pose", "pose", 2),
    ("dead reckoning x, y (m)", "dead_reckoning", "xy", 2),
    ("truth x, y (m)", "truth_pose", "xy", 2),
    ("error (m)", "error_m", "num", 3),
    ("ESS", "ess", "of_particles", 1),
)


def step_numbers(store: RunStore) -> dict[str, Any]:
    """Every step's numbers as the run player shows them (see :func:`vizloc.route.run.step_numbers`)."""
    cols: dict[str, list[Any]] = {k: [] for _, k, _, _ in STEP_NUMBERS}
    fields = ("best_pose", "dead_reckoning")
    for k in range(len(store)):
        rec = store.read(k, fields=fields)
        pose = [float(v) for v in np.asarray(rec["best_pose"]).reshape(-1)[:3]]
        truth = rec.get("truth_map_pose")
        tp = None if truth is None else [float(v) for v in np.asarray(truth).reshape(-1)[:3]]
        cols["step"].append(k)
        cols["scan_index"].append(int(rec["index"]))
        cols["t_s"].append(float(rec["t_s"]))
        cols["pose"].append(pose)
        cols["dead_reckoning"].append(
            [float(v) for v in np.asarray(rec["dead_reckoning"]).reshape(-1)[:3]]
        )
        cols["truth_pose"].append(tp)
        err = None if tp is None else float(np.hypot(pose[0] - tp[0], pose[1] - tp[1]))
        cols["error_m"].append(err)
        cols["ess"].append(float(rec["ess"]))
    n = int(store.meta["config"]["n_particles"])
    return {"fields": STEP_NUMBERS, "columns": cols, "unit": "m", "n_particles": n}
