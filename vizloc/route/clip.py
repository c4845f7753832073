"""Video frames of a visual run's steps: the clip painter of the visual kind.

One frame per stored step, drawn from the step record, the key-frame map and the query video
(numpy and OpenCV, no matplotlib), in one of the layouts of :data:`vizloc.media.draw`'s
callers (:mod:`vizloc.media.clip`):

``present``
    for an audience: a band of big numbers (step, time, error, state, speed), the query frame
    beside its best-matching key frame, the route seen from above with the particles on it
    (coloured by weight, the estimate red, the truth green), K(t) over the route and the
    particle weight along it.
``panels``
    the run player's panels: query frame, best match, the step's numbers, K(t), particles
    along the route, error / spread and ESS over the clip with a cursor.

The best match is the map's reference frame when the map's source video can be read forward
from the last one shown (a converged filter moves forward), else the key frame's thumbnail.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vizloc.io.sources import FrameSource, open_source
from vizloc.media import draw
from vizloc.media.draw import Box, Figure
from vizloc.route.keyframes import KeyframeMap, load_map
from vizloc.run.metrics import read_series
from vizloc.run.store import RunStore

SIZE = (1280, 720)  # (width, height) of every layout
_THUMBS = 64  # thumbnails kept decoded
_READ_AHEAD = 48  # reference frames decoded forward instead of seeking (as FrameSource.read)


def _speed_mps(rec: dict[str, Any]) -> float:
    """The particles' weighted mean speed ``Σ w v`` (log weights normalised)."""
    lw = np.asarray(rec["log_weights"], dtype=np.float64)
    finite = np.isfinite(lw)
    if not finite.any():
        return float("nan")
    w = np.where(finite, np.exp(lw - lw[finite].max()), 0.0)
    return float(np.dot(w, rec["particles"][:, 1]) / w.sum())


class VisualPainter:
    """Paints step ``k`` of a visual run as a ``SIZE`` frame (see the module docstring).

    ``steps``: the clip's first and last step (the range of its time-series charts). Frames
    are painted fastest in increasing ``k`` (the query video is decoded forward).
    """

    size = SIZE

    def __init__(self, store: RunStore, layout: str, steps: tuple[int, int]) -> None:
        meta = store.meta
        self.store, self.layout, self.steps = store, layout, steps
        self.kmap: KeyframeMap = load_map(meta["inputs"]["map"])
        fps = (meta.get("config") or {}).get("fps")
        self.query: FrameSource = open_source(meta["inputs"]["query"], fps=fps)
        self.ref: FrameSource | None = None
        ref_path = Path(str(self.kmap.meta.get("source", "")))
        if ref_path.exists():
            try:
                self.ref = open_source(
                    ref_path, fps=self.kmap.meta.get("source_meta", {}).get("fps")
                )
            except Exception:  # a moved or unreadable reference drive: thumbnails only
                self.ref = None
        self._ref_last: int | None = None  # the reference frame read last
        self._ref_wanted: int | None = None  # where the previous step wanted to seek
        self._thumbs: OrderedDict[int, np.ndarray | None] = OrderedDict()
        c = read_series(store).scalars
        self.error, self.spread, self.ess = c["error"], c["spread_m"], c["ess"]
        self.unit = meta.get("error_unit") or ""
        self.tolerance = meta.get("tolerance")
        self.n_particles = int(meta.get("particles") or 1)
        s0, s1 = float(self.kmap.s_m[0]), float(self.kmap.s_m[-1])
        self.s_range = (s0, max(s1, s0 + 1.0))
        self._bg: np.ndarray | None = None  # the static parts (_background)
        self._box: dict[str, Any] = {}

    def close(self) -> None:
        self.query.close()
        if self.ref is not None:
            self.ref.close()

    # -- images ----------------------------------------------------------------------------
    def _thumbnail(self, kf: int) -> np.ndarray | None:
        if kf in self._thumbs:
            self._thumbs.move_to_end(kf)
            return self._thumbs[kf]
        img = cv2.imread(str(self.kmap.thumbnail_path(kf)), cv2.IMREAD_COLOR)
        self._thumbs[kf] = img
        if len(self._thumbs) > _THUMBS:
            self._thumbs.popitem(last=False)
        return img

    def _match_image(self, kf: int) -> np.ndarray | None:
        """The reference frame of key frame ``kf`` when the reference drive reads forward to
        it (or two steps in a row agree on where to seek), else its thumbnail."""
        fi = int(self.kmap.frame_index[kf])
        if self.ref is not None:
            near = [a for a in (self._ref_last, self._ref_wanted) if a is not None]
            if any(a <= fi <= a + _READ_AHEAD for a in near):
                try:
                    image = self.ref.read(fi).image
                except Exception:  # a broken reference video: thumbnails from here on
                    self.ref = None
                else:
                    self._ref_last, self._ref_wanted = fi, None
                    return image
            self._ref_wanted = fi
        return self._thumbnail(kf)

    # -- pieces ----------------------------------------------------------------------------
    def _figures(self, k: int, rec: dict[str, Any], big: bool) -> list[Figure]:
        err = rec.get("error")
        tol = self.tolerance
        err_color = draw.INK
        if err is not None and tol is not None:
            err_color = draw.GREEN if err <= tol else draw.RED
        state = str(rec.get("localization") or "searching")
        figs = [
            Figure("step", f"{k} / {len(self.store) - 1}"),
            Figure("time", f"{draw.fmt(float(rec['t_s']), 1)} s"),
            Figure("error", f"{draw.fmt(err, 2)} {self.unit}".strip(), err_color),
            Figure("state", state, draw.STATE_COLORS.get(state, draw.INK)),
            Figure("speed", f"{draw.fmt(_speed_mps(rec), 1)} m/s"),
        ]
        if not big:
            figs.insert(3, Figure("ESS", draw.fmt(float(rec["ess"]), 1)))
        return figs

    def _images(self, img: np.ndarray, rec: dict[str, Any], q: Box, m: Box) -> None:
        frame = self.query.read(int(rec["frame_index"])).image
        shown = draw.fit_image(img, q, frame)
        draw.caption(img, shown, f"query frame {int(rec['frame_index'])}")
        top = rec["top_idx"]
        if len(top):
            kf = int(top[0])
            shown = draw.fit_image(img, m, self._match_image(kf))
            draw.outline(img, shown, draw.BLUE, 3)
            score = float(rec["top_scores"][0])
            draw.caption(img, shown, f"best match: key frame {kf} (K = {score:.3f})", draw.INK)
        else:
            draw.fit_image(img, m, None)

    def _s_axis(self, box: Box) -> draw.Axis:
        x, _, w, _ = box
        return draw.Axis(self.s_range[0], self.s_range[1], x + 4, x + w - 4)

    def _markers(self, img: np.ndarray, rec: dict[str, Any], box: Box) -> None:
        ax = self._s_axis(box)
        truth = rec.get("truth_s_m")
        if truth is not None:
            draw.vline(img, float(ax(truth)), box, draw.GREEN, 2)
        draw.vline(img, float(ax(rec["estimate_s_m"])), box, draw.RED, 2)

    def _scores(self, img: np.ndarray, rec: dict[str, Any], inner: Box) -> None:
        _, y, _, h = inner
        idx = np.asarray(rec["scored_idx"], dtype=np.int64)
        sc = np.asarray(rec["scores"], dtype=np.float64)
        good = np.isfinite(sc)
        idx, sc = idx[good], sc[good]
        lo = min(0.0, float(sc.min())) if sc.size else 0.0
        hi = max(float(sc.max()) * 1.05, 1e-6) if sc.size else 1.0
        ay = draw.Axis(lo, hi, y + h - 2, y + 14)
        draw.text(img, f"{hi:.3g}", (inner[0] + inner[2] - 60, y + 12), 0.42, draw.DIM)
        # one stem per scored key frame, as the run player draws K (one polylines call)
        xs = np.rint(self._s_axis(inner)(self.kmap.s_m[idx])).astype(np.int32)
        y0 = np.full_like(xs, round(float(ay(max(lo, 0.0)))))
        y1 = np.rint(ay(sc)).astype(np.int32)
        stems = np.stack([np.stack([xs, y0], 1), np.stack([xs, y1], 1)], 1)
        cv2.polylines(img, list(stems.reshape(-1, 2, 1, 2)), False, draw.BLUE, 2)
        self._markers(img, rec, inner)

    def _particles(self, img: np.ndarray, rec: dict[str, Any], inner: Box) -> None:
        x, y, w, h = inner
        bins = max(8, w // 3)
        s = np.asarray(rec["particles"][:, 0], dtype=np.float64)
        lw = np.asarray(rec["log_weights"], dtype=np.float64)
        finite = np.isfinite(lw)
        wts = np.where(finite, np.exp(lw - (lw[finite].max() if finite.any() else 0.0)), 0.0)
        t = (s - self.s_range[0]) / (self.s_range[1] - self.s_range[0])
        cell = np.clip((t * bins).astype(np.int64), 0, bins - 1)
        hist = np.bincount(cell, weights=wts, minlength=bins)[:bins]
        peak = float(hist.max()) if hist.size else 0.0
        heights = np.sqrt(hist / peak) * (h - 4) if peak > 0 else np.zeros(bins)
        rows = np.arange(h)[:, None]
        mask = rows >= (h - heights)[None, :]  # (h, bins): the bars, bottom-up
        wide = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        img[y : y + h, x : x + w][wide.astype(bool)] = draw.YELLOW
        self._markers(img, rec, inner)

    def _route_static(self, img: np.ndarray, inner: Box) -> None:
        """The route from above (north up), drawn into the background once."""
        xy = np.asarray(self.kmap.frames_xy_m, dtype=np.float64)
        xy = xy[np.unique(np.linspace(0, len(xy) - 1, min(len(xy), 2000)).astype(int))]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        x, y, w, h = inner
        scale = min((w - 16) / max(hi[0] - lo[0], 1e-6), (h - 16) / max(hi[1] - lo[1], 1e-6))
        centre, mid = (lo + hi) / 2, np.array([x + w / 2, y + h / 2])
        self._to_px = lambda p: np.stack(
            [mid[0] + (p[:, 0] - centre[0]) * scale, mid[1] - (p[:, 1] - centre[1]) * scale],
            axis=1,
        )
        route = self._to_px(xy)
        draw.polyline(img, route[:, 0], route[:, 1], (110, 110, 110), 3)

    def _route_map(self, img: np.ndarray, rec: dict[str, Any], inner: Box) -> None:
        """The particles on the route (coloured by weight), the estimate and the truth."""
        p = self._to_px(self.kmap.point_at(np.asarray(rec["particles"][:, 0])))
        lw = np.asarray(rec["log_weights"], dtype=np.float64)
        order = np.argsort(lw)  # the heaviest drawn last, on top
        cols = _weight_colors(lw[order])
        px = np.rint(p[order]).astype(np.int64)
        x, y, w, h = inner
        ok = (
            (px[:, 0] >= x + 1)
            & (px[:, 0] < x + w - 1)
            & (px[:, 1] >= y + 1)
            & (px[:, 1] < y + h - 1)
        )
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1), (-1, 0), (0, -1)):
            img[px[ok, 1] + dy, px[ok, 0] + dx] = cols[ok]
        truth = rec.get("truth_s_m")
        if truth is not None:
            t = self._to_px(self.kmap.point_at(np.array([truth])))[0]
            cv2.circle(img, (round(t[0]), round(t[1])), 8, draw.GREEN, 2, cv2.LINE_AA)
        e = self._to_px(np.asarray(rec["estimate_xy_m"], dtype=np.float64)[None])[0]
        cv2.circle(img, (round(e[0]), round(e[1])), 6, draw.RED, -1, cv2.LINE_AA)

    _TABLE = (
        "step",
        "frame",
        "t (s)",
        "estimate s (m)",
        "truth s (m)",
        "error",
        "spread (m)",
        "ESS",
        "state",
        "speed (m/s)",
    )

    def _table(self, img: np.ndarray, k: int, rec: dict[str, Any], inner: Box) -> None:
        x, y, _, _ = inner
        values = [
            str(k),
            str(int(rec["frame_index"])),
            draw.fmt(float(rec["t_s"]), 2),
            draw.fmt(float(rec["estimate_s_m"]), 2),
            draw.fmt(rec.get("truth_s_m"), 2),
            f"{draw.fmt(rec.get('error'), 2)} {self.unit}".strip(),
            draw.fmt(float(rec["spread_m"]), 2),
            draw.fmt(float(rec["ess"]), 1),
            str(rec.get("localization") or "searching"),
            draw.fmt(_speed_mps(rec), 2),
        ]
        for i, value in enumerate(values):
            color = draw.STATE_COLORS.get(value, draw.INK)
            draw.text(img, value, (x + 190, y + 22 + i * 27), 0.65, color)

    # -- layouts ---------------------------------------------------------------------------
    def _background(self) -> np.ndarray:
        """The frame's static parts, drawn once: panels, titles, labels, the route, the
        time series of the whole clip (a frame starts as a copy of it)."""
        bg = draw.canvas(*SIZE)
        lo, hi = self.steps
        box: dict[str, Any] = {}
        if self.layout == "present":
            box["band"] = (10, 8, 1260, 92)
            draw.number_band(
                bg, box["band"], self._figures(lo, self.store.read(lo), True), 1.25, "labels"
            )
            box["query"], box["match"] = (10, 108, 625, 352), (645, 108, 625, 352)
            box["route"] = draw.panel(bg, (10, 468, 400, 244), "route from above")
            self._route_static(bg, box["route"])
            box["scores"] = draw.panel(
                bg, (420, 468, 850, 120), "K(t) over the route (arc length, m)"
            )
            box["particles"] = draw.panel(
                bg, (420, 592, 850, 120), "particle weight along the route"
            )
        else:
            box["query"], box["match"] = (10, 10, 420, 315), (440, 10, 420, 315)
            box["table"] = draw.panel(bg, (870, 10, 400, 315), "step")
            for i, label in enumerate(self._TABLE):
                yy = box["table"][1] + 22 + i * 27
                draw.text(bg, label, (box["table"][0] + 6, yy), 0.6, draw.DIM)
            box["scores"] = draw.panel(
                bg, (10, 333, 625, 185), "K(t) over the route (arc length, m)"
            )
            box["particles"] = draw.panel(
                bg, (645, 333, 625, 185), "particle weight along the route"
            )
            tol = None if self.tolerance is None else float(self.tolerance)
            lines = [(self.error, draw.RED), (self.spread, draw.BLUE)]
            title = f"error ({self.unit or '–'}, red) and spread (m, blue)"
            box["error"] = draw.series_chart(bg, (10, 526, 625, 186), title, lines, (lo, hi), tol)
            box["ess"] = draw.series_chart(
                bg, (645, 526, 625, 186), "ESS", [(self.ess, draw.GREEN)], (lo, hi)
            )
        self._box = box
        bg.flags.writeable = False
        return bg

    def paint(self, k: int) -> np.ndarray:
        rec = self.store.read(k)
        if self._bg is None:
            self._bg = self._background()
        img = self._bg.copy()
        box = self._box
        self._images(img, rec, box["query"], box["match"])
        self._scores(img, rec, box["scores"])
        self._particles(img, rec, box["particles"])
        if self.layout == "present":
            draw.number_band(img, box["band"], self._figures(k, rec, big=True), 1.25, "values")
            self._route_map(img, rec, box["route"])
        else:
            self._table(img, k, rec, box["table"])
            draw.cursor(img, box["error"], k)
            draw.cursor(img, box["ess"], k)
        return img


_LOW = np.array([120, 40, 30], dtype=np.float64)  # BGR of weight 0 (dark blue)
_HIGH = np.array([0, 210, 255], dtype=np.float64)  # the heaviest particle (yellow)


def _weight_colors(log_w: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 BGR colours of particles from their log weights (sqrt ramp)."""
    lw = np.asarray(log_w, dtype=np.float64)
    finite = np.isfinite(lw)
    if not finite.any():
        return np.tile(_LOW.astype(np.uint8), (lw.size, 1))
    w = np.where(finite, np.exp(lw - lw[finite].max()), 0.0)
    t = np.sqrt(np.clip(w, 0.0, 1.0))[:, None]
    return np.rint(_LOW + t * (_HIGH - _LOW)).astype(np.uint8)


# The run player's numbers of a step (static/run.html, visual_player.js), for the offline
# bundle's page: (label, column, format, digits); formats in vizloc.media.bundle.
STEP_NUMBERS = (
    ("step", "step", "int", 0),
    ("frame", "frame_index", "int", 0),
    ("t (s)", "t_s", "num", 2),
    ("estimate s (m)", "estimate_s_m", "num", 2),
    ("truth s (m)", "truth_s_m", "num", 2),
    ("error", "error", "num_unit", 2),
    ("spread (m)", "spread_m", "num", 2),
    ("ESS", "ess", "num", 1),
    ("state", "localization", "text", 0),
)


def step_numbers(store: RunStore) -> dict[str, Any]:
    """Every step's numbers as the run player shows them: ``fields`` (:data:`STEP_NUMBERS`)
    and ``columns`` (one list per column, None where unknown), ``unit`` for ``num_unit``."""
    c = read_series(store).scalars
    cols: dict[str, list[Any]] = {}
    for _, key, form, _ in STEP_NUMBERS:
        if form == "text":
            cols[key] = [str(v or "searching") for v in c[key].tolist()]
        elif form == "int":
            cols[key] = [int(v) for v in c[key].tolist()]
        else:
            cols[key] = [float(v) if np.isfinite(v) else None for v in c[key].tolist()]
    return {"fields": STEP_NUMBERS, "columns": cols, "unit": store.meta.get("error_unit") or ""}
