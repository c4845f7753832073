"""The event signals of a visual run (:mod:`vizloc.run.events`) from its gathered series.

The state is the filter's ``localization``; positions are arc lengths along the route [m];
a jump is a move of more than :data:`JUMP_KEYFRAMES` key-frame spacings (at least
:data:`JUMP_MIN_M`) between two steps; errors and the tolerance are in the run's unit.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from vizloc.run.events import Signals
from vizloc.run.metrics import RunSeries

JUMP_KEYFRAMES = 10.0  # key-frame spacings: a move of more than this between steps is a jump
JUMP_MIN_M = 10.0  # [m] the smallest jump, whatever the spacing


def jump_limit_m(keyframe_s_m: list[float]) -> float:
    """The jump threshold [m] of a map with key frames at ``keyframe_s_m``."""
    s = np.asarray(keyframe_s_m, dtype=np.float64)
    spacing = float(np.median(np.diff(s))) if s.size > 1 else 0.0
    return max(JUMP_MIN_M, JUMP_KEYFRAMES * spacing)


def visual_signals(series: RunSeries, meta: Mapping[str, Any]) -> Signals:
    """The signals of a visual run's ``series`` (:func:`vizloc.run.metrics.read_series`)."""
    c = series.scalars
    truth = np.asarray(c["truth_s_m"], dtype=np.float64)
    tolerance = meta.get("tolerance")
    return Signals(
        state=np.asarray(c["localization"]),
        position_m=np.asarray(c["estimate_s_m"], dtype=np.float64),
        truth_m=truth if np.isfinite(truth).any() else None,
        error=np.asarray(c["error"], dtype=np.float64),
        tolerance=None if tolerance is None else float(tolerance),
        unit=meta.get("error_unit"),
        jump_m=jump_limit_m(list(meta.get("keyframe_s_m") or [])),
        loops=np.zeros((0, 2), dtype=np.int64),
        outside=_side(np.asarray(c["outside_map"], dtype=bool), c, meta),
    )


def _side(outside: np.ndarray, c: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> np.ndarray:
    """``(T,)`` -1 / +1 where the vehicle is before the map's start / beyond its end, else 0
    (a step beyond an end reports that end or a place past it)."""
    ends = list(meta.get("keyframe_s_m") or [])
    mid = 0.5 * (float(ends[0]) + float(ends[-1])) if ends else 0.0
    estimate = np.asarray(c["estimate_s_m"], dtype=np.float64)
    return np.where(outside, np.where(estimate < mid, -1, 1), 0)
