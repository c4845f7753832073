"""Comparing runs of the same input on one timeline: where their estimates part, and where one
is right and the other is not.

Each kind reads a run's :class:`Track` from its store (``track_of(store)`` in the kind's
module): per step, the input it read (``align``: a query frame, a log scan), the estimate as a
position in the unit of the run's truth (``position``: frames along the route for frame-index
truth, metres otherwise; a SLAM run's map x, y), its error against the truth and the tolerance
in that unit. Runs are aligned on ``align``: a fork and its parent, or two configurations of
the same query.

:func:`divergence` of two tracks gives the first aligned step where the estimates are more than
the tolerance apart, and every stretch of steps where exactly one of the two is within the
tolerance of the truth (``a_only`` / ``b_only``): the marks a viewer jumps to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Track:
    """What a run is compared on, one row per stored step.

    align: ``(T,)`` int, the input of each step (query frame index, scan index).
    position: ``(T, D)`` the estimate in ``unit`` (D = 1 along a route, 2 on a SLAM map).
    error: ``(T,)`` error against the truth in ``unit``, NaN where there is none.
    localized: ``(T,)`` bool, the run said it knows where it is.
    ess: ``(T,)`` the particles' effective sample size, as a share of the particle count.
    tolerance, unit: what counts as right, and the unit of position and error.
    xy_m, truth_xy_m: ``(T, 2)`` the estimate and the truth in the local frame [m] (NaN where
        there is no truth), to draw the runs on one map.
    route_xy_m: ``(R, 2)`` the mapped route a visual run follows (None for a SLAM run).
    """

    align: np.ndarray
    position: np.ndarray
    error: np.ndarray
    localized: np.ndarray
    ess: np.ndarray
    tolerance: float | None
    unit: str | None
    xy_m: np.ndarray
    truth_xy_m: np.ndarray
    route_xy_m: np.ndarray | None = None


def _runs(mask: np.ndarray, steps: np.ndarray) -> list[list[int]]:
    """``[[first, last], …]`` of the stretches where ``mask`` holds, as values of ``steps``."""
    out: list[list[int]] = []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        out.append([int(steps[start]), int(steps[stop - 1])])
    return out


def divergence(a: Track, b: Track, tolerance: float | None = None) -> dict[str, Any]:
    """Where ``a`` and ``b`` part (see the module docstring), on the inputs both read.

    Returns ``first_apart`` (the aligned input, or None), ``apart_steps`` (how many aligned
    steps are apart), ``a_only`` and ``b_only`` (stretches ``[first, last]`` of inputs where
    only that run is within tolerance), ``aligned`` (inputs both read) and the tolerance used
    (``a``'s unless given).
    """
    tol = a.tolerance if tolerance is None else tolerance
    common, ia, ib = np.intersect1d(a.align, b.align, return_indices=True)
    out: dict[str, Any] = {
        "aligned": int(common.size),
        "tolerance": tol,
        "unit": a.unit,
        "first_apart": None,
        "apart_steps": 0,
        "a_only": [],
        "b_only": [],
    }
    if tol is None or common.size == 0 or a.position.shape[1] != b.position.shape[1]:
        return out
    gap = np.linalg.norm(a.position[ia] - b.position[ib], axis=1)
    apart = gap > tol
    if apart.any():
        out["first_apart"] = int(common[np.argmax(apart)])
    out["apart_steps"] = int(apart.sum())
    ok_a = np.abs(a.error[ia]) <= tol  # NaN (no truth) is never within
    ok_b = np.abs(b.error[ib]) <= tol
    out["a_only"] = _runs(ok_a & ~ok_b, common)
    out["b_only"] = _runs(ok_b & ~ok_a, common)
    return out


def differing(configs: list[dict[str, Any]]) -> list[str]:
    """The dotted keys whose values are not the same in every one of ``configs`` (flat)."""
    keys = sorted(set().union(*configs)) if configs else []
    return [k for k in keys if len({repr(c.get(k)) for c in configs}) > 1]
