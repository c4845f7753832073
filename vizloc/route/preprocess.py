"""Image preprocessing for visual localization: pure functions on numpy images.

Every function takes an image array and returns a new one; nothing is cached, nothing global.
Images are numpy arrays in OpenCV's layout: ``(H, W)`` grey or ``(H, W, 3)`` BGR, ``uint8``.

* :func:`to_gray` — BGR/BGRA/grey → ``(H, W)`` uint8 (ITU-R BT.601 luma, ``cv2.cvtColor``).
* :func:`resize` — to an exact ``(width_px, height_px)``; area averaging when shrinking
  (it is the anti-aliasing filter), bilinear when enlarging.
* :func:`fit_aspect` — rows cropped or mirrored about the centre to another aspect ratio: a
  camera of another aspect ratio with the same horizontal field of view.
* :func:`canny_edges` — Canny (1986) edge map, 0/255 uint8, as in Schlachtman (2010) §3.1.3:
  grey scale → edge image before image correlation. :func:`auto_canny_thresholds` picks the
  hysteresis thresholds from the image's own gradient statistics so that one setting works on
  day and night footage alike.
* :func:`smooth` — Gaussian blur, ``sigma_px`` in pixels of the input.
* :func:`patch_normalise` — SeqSLAM patch normalisation (Milford & Wyeth, ICRA 2012): the image
  is cut into non-overlapping ``patch_px × patch_px`` tiles (the last row/column of tiles may be
  smaller) and every tile is mapped to ``(x - mean) / std``; tiles with ``std < 1e-6``
  (flat: sky, a black frame) become 0.
* :func:`texture_score` — how much structure a frame carries, for skipping tunnels, black
  frames and a covered lens when a map is built. The frame is reduced to a fixed 64×32 grey
  thumbnail (so the number does not depend on resolution and sensor noise is averaged away) and
  the score is the mean Sobel gradient magnitude ``mean(sqrt(gx² + gy²)) / 8`` in grey levels
  per pixel (a ramp of 1 grey level per pixel scores 1). Recommended threshold:
  :data:`TEXTURE_MIN` = 1.5 — see its comment for the measurement.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from vizloc.errors import ConfigError

# Frames with texture_score below this carry too little structure to match (measured with
# `bench/scorer_accuracy.py --texture`). Nordland frames the dataset notes call dark (mean grey
# < 15): summer 215 frames, median 0.44, 90 % below 1.53; winter 165, median 1.11, q90 1.84; the
# dark frames above 1.5 look down a tunnel at its lit portal. Normal Nordland frames: 1 of
# 6,772 below 1.5 (winter, 1.41, a snow-shed exit); 1 % quantile 7.2 (summer), 3.4 (winter).
# Gardens Point, night included, never scores below 9.5.
TEXTURE_MIN = 1.5

_THUMB_WH = (64, 32)


def _check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise ConfigError(name, f"expected an (H, W) or (H, W, C) image, got shape {arr.shape}")
    if arr.ndim == 3 and arr.shape[2] not in (1, 3, 4):
        raise ConfigError(name, f"expected 1, 3 or 4 channels, got {arr.shape[2]}")
    return arr


def to_gray(image: np.ndarray) -> np.ndarray:
    """Return the ``(H, W)`` uint8 grey image of a BGR, BGRA or grey ``image``.

    uint8 input is used as is; other integer or float input is clipped to [0, 255] first.
    """
    arr = _check_image(image)
    if arr.dtype != np.uint8:
        if arr.dtype == np.bool_:
            arr = arr.astype(np.uint8) * 255
        else:
            arr = np.clip(np.nan_to_num(arr.astype(np.float32)), 0, 255).astype(np.uint8)
    if arr.ndim == 2:
        return arr
    if arr.shape[2] == 1:
        return np.ascontiguousarray(arr[:, :, 0])
    code = cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
    return cv2.cvtColor(np.ascontiguousarray(arr), code)


def resize(image: np.ndarray, size_wh_px: tuple[int, int]) -> np.ndarray:
    """Resize to exactly ``size_wh_px = (width, height)``; area averaging when shrinking.

    The aspect ratio is not kept: a map and its queries must simply share one size.
    """
    arr = _check_image(image)
    width, height = int(size_wh_px[0]), int(size_wh_px[1])
    if width < 1 or height < 1:
        raise ConfigError("size_wh_px", f"width and height must be >= 1, got {size_wh_px}")
    if arr.shape[1] == width and arr.shape[0] == height:
        return arr.copy()
    shrinking = width <= arr.shape[1] and height <= arr.shape[0]
    arr = np.ascontiguousarray(arr)
    if shrinking and arr.dtype == np.uint8:
        arr = _integer_area_input(arr, width, height)
    interp = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(arr, (width, height), interpolation=interp)


# Aspect ratios closer than this are taken as the same (a row or two of rounding).
ASPECT_TOLERANCE = 0.01


def fit_aspect(image: np.ndarray, aspect_wh: float) -> np.ndarray:
    """``image`` with rows cropped or added about its centre so that its width over height is
    ``aspect_wh``: the view of a camera with the same horizontal field of view and that aspect
    ratio (a 16:9 video from a 4:3 sensor shows its central 75 % of rows). Added rows mirror
    the image's own (``BORDER_REFLECT``). Unchanged when the ratios differ by at most
    :data:`ASPECT_TOLERANCE`."""
    arr = _check_image(image)
    if not aspect_wh > 0:
        raise ConfigError("aspect_wh", f"must be > 0, got {aspect_wh}")
    height, width = arr.shape[:2]
    rows = max(1, round(width / aspect_wh))
    if abs(width / height / aspect_wh - 1.0) <= ASPECT_TOLERANCE or rows == height:
        return arr
    if rows < height:
        top = (height - rows) // 2
        return arr[top : top + rows]
    top = (rows - height) // 2
    return cv2.copyMakeBorder(arr, top, rows - height - top, 0, 0, cv2.BORDER_REFLECT)


def _integer_area_input(arr: np.ndarray, width: int, height: int) -> np.ndarray:
    """``arr`` with its rows (or columns) repeated twice when that makes the area averaging
    to ``(width, height)`` an integer one (640×480 → 128×64: 5 × 7.5 becomes 5 × 15).

    OpenCV averages integer blocks about 3× faster than fractional ones. A row repeated
    twice weighs each source pixel as the fractional average does, so the result is the same
    exact average; it is also rounded the same when the block's area is odd (the exact
    value is then never half-way between two grey levels): the only case used.
    """
    h_src, w_src = arr.shape[:2]
    up_x, up_y = width // math.gcd(w_src, width), height // math.gcd(h_src, height)
    if up_x * up_y != 2:  # already integer (OpenCV's fast path), or a copy too large
        return arr
    block_x, block_y = w_src * up_x // width, h_src * up_y // height
    if (block_x * block_y) % 2 == 0:
        return arr
    return np.repeat(arr, 2, axis=0 if up_y == 2 else 1)


def auto_canny_thresholds(
    gray: np.ndarray, high_quantile: float = 0.8, min_high: float = 20.0
) -> tuple[float, float]:
    """Canny hysteresis thresholds ``(low, high)`` from the image's own Sobel gradients.

    ``high`` is the ``high_quantile`` quantile of the L1 Sobel gradient magnitude
    ``|gx| + |gy|`` (what Canny thresholds with ``L2gradient=False``; a step of c grey levels
    gives 4c), but at least ``min_high`` (20 = a 5-grey-level step), so that flat frames do not
    turn sensor noise into edges; ``low = high / 2.5``.
    """
    if not 0.0 < high_quantile < 1.0:
        raise ConfigError("high_quantile", f"must be in (0, 1), got {high_quantile}")
    g = to_gray(gray)
    gx = cv2.Sobel(g, cv2.CV_16S, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_16S, 0, 1, ksize=3)
    mag = np.abs(gx.astype(np.int32)) + np.abs(gy.astype(np.int32))
    high = max(float(np.quantile(mag, high_quantile)), float(min_high))
    return high / 2.5, high


def canny_edges(
    gray: np.ndarray, low: float | None = None, high: float | None = None
) -> np.ndarray:
    """Canny edge map of a grey image: ``(H, W)`` uint8, 255 on edges, 0 elsewhere.

    ``low``/``high`` are the hysteresis thresholds on the Sobel gradient magnitude (grey levels
    per pixel, 3×3 aperture); ``None`` for both picks them with :func:`auto_canny_thresholds`.
    """
    g = to_gray(gray)
    if low is None and high is None:
        low, high = auto_canny_thresholds(g)
    elif low is None or high is None:
        raise ConfigError("low/high", "give both Canny thresholds or neither")
    if not 0 <= low <= high:
        raise ConfigError("low/high", f"need 0 <= low <= high, got low={low}, high={high}")
    return cv2.Canny(g, float(low), float(high))


def smooth(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur with standard deviation ``sigma_px``; returns float32, same shape.

    ``sigma_px = 0`` returns the image as float32 unchanged.
    """
    arr = _check_image(image)
    if not sigma_px >= 0:
        raise ConfigError("sigma_px", f"must be >= 0, got {sigma_px}")
    out = arr.astype(np.float32)
    if sigma_px == 0:
        return out
    return cv2.GaussianBlur(out, (0, 0), sigmaX=float(sigma_px), borderType=cv2.BORDER_REFLECT)


def patch_normalise(image: np.ndarray, patch_px: int) -> np.ndarray:
    """SeqSLAM patch normalisation; returns float32 of the same shape.

    ``image`` is ``(H, W)`` or a stack ``(N, H, W)`` (each image is normalised on its own).
    Each non-overlapping ``patch_px × patch_px`` tile (edge tiles may be smaller) becomes
    zero mean and unit (population) standard deviation; flat tiles become 0.
    """
    arr = np.asarray(image)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise ConfigError("image", f"expected (H, W) or (N, H, W), got shape {arr.shape}")
    if int(patch_px) < 1:
        raise ConfigError("patch_px", f"must be >= 1, got {patch_px}")
    p = int(patch_px)
    x = arr.astype(np.float64)
    height, width = x.shape[-2:]
    rows = np.arange(0, height, p)
    cols = np.arange(0, width, p)
    # Block sums by reduceat: (..., nr, nc) tile sums of x and x², and the tile pixel counts.
    s1 = np.add.reduceat(np.add.reduceat(x, rows, axis=-2), cols, axis=-1)
    s2 = np.add.reduceat(np.add.reduceat(x * x, rows, axis=-2), cols, axis=-1)
    rh = np.diff(np.append(rows, height)).astype(np.intp)
    cw = np.diff(np.append(cols, width)).astype(np.intp)
    count = np.outer(rh, cw).astype(np.float64)
    mean = s1 / count
    var = np.maximum(s2 / count - mean * mean, 0.0)
    std = np.sqrt(var)
    flat = std < 1e-6 * np.maximum(1.0, np.abs(mean))
    inv = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, std))
    mean_full = np.repeat(np.repeat(mean, rh, axis=-2), cw, axis=-1)
    inv_full = np.repeat(np.repeat(inv, rh, axis=-2), cw, axis=-1)
    return ((x - mean_full) * inv_full).astype(np.float32)


def texture_score(gray: np.ndarray) -> float:
    """Mean Sobel gradient magnitude of the 64×32 grey thumbnail, in grey levels per pixel.

    Near 0 for black, flat or lens-capped frames; compare with :data:`TEXTURE_MIN`.
    """
    thumb = resize(to_gray(gray), _THUMB_WH).astype(np.float32)
    gx = cv2.Sobel(thumb, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(thumb, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return float(np.mean(np.sqrt(gx * gx + gy * gy)) / 8.0)
