"""Drawing on video frames with numpy and OpenCV: panels, text, number bands, charts.

The clip painters of each run kind (:mod:`vizloc.route.clip`, :mod:`vizloc.slam.clip`) build
their frames from these pieces. Frames are ``(H, W, 3)`` uint8 BGR; a *box* is
``(x, y, w, h)`` in pixels with the origin at the top left. Nothing here allocates per pixel in
Python: every chart is one ``cv2.polylines`` / ``cv2.fillPoly`` / slice assignment, so a frame
costs a few milliseconds whatever the run's length.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

Box = tuple[int, int, int, int]
Color = tuple[int, int, int]

BG: Color = (28, 24, 22)  # the frame's background (BGR)
PANEL: Color = (44, 38, 35)
INK: Color = (240, 240, 240)
DIM: Color = (160, 160, 160)
RED: Color = (60, 60, 230)  # the estimate
GREEN: Color = (110, 200, 60)  # the truth
BLUE: Color = (235, 120, 40)  # K(t), best match
YELLOW: Color = (40, 200, 250)
ORANGE: Color = (30, 140, 250)  # dead reckoning
CYAN: Color = (230, 210, 60)  # scan
STATE_COLORS: dict[str, Color] = {
    "localized": (90, 190, 40),
    "lost": (50, 50, 220),
    "searching": (40, 170, 240),
}
FONT = cv2.FONT_HERSHEY_DUPLEX
_PANEL_PX = np.array(PANEL, np.uint8)  # an array fills a slice faster than a tuple


@lru_cache(maxsize=4)
def _blank(width: int, height: int) -> np.ndarray:
    out = np.empty((height, width, 3), np.uint8)
    out[:] = BG
    out.flags.writeable = False
    return out


def canvas(width: int, height: int) -> np.ndarray:
    """A new ``(height, width, 3)`` frame filled with the background colour (a copy of a
    kept blank frame: one memcpy)."""
    return _blank(width, height).copy()


def panel(img: np.ndarray, box: Box, title: str | None = None) -> Box:
    """Fill ``box`` with the panel colour, write ``title`` in its top left; the inner box below
    the title."""
    x, y, w, h = box
    img[y : y + h, x : x + w] = _PANEL_PX
    if not title:
        return (x + 6, y + 6, w - 12, h - 12)
    text(img, title, (x + 8, y + 20), 0.55, DIM)
    return (x + 6, y + 28, w - 12, h - 34)


def text(
    img: np.ndarray,
    s: str,
    org: tuple[int, int],
    scale: float = 0.6,
    color: Color = INK,
    thickness: int = 1,
) -> int:
    """Write ``s`` with its baseline at ``org``; returns the x just after it."""
    cv2.putText(img, s, org, FONT, scale, color, thickness, cv2.LINE_AA)
    (w, _), _ = cv2.getTextSize(s, FONT, scale, thickness)
    return org[0] + w


def text_width(s: str, scale: float, thickness: int = 1) -> int:
    return int(cv2.getTextSize(s, FONT, scale, thickness)[0][0])


@dataclass(frozen=True)
class Figure:
    """One big number of a band: its label, its value as text, the value's colour."""

    label: str
    value: str
    color: Color = INK


def number_band(
    img: np.ndarray, box: Box, figures: Sequence[Figure], scale: float = 1.1, part: str = "both"
) -> None:
    """The figures side by side in ``box``, each a small label over a big value. ``part``:
    ``"labels"`` fills the band and writes the labels (a painter's background, once),
    ``"values"`` writes only the values (each frame), ``"both"`` all of it."""
    x, y, w, h = box
    if part != "values":
        img[y : y + h, x : x + w] = _PANEL_PX
    if not figures:
        return
    cell = w // len(figures)
    small = max(0.4, scale * 0.45)
    for i, f in enumerate(figures):
        cx = x + i * cell + 12
        if part != "values":
            text(img, f.label, (cx, y + int(h * 0.36)), small, DIM)
        if part != "labels":
            text(img, f.value, (cx, y + int(h * 0.86)), scale, f.color, 2)


def fit_image(img: np.ndarray, box: Box, image: np.ndarray | None) -> Box:
    """Paste ``image`` (BGR or grey) into ``box`` scaled to fit, keeping its aspect, centred;
    the box it covers (``box`` itself, greyed out, when there is no image)."""
    x, y, w, h = box
    if image is None or image.size == 0:
        img[y : y + h, x : x + w] = (70, 70, 70)
        return box
    ih, iw = image.shape[:2]
    s = min(w / iw, h / ih)
    nw, nh = max(1, int(iw * s)), max(1, int(ih * s))
    # bilinear both ways: the frames shrink by less than 2× here, where it is as sharp as
    # INTER_AREA at a fraction of its cost
    small = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    if small.ndim == 2:
        small = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    ox, oy = x + (w - nw) // 2, y + (h - nh) // 2
    img[oy : oy + nh, ox : ox + nw] = small
    return (ox, oy, nw, nh)


def caption(img: np.ndarray, box: Box, s: str, color: Color = INK, scale: float = 0.6) -> None:
    """``s`` on a dark strip along the bottom of ``box`` (over an image)."""
    x, y, w, h = box
    strip = int(28 * scale / 0.6)
    y0 = y + h - strip
    img[y0 : y + h, x : x + w] = (img[y0 : y + h, x : x + w] * 0.35).astype(np.uint8)
    text(img, s, (x + 8, y + h - int(8 * scale / 0.6)), scale, color)


def outline(img: np.ndarray, box: Box, color: Color, thickness: int = 3) -> None:
    x, y, w, h = box
    cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), color, thickness)


class Axis:
    """A linear map of data values ``[lo, hi]`` onto pixels ``[p0, p1]`` (``p1 < p0`` flips)."""

    def __init__(self, lo: float, hi: float, p0: int, p1: int) -> None:
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
            lo, hi = (0.0, 1.0) if not np.isfinite(lo) else (lo, lo + 1.0)
        self.lo, self.hi, self.p0, self.p1 = float(lo), float(hi), p0, p1

    def __call__(self, v: np.ndarray | float) -> np.ndarray:
        t = (np.asarray(v, dtype=np.float64) - self.lo) / (self.hi - self.lo)
        return self.p0 + t * (self.p1 - self.p0)


def polyline(
    img: np.ndarray, xs: np.ndarray, ys: np.ndarray, color: Color, thickness: int = 2
) -> None:
    """Draw the points ``(xs, ys)`` (pixels, float) as lines, broken where either is NaN."""
    pts = np.stack([xs, ys], axis=1)
    good = np.isfinite(pts).all(axis=1)
    if good.sum() < 1:
        return
    # runs of consecutive finite points
    edges = np.flatnonzero(np.diff(np.concatenate([[0], good.astype(np.int8), [0]])))
    runs = [
        np.rint(pts[a:b]).astype(np.int32).reshape(-1, 1, 2)
        for a, b in zip(edges[::2], edges[1::2], strict=True)
    ]
    single = [r for r in runs if len(r) == 1]
    cv2.polylines(img, [r for r in runs if len(r) > 1], False, color, thickness, cv2.LINE_AA)
    for r in single:
        cv2.circle(img, (int(r[0, 0, 0]), int(r[0, 0, 1])), thickness, color, -1, cv2.LINE_AA)


def vline(img: np.ndarray, x: float, box: Box, color: Color, thickness: int = 2) -> None:
    """A vertical line at pixel ``x`` across ``box`` (nothing when ``x`` is NaN or outside)."""
    bx, by, bw, bh = box
    if not np.isfinite(x) or not bx <= x <= bx + bw:
        return
    xi = round(float(x))
    cv2.line(img, (xi, by), (xi, by + bh), color, thickness, cv2.LINE_AA)


def fmt(value: float | None, digits: int = 2) -> str:
    """A number for a frame: ``–`` for None/NaN, fixed decimals otherwise (as the player)."""
    if value is None or not np.isfinite(value):
        return "–"
    return f"{value:.{digits}f}"


def _nice_max(v: float) -> float:
    """The smallest 1 / 2 / 5 × 10^k at or above ``v`` (chart tops)."""
    if not np.isfinite(v) or v <= 0:
        return 1.0
    e = 10.0 ** np.floor(np.log10(v))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * e >= v * 0.999:
            return float(m * e)
    return float(10 * e)


def series_chart(
    img: np.ndarray,
    box: Box,
    title: str,
    lines: Sequence[tuple[np.ndarray, Color]],
    x_range: tuple[int, int],
    band: float | None = None,
) -> tuple[Axis, Box]:
    """A time-series panel: ``lines`` (per-step values, NaN gaps) over steps ``x_range``, the
    y top as a round number, ``band`` a dashed level (the tolerance). A clip's series are
    known for its whole range, so a painter draws this once into its background; returns the
    step axis and the plot box, for the cursor of each frame (:func:`cursor`)."""
    inner = panel(img, box, title)
    x, y, w, h = inner
    lo, hi = x_range
    finite = [v[lo : hi + 1][np.isfinite(v[lo : hi + 1])] for v, _ in lines]
    top = _nice_max(max((float(f.max()) for f in finite if f.size), default=1.0))
    if band is not None and np.isfinite(band):
        top = max(top, _nice_max(band * 1.2))
    ax_x, ax_y = Axis(lo, max(hi, lo + 1), x + 36, x + w - 4), Axis(0.0, top, y + h - 4, y + 4)
    text(img, f"{top:g}", (x, y + 14), 0.42, DIM)
    text(img, "0", (x, y + h - 4), 0.42, DIM)
    text(img, f"steps {lo}–{hi}", (x + w - 130, y + h - 6), 0.42, DIM)
    if band is not None and np.isfinite(band):
        yb = int(ax_y(band))
        for xs in range(x + 36, x + w - 4, 12):
            cv2.line(img, (xs, yb), (min(xs + 6, x + w - 4), yb), DIM, 1)
    steps = np.arange(lo, hi + 1)
    for values, color in lines:
        v = np.minimum(values[lo : hi + 1], top * 1.05)
        polyline(img, ax_x(steps), ax_y(v), color, 2)
    return ax_x, inner


def cursor(img: np.ndarray, chart: tuple[Axis, Box], step: int) -> None:
    """The cursor of a :func:`series_chart` at ``step``."""
    ax, box = chart
    vline(img, float(ax(step)), box, INK, 1)
