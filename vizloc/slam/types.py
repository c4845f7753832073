"""The one record every SLAM log reader yields, whatever the file format."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScanInput:
    """One synchronised LiDAR scan with the motion since the previous scan.

    Attributes
    ----------
    index: position of the scan in the log (0-based).
    t_s: timestamp in seconds (line order where the log's clock is broken).
    odom_increment: ``(dx_m, dy_m, dyaw_rad)`` from the previous scan's pose to this one,
        in the previous pose's body frame (pose_k = pose_{k-1} ⊕ increment). Zeros for scan 0.
    ranges_m: ``(B,)`` float32 beam ranges.
    angles_rad: ``(B,)`` float32 beam angles in the body frame, counter-clockwise from +x.
    valid: ``(B,)`` bool, False for no-return / max-range beams (they clear free space only
        when ``max_range_m`` is used by the grid, they never mark a hit).
    max_range_m: the sensor's usable range; beams at or past it are "no return".
    truth_pose: ``(x_m, y_m, yaw_rad)`` ground truth where the log carries it, else None.
    """

    index: int
    t_s: float
    odom_increment: np.ndarray
    ranges_m: np.ndarray
    angles_rad: np.ndarray
    valid: np.ndarray
    max_range_m: float
    truth_pose: tuple[float, float, float] | None = None
