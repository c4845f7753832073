"""Procedural textures of the generated street: façades, road orthophoto, sky.

All drawn once per street (not per frame), with vectorised numpy masks and OpenCV drawing:

* **façade strips** — one per side of the road, ``MAX_BUILDING_M`` tall at ``FACADE_PX_PER_M``:
  buildings of random width and height, each with its own wall colour, optional brick courses,
  a window grid (floor height, window size and pitch drawn per building, per-window
  brightness), a shop front with awning and sign or a door, a cornice and a plinth, plus
  low-frequency grime and grain. Places differ; the window structure repeats.
* **ground orthophoto** — top-down at ``GROUND_PX_PER_M``: pavement, kerb, asphalt, lane
  dashes (3 m on, 6 m off), a yellow double centre line, zebra crossings every ~120 m and
  random patches / manholes, then grain.
* **sky panorama** — a vertical gradient with value-noise clouds, periodic in azimuth.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

FACADE_PX_PER_M = 16.0
GROUND_PX_PER_M = 8.0
MAX_BUILDING_M = 24.0
SKY_W, SKY_H, SKY_ELEV_RAD = 2048, 256, math.radians(50.0)

__all__ = ["facade_strip", "ground_image", "hsv_to_bgr", "noise", "sky"]


def noise(rng: np.random.Generator, h: int, w: int, cell_px: int) -> np.ndarray:
    """Smooth value noise in [-1, 1], ``(h, w)`` float32 (random grid, bicubic upscale)."""
    small = rng.uniform(-1, 1, (h // cell_px + 2, w // cell_px + 2)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w]


def hsv_to_bgr(h: float, s: float, v: float) -> np.ndarray:
    px = np.array([[[int(h * 179) % 180, int(s * 255), int(v * 255)]]], np.uint8)
    return cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


def paint_building(
    img: np.ndarray, rng: np.random.Generator, u0: float, u1: float, h_m: float
) -> None:
    """Draw one building into a façade strip ``img (Hs, Ws, 3)`` float32 (vectorised masks)."""
    ppm = FACADE_PX_PER_M
    c0, c1 = round(u0 * ppm), round(u1 * ppm)
    rows = round(MAX_BUILDING_M * ppm)
    uu = (np.arange(c0, c1) / ppm - u0)[None, :]  # metres from the building's left edge
    yy = (MAX_BUILDING_M - (np.arange(rows) + 0.5) / ppm)[:, None]  # height above ground
    wall = hsv_to_bgr(rng.uniform(0, 1), rng.uniform(0.1, 0.6), rng.uniform(0.45, 0.92))
    block = np.broadcast_to(wall, (rows, c1 - c0, 3)).copy()
    if rng.random() < 0.4:  # brick / panel courses
        course = rng.uniform(0.25, 1.2)
        block *= (1.0 - 0.08 * ((yy % course) < 0.05))[..., None]
    floor_m, win_w, win_h = rng.uniform(3.0, 3.8), rng.uniform(0.8, 1.7), rng.uniform(1.1, 1.9)
    pitch = rng.uniform(max(win_w + 0.5, 1.8), 3.8)
    margin = ((u1 - u0) % pitch) / 2 + (pitch - win_w) / 2
    shop = rng.random() < 0.5
    base_m = 4.2 if shop else floor_m
    col_id = np.floor((uu - margin + (pitch - win_w) / 2) / pitch)
    in_col = (
        ((uu - margin) % pitch < win_w) & (uu > margin - 0.01) & (uu < (u1 - u0) - margin + 0.01)
    )
    in_row = ((yy - base_m - 0.9) % floor_m < win_h) & (yy > base_m) & (yy < h_m - 1.0)
    win = in_col & in_row
    lit = rng.uniform(0.3, 1.0, size=64).astype(np.float32)
    wid = (col_id.astype(np.int64) * 7 + np.floor(yy / floor_m).astype(np.int64) * 13) % 64
    glass = hsv_to_bgr(rng.uniform(0.5, 0.7), rng.uniform(0.2, 0.5), 0.35)
    frame = win & ~(((uu - margin) % pitch > 0.08) & ((uu - margin) % pitch < win_w - 0.08))
    block[win] = glass[None, :] * (0.5 + lit[np.broadcast_to(wid, win.shape)[win]])[:, None]
    block[frame] = 235.0
    if shop:
        awning = hsv_to_bgr(rng.uniform(0, 1), rng.uniform(0.6, 1.0), rng.uniform(0.5, 0.95))
        band = np.broadcast_to((yy > 3.2) & (yy < 4.0), win.shape)
        block[band] = awning
        block[band & ((uu // rng.uniform(0.3, 0.8)) % 2 == 0)] = awning * 0.6
        block[(yy < 3.0) & (yy > 0.4) & ((uu % 4.0) > 0.5)] = glass * 0.8
        sign = (yy > 4.2) & (yy < 4.9) & (uu > 1.0) & (uu < min(u1 - u0 - 1.0, rng.uniform(4, 9)))
        letters = ((uu * rng.uniform(3, 6)) % 1.0 < 0.6) & (np.abs(yy - 4.55) < 0.22)
        block[sign] = 30.0
        block[sign & letters] = hsv_to_bgr(rng.uniform(0, 1), 0.8, 1.0)
    else:
        door_u = rng.uniform(1.0, max(1.1, u1 - u0 - 2.5))
        block[(uu > door_u) & (uu < door_u + 1.4) & (yy < 2.4)] = hsv_to_bgr(
            rng.uniform(0, 0.15), 0.6, 0.3
        )
    block[np.broadcast_to((yy > h_m - 0.6) & (yy <= h_m), win.shape)] = wall * 0.55  # cornice
    block[np.broadcast_to(yy < 0.35, win.shape)] = wall * 0.5  # plinth
    block[np.broadcast_to((uu < 0.12) | (uu > (u1 - u0) - 0.12), win.shape)] = wall * 0.7
    img[:, c0:c1] = block


def add_grain(
    img: np.ndarray, rng: np.random.Generator, low: np.ndarray, sigma: float, rows: int = 256
) -> np.ndarray:
    """``clip(img + low + N(0, sigma²))`` as uint8, ``(H, W, 3)``; in row blocks to bound memory."""
    out = np.empty(img.shape, np.uint8)
    for r in range(0, img.shape[0], rows):
        block = img[r : r + rows].astype(np.float32)
        fine = rng.standard_normal(block.shape[:2], dtype=np.float32) * np.float32(sigma)
        block += (low[r : r + rows] + fine)[..., None]
        out[r : r + rows] = np.clip(block, 0, 255)
    return out


def facade_strip(
    rng: np.random.Generator, length_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One side's buildings: strip ``(Hs, Ws, 3)`` uint8, edges ``(B + 1,)``, heights ``(B,)``."""
    widths: list[float] = []
    while sum(widths) < length_m:
        widths.append(float(rng.uniform(8.0, 22.0)))
    edges = np.concatenate([[0.0], np.cumsum(widths)])
    edges = np.round(edges * FACADE_PX_PER_M) / FACADE_PX_PER_M
    heights = rng.uniform(7.0, MAX_BUILDING_M - 3.0, size=len(widths))
    rows = round(MAX_BUILDING_M * FACADE_PX_PER_M)
    img = np.zeros((rows, round(edges[-1] * FACADE_PX_PER_M), 3), np.float32)
    for k in range(len(widths)):
        paint_building(img, rng, edges[k], edges[k + 1], float(heights[k]))
    return add_grain(img, rng, noise(rng, img.shape[0], img.shape[1], 24) * 14, 4.0), edges, heights


def ground_image(
    rng: np.random.Generator,
    road_half_width_m: float,
    facade_offset_m: float,
    xy: np.ndarray,
    heading: np.ndarray,
    s: np.ndarray,
) -> tuple[np.ndarray, tuple[float, float], np.ndarray]:
    """Orthophoto ``(Hg, Wg, 3)`` uint8, its ``(x_min, y_max)`` and the px/m-scaled polyline."""
    ppm = GROUND_PX_PER_M
    margin = facade_offset_m + 4.0
    x_min, y_max = float(xy[:, 0].min() - margin), float(xy[:, 1].max() + margin)
    w = int((xy[:, 0].max() + margin - x_min) * ppm) + 1
    h = int((y_max - xy[:, 1].min() + margin) * ppm) + 1
    to_px = np.stack([(xy[:, 0] - x_min) * ppm, (y_max - xy[:, 1]) * ppm], 1)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (150, 160, 165)
    pts = [np.round(to_px * 16).astype(np.int32)]  # 4 fractional bits
    normal_px = np.stack([-np.sin(heading), -np.cos(heading)], 1) * ppm  # left normal, image y down

    def line(
        d_m: float, width_m: float, bgr: tuple[int, int, int], mask: np.ndarray | None = None
    ) -> None:
        p = np.round((to_px + d_m * normal_px) * 16).astype(np.int32)
        thick = max(1, round(width_m * ppm))
        if mask is None:
            cv2.polylines(img, [p], False, bgr, thick, cv2.LINE_AA, shift=4)
            return
        runs = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
        for a, b in zip(runs[::2], runs[1::2], strict=True):
            if b - a >= 2:
                cv2.polylines(img, [p[a:b]], False, bgr, thick, cv2.LINE_AA, shift=4)

    cv2.polylines(
        img,
        pts,
        False,
        (175, 182, 186),
        round(2 * facade_offset_m * ppm),
        cv2.LINE_8,
        shift=4,
    )
    cv2.polylines(
        img,
        pts,
        False,
        (205, 205, 200),
        round(2 * (road_half_width_m + 0.3) * ppm),
        cv2.LINE_8,
        shift=4,
    )
    cv2.polylines(
        img, pts, False, (72, 74, 76), round(2 * road_half_width_m * ppm), cv2.LINE_8, shift=4
    )
    hw = road_half_width_m
    for side in (1.0, -1.0):
        line(side * (hw - 0.35), 0.15, (225, 228, 230))
        line(side * hw / 2, 0.15, (225, 228, 230), mask=(s % 9.0) < 3.0)
    line(0.12, 0.12, (40, 190, 220))
    line(-0.12, 0.12, (40, 190, 220))
    for _ in range(max(1, int((s[-1] - s[0]) / 120))):  # zebra crossings
        k = int(rng.integers(10, len(s) - 10))
        for d in np.arange(-hw + 0.8, hw - 0.6, 1.0):
            c = to_px[k] + d * normal_px[k]
            along = np.array([math.cos(heading[k]), -math.sin(heading[k])]) * ppm
            quad = np.array(
                [
                    c - 1.5 * along - 0.25 * normal_px[k],
                    c + 1.5 * along - 0.25 * normal_px[k],
                    c + 1.5 * along + 0.25 * normal_px[k],
                    c - 1.5 * along + 0.25 * normal_px[k],
                ]
            )
            cv2.fillConvexPoly(
                img, np.round(quad * 16).astype(np.int32), (230, 232, 232), cv2.LINE_AA, shift=4
            )
    for _ in range(int((s[-1] - s[0]) / 6)):  # patches, manholes
        k = int(rng.integers(0, len(s)))
        c = to_px[k] + rng.uniform(-hw + 1, hw - 1) * normal_px[k]
        r = rng.uniform(0.4, 1.8) * ppm
        tone = int(rng.integers(45, 110))
        cv2.ellipse(
            img,
            (int(c[0]), int(c[1])),
            (int(r), int(r * rng.uniform(0.4, 1))),
            float(rng.uniform(0, 180)),
            0,
            360,
            (tone, tone, tone + 3),
            -1,
            cv2.LINE_AA,
        )
    return add_grain(img, rng, noise(rng, h, w, 6) * 10, 5.0), (x_min, y_max), to_px


def wrapped_noise(rng: np.random.Generator, cell_px: int) -> np.ndarray:
    """Sky-sized noise periodic in azimuth: n(x) = (1 - x/W) A(x + W) + (x/W) A(x)."""
    a = noise(rng, SKY_H, 2 * SKY_W, cell_px)
    x = (np.arange(SKY_W, dtype=np.float32) / SKY_W)[None, :]
    return (1 - x) * a[:, SKY_W:] + x * a[:, :SKY_W]


def sky(rng: np.random.Generator, warm: bool) -> np.ndarray:
    """Sky panorama ``(Hs, Ws + 1, 3)``: rows 0..Hs-1 = zenith side .. horizon; last col wraps."""
    el = np.linspace(1.0, 0.0, SKY_H, dtype=np.float32)[:, None, None]
    if warm:
        top, low = np.array([150, 95, 70], np.float32), np.array([120, 170, 235], np.float32)
    else:
        top, low = np.array([205, 140, 80], np.float32), np.array([235, 215, 200], np.float32)
    img = low + (top - low) * el**0.6
    clouds = np.clip(wrapped_noise(rng, 40) + 0.5 * wrapped_noise(rng, 12), 0, 1.5)
    cloud_bgr = (
        np.array([200, 205, 215], np.float32) if warm else np.array([250, 250, 250], np.float32)
    )
    a = (clouds / 1.5)[..., None] * 0.8
    sky = np.clip(img * (1 - a) + cloud_bgr * a, 0, 255).astype(np.uint8)
    return np.concatenate([sky, sky[:, :1]], axis=1)
