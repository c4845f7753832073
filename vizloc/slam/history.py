"""What loop closure keeps of a PF-SLAM run's past (part of the filter state, checkpointed)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from vizloc.slam.grid import OccupancyGrid
from vizloc.slam.types import ScanInput


@dataclass(frozen=True)
class History:
    """What loop closure needs of the past: the map pose and scan of every step, the relative
    pose of each step from the one before (``chain``, scan-matched against the steps just
    before it: never against old map), the accepted loops ``(old step, new step, relative
    pose)``, grids after some steps, the last try and how many edges the last optimisation saw."""

    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    scans: tuple[ScanInput, ...] = ()
    points: tuple[np.ndarray, ...] = ()
    chain: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    travel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    loops: tuple[tuple[int, int, np.ndarray], ...] = ()
    snapshots: tuple[tuple[int, OccupancyGrid], ...] = ()
    last_try: int = 0
    optimised: tuple[int, int] = (0, 0)
    rederived: int = 0

    def appended(
        self,
        pose: np.ndarray,
        scan: ScanInput,
        points: np.ndarray,
        grid: OccupancyGrid,
        chain_z: np.ndarray | None,
        snapshot_every: int,
    ) -> History:
        """This history with step ``len(poses)`` drawn at ``pose`` (``points`` its scan's body
        end points as matched, ``chain_z`` its relative pose from the step before, None for the
        first); ``grid`` is the map after it."""
        k = self.poses.shape[0]
        snaps = self.snapshots
        if k % snapshot_every == 0:
            snaps = (*snaps, (k, grid))
        poses = np.vstack([self.poses, np.asarray(pose, dtype=np.float64)[None]])
        chain, step_m = self.chain, 0.0
        if chain_z is not None:
            chain = np.vstack([chain, np.asarray(chain_z, dtype=np.float64)[None]])
            step_m = float(np.hypot(chain_z[0], chain_z[1]))
        last = float(self.travel[-1]) if self.travel.size else 0.0
        travel = np.append(self.travel, last + step_m)
        return replace(
            self,
            poses=poses,
            scans=(*self.scans, scan),
            points=(*self.points, points),
            chain=chain,
            travel=travel,
            snapshots=snaps,
        )
