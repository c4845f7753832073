"""A decoded video frame's grey image, from its luma plane where it has one.

For the 8-bit YUV formats the luma plane is the grey image: copied as it is for full-range
frames, stretched from limited range (16–235) to 0–255 by a table with FFmpeg's own rounding
otherwise, so the result equals FFmpeg's conversion to grey without its colour conversion (about
30 % of a 640×480 H.264 frame's decoding CPU). Other formats go through FFmpeg's conversion.
"""

from __future__ import annotations

import av
import cv2
import numpy as np

# Limited-range luma (16–235) to 0–255, rounded: what FFmpeg's conversion to grey does.
_LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * (255 / 219)), 0, 255).astype(np.uint8)
# 8-bit formats whose first plane is the luma, limited range unless the frame says otherwise
_LUMA_FIRST = frozenset(
    ("yuv420p", "yuv422p", "yuv444p", "yuv440p", "yuv411p", "yuv410p", "nv12", "nv21")
)
_LUMA_FIRST_FULL = frozenset(("yuvj420p", "yuvj422p", "yuvj444p", "yuvj440p", "yuvj411p"))
_COLOR_RANGE_FULL = 2  # AVCOL_RANGE_JPEG


def luma(vf: av.VideoFrame) -> np.ndarray:
    """The ``(H, W)`` uint8 grey image of a decoded frame, from its luma plane where it has
    one (no colour conversion), else FFmpeg's conversion to grey."""
    name = vf.format.name
    if name not in _LUMA_FIRST and name not in _LUMA_FIRST_FULL:
        return vf.to_ndarray(format="gray")
    plane = vf.planes[0]
    rows = np.frombuffer(memoryview(plane), np.uint8).reshape(-1, plane.line_size)
    y = rows[: vf.height, : vf.width]
    if name in _LUMA_FIRST_FULL or vf.color_range == _COLOR_RANGE_FULL:
        return y.copy()
    return cv2.LUT(y, _LIMITED_TO_FULL)
