"""Ground truth of a visual run's query frames: which map place each frame shows.

:func:`make_truth` reads what a run's ``truth`` names: ``index`` (:class:`IndexTruth`), a
correspondence table (:mod:`vizloc.route.truthfiles`) or a track of the query drive
(:class:`TrackTruth`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from vizloc.io.geo import Track, track_positions_at
from vizloc.io.trackio import read_track
from vizloc.route import truthfiles
from vizloc.route.keyframes import KeyframeMap


class Truth(Protocol):
    """Ground truth of a query frame: ``(truth_s_m, truth_frame)`` and the error unit."""

    @property
    def unit(self) -> str: ...

    @property
    def tolerance(self) -> float: ...

    def at(self, frame_index: int, t_s: float) -> tuple[float, float]: ...

    def error(
        self,
        step_est_s_m: float,
        est_frame: float,
        truth: tuple[float, float],
        frame_index: int | None = None,
    ) -> float: ...


@dataclass(frozen=True)
class IndexTruth:
    """Query frame i shows the place of reference-drive frame i (Gardens Point, Nordland)."""

    kmap: KeyframeMap
    tolerance: float = 2.0
    unit: str = "frames"

    def at(self, frame_index: int, t_s: float) -> tuple[float, float]:
        return float(self.kmap.s_of_frame(np.array([frame_index]))[0]), float(frame_index)

    def error(
        self,
        step_est_s_m: float,
        est_frame: float,
        truth: tuple[float, float],
        frame_index: int | None = None,
    ) -> float:
        return abs(est_frame - truth[1])


@dataclass(frozen=True)
class TrackTruth:
    """The query drive's own track, projected onto the mapped route; error along the route."""

    kmap: KeyframeMap
    track: Track
    tolerance: float = 5.0
    unit: str = "m"

    def at(self, frame_index: int, t_s: float) -> tuple[float, float]:
        xy = track_positions_at(self.track, np.array([frame_index]), np.array([t_s]), clamp=True)
        s = float(self.kmap.project(xy)[0])
        return s, float(self.kmap.frame_at(np.array([s]))[0])

    def error(
        self,
        step_est_s_m: float,
        est_frame: float,
        truth: tuple[float, float],
        frame_index: int | None = None,
    ) -> float:
        return abs(step_est_s_m - truth[0])


def make_truth(
    kmap: KeyframeMap,
    spec: str | Path | None,
    tolerance: float | None,
    query_frames: int | None = None,
) -> Truth | None:
    """The truth ``spec`` names, or None.

    ``"index"`` (query frame i ↔ map-source frame i); a correspondence table (a CSV with a
    ``frame,ref_frame`` header, or VPR-Bench's ``.npy``: :mod:`vizloc.route.truthfiles`, checked
    against ``query_frames`` when given); or a track file (CSV or GPX) of the query drive.
    """
    if spec is None:
        return None
    if str(spec) == "index":
        return IndexTruth(kmap, tolerance=2.0 if tolerance is None else tolerance)
    if str(spec).lower().endswith(".npy") or truthfiles.is_correspondence_csv(spec):
        return truthfiles.load_correspondence(kmap, spec, tolerance, query_frames)
    track = read_track(spec)
    return TrackTruth(kmap, track, tolerance=5.0 if tolerance is None else tolerance)
