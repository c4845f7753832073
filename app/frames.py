"""Frames of a drive source as JPEG (the source's thumbnails, a run step's query frame)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import HTTPException

from app.catalog import SourceRow
from vizloc.route.preprocess import canny_edges

IMAGE_SOURCES = ("video", "images")  # source kinds made of image frames (a map, a query)
EDGE_BGR = (255, 255, 0)  # cyan edge overlay


def jpeg_of_frame(
    state: Any, row: SourceRow, index: int, width_px: int | None, edges: bool = False
) -> bytes:
    """Frame ``index`` of a source as JPEG bytes (optionally resized to ``width_px``).

    ``edges`` paints the frame's Canny edges (:func:`vizloc.route.preprocess.canny_edges`) in cyan.
    """
    if row["kind"] not in IMAGE_SOURCES:
        raise HTTPException(409, f"source {row['id']} is a SLAM log: it has no image frames")
    if not 0 <= index < row["frames"]:
        raise HTTPException(404, f"frame {index} is outside 0..{row['frames'] - 1}")
    with state.source(row["id"], Path(row["path"])) as src:
        image = src.read(index).image
    if edges:
        image = image.copy()
        image[canny_edges(image) > 0] = EDGE_BGR
    if width_px is not None and width_px < image.shape[1]:
        h = max(1, round(image.shape[0] * width_px / image.shape[1]))
        image = cv2.resize(image, (width_px, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise HTTPException(500, "JPEG encoding failed")
    return bytes(buf)


def rgb_frame(state: Any, row: SourceRow, index: int, width_px: int) -> np.ndarray | None:
    """Frame ``index`` of a source as ``(h, w, 3)`` uint8 RGB at most ``width_px`` wide (the
    3-D view's query frustum), None when the source has no such frame."""
    if row["kind"] not in IMAGE_SOURCES or not 0 <= index < row["frames"]:
        return None
    with state.source(row["id"], Path(row["path"])) as src:
        image = src.read(index).image
    if width_px < image.shape[1]:
        h = max(1, round(image.shape[0] * width_px / image.shape[1]))
        image = cv2.resize(image, (width_px, h), interpolation=cv2.INTER_AREA)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(image[:, :, ::-1])
