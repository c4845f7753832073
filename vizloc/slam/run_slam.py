"""The PF-SLAM run kind: a laser log through the filter, as the run driver computes it.

:class:`SlamRun` is what :mod:`vizloc.run.driver` needs of a SLAM run (metadata, fingerprint,
initial checkpoint, the steps from a checkpoint, the exports); :func:`from_meta` rebuilds it
from a store's metadata for resume; :func:`run_slam` is ``vizloc slam``. The folder, written
under a temporary sibling name and renamed when complete (:mod:`vizloc.run.folder`)::

    store/            RunStore: one SlamStep record per scan with the scan itself, the truth
                      in the map frame, grid snapshots + deltas
                      (vizloc.slam.replay.grid_at rebuilds the grid at any step)
    trajectory.csv    t_s,x_m,y_m,yaw_rad (the estimate) plus step, dr_x_m, dr_y_m, dr_yaw_rad
                      (dead reckoning), truth_x_m, truth_y_m, truth_yaw_rad (nan if unknown),
                      ess, score
    trajectory.tum    the estimate in TUM format (t tx ty tz qx qy qz qw)
    grid.npz          units (H, W) int16 log odds in log_odds_unit, origin_xy_m, cell_m
    grid.png          occupancy probability, north up (free white, occupied black, unknown grey)
    free_space.png    binary free-space map (white = free)
    metrics.json      scans, seconds (wall), cpu_seconds, scans_per_s, truth_scans, ate_rmse_m (SLAM) and
                      ate_rmse_dead_reckoning_m after rigid 2-D alignment, and, for logs with
                      truth at every scan, the agreement with the map built from the truth poses

Odometry noise for logs whose odometry is the truth (CARMEN corrected):
:func:`vizloc.slam.logs.add_odometry_noise` with its own generator ``default_rng([seed, 1])``
(drawn again from scan 0 on a resume, so the noise is the same); the filter draws from
``default_rng(seed)``.

Truth in the map frame (``truth_map_pose`` of a step): the filter's map frame puts the first
scan at the origin, the log's truth lives in its own frame. At the first step with truth,
``T_map_truth = best_pose ⊕ truth⁻¹`` is fixed (it is part of the checkpointed state), and
every truth pose is stored as ``T_map_truth ⊕ truth``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vizloc.configs import flat_keys
from vizloc.errors import ConfigError, VizlocError
from vizloc.run import metrics as mx
from vizloc.run.checkpoint import Checkpoint
from vizloc.run.compare import Track
from vizloc.run.driver import CheckpointPolicy
from vizloc.run.events import Signals
from vizloc.run.folder import run_in_folder
from vizloc.run.store import RunStore, write_json_atomic
from vizloc.slam.evaluate import ate_rmse, map_agreement
from vizloc.slam.grid import (
    OccupancyGrid,
    free_space_image,
    map_from_poses,
    probability_image,
)
from vizloc.slam.history import History
from vizloc.slam.logs import LogInfo, add_odometry_noise, open_log
from vizloc.slam.motion import between, compose
from vizloc.slam.params import config_from_mapping, config_to_dict
from vizloc.slam.pf_slam import SlamConfig, SlamState, SlamStep, initial_state
from vizloc.slam.pf_slam import step as slam_step
from vizloc.slam.replay import COMPRESSED, DEFAULT_SNAPSHOT_EVERY, step_record
from vizloc.slam.types import ScanInput

NAME = "slam"


@dataclass(frozen=True)
class OdometryNoise:
    """Gaussian noise added to every pose increment: σ on dx and dy, σ on dyaw."""

    sigma_xy_m: float = 0.0
    sigma_yaw_rad: float = 0.0


def _save_grid(path: Path, grid: OccupancyGrid, cfg: SlamConfig) -> None:
    np.savez_compressed(
        path,
        units=grid.units,
        origin_xy_m=np.asarray(grid.origin_xy_m),
        cell_m=np.float64(grid.cell_m),
        log_odds_unit=np.float64(cfg.grid.log_odds_unit),
    )


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise VizlocError(f"{path}: could not write the image")


class StepTable:
    """The per-step numbers the exports need (the steps themselves live in the store)."""

    def __init__(self) -> None:
        self.rows: dict[str, list[Any]] = {
            k: [] for k in ("t_s", "best", "online", "dr", "truth", "ess", "score")
        }
        self.closures = 0

    def add(self, rec: Mapping[str, Any]) -> None:
        """One step's record; a loop closure's corrected poses replace the earlier steps'
        (``best`` is the final trajectory, ``online`` the estimate as it was at each step)."""
        self.rows["t_s"].append(float(rec["t_s"]))
        corrected = rec.get("corrected_poses")
        if corrected is not None:
            self.rows["best"][: len(corrected) - 1] = list(np.asarray(corrected)[:-1])
            self.closures += 1
        best = np.asarray(rec["best_pose"], dtype=np.float64)
        self.rows["best"].append(best)
        self.rows["online"].append(best)
        self.rows["dr"].append(np.asarray(rec["dead_reckoning"], dtype=np.float64))
        truth = rec.get("truth_pose")
        self.rows["truth"].append(np.full(3, np.nan) if truth is None else np.asarray(truth))
        self.rows["ess"].append(float(rec["ess"]))
        self.rows["score"].append(float(rec["score"]))

    @classmethod
    def of_store(cls, store: RunStore) -> StepTable:
        """The table of every step in ``store``."""
        table = cls()
        fields = ("best_pose", "dead_reckoning", "corrected_poses")
        for k in range(len(store)):
            table.add(store.read(k, fields=fields))
        return table

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v, dtype=np.float64) for k, v in self.rows.items()}
        for k in ("best", "online", "dr", "truth"):
            out[k] = out[k].reshape(-1, 3)
        out["step"] = np.arange(out["t_s"].size, dtype=np.float64)
        return out


def trajectory_metrics(table: dict[str, np.ndarray]) -> dict[str, Any]:
    """ATE of SLAM's final trajectory, of its online estimates and of dead reckoning at the
    scans with truth (None below 3 matches)."""
    has = np.isfinite(table["truth"][:, 0])
    out: dict[str, Any] = {"truth_scans": int(has.sum())}
    keys = {"ate_rmse_m": "best", "ate_rmse_online_m": "online", "ate_rmse_dead_reckoning_m": "dr"}
    for key, col in keys.items():
        out[key] = (
            ate_rmse(table[col][has, :2], table["truth"][has, :2])[0] if has.sum() >= 3 else None
        )
    return out


def reference_agreement(
    log: Path,
    info: LogInfo,
    table: dict[str, np.ndarray],
    grid: OccupancyGrid,
    cfg: SlamConfig,
    max_scans: int | None,
) -> dict[str, Any]:
    """Map agreement with the map built from the truth poses (logs with truth at every scan)."""
    has = np.isfinite(table["truth"][:, 0])
    if not info.truth or not has.all() or has.size < 3:
        return {}
    scans, _ = open_log(log)
    ref = map_from_poses(itertools.islice(scans, max_scans), list(table["truth"]), cfg.grid)
    _, al = ate_rmse(table["best"][:, :2], table["truth"][:, :2])
    # The estimate's yaw frame differs from the truth's by the alignment's rotation.
    agree = map_agreement(grid, ref, al)
    return {
        "map_agreement": agree.agreement,
        "map_known_cells_both": agree.known_both,
        "map_coverage": agree.coverage,
        "map_occupied_recall": agree.occupied_recall,
    }


def write_exports(
    folder: Path,
    table: dict[str, np.ndarray],
    grid: OccupancyGrid,
    cfg: SlamConfig,
    metrics: dict[str, Any],
    log: Path,
    info: LogInfo,
    max_scans: int | None = None,
) -> dict[str, Any]:
    """Write trajectory CSV/TUM, grid npz/PNG, free-space PNG and ``metrics.json`` to ``folder``.

    ``table`` is :meth:`StepTable.arrays`; ``metrics`` (updated in place and returned) gets the
    ATE numbers and, for logs with truth at every scan, the map agreement.
    """
    metrics.update(trajectory_metrics(table))
    metrics.update(reference_agreement(log, info, table, grid, cfg, max_scans))
    extra = {
        "step": table["step"],
        "dr_x_m": table["dr"][:, 0],
        "dr_y_m": table["dr"][:, 1],
        "dr_yaw_rad": table["dr"][:, 2],
        "truth_x_m": table["truth"][:, 0],
        "truth_y_m": table["truth"][:, 1],
        "truth_yaw_rad": table["truth"][:, 2],
        "ess": table["ess"],
        "score": table["score"],
    }
    best = table["best"]
    mx.write_trajectory_csv(folder / "trajectory.csv", table["t_s"], best[:, :2], best[:, 2], extra)
    mx.write_tum(folder / "trajectory.tum", table["t_s"], best[:, :2], best[:, 2])
    _save_grid(folder / "grid.npz", grid, cfg)
    _write_png(folder / "grid.png", probability_image(grid, cfg.grid))
    _write_png(folder / "free_space.png", free_space_image(grid))
    write_json_atomic(folder / "metrics.json", metrics)
    return metrics


@dataclass(frozen=True)
class SlamRunState:
    """What a SLAM run carries from step to step: the filter's state and ``T_map_truth``
    ``(3,)`` (None until the first step with truth)."""

    filter: SlamState
    anchor: np.ndarray | None = None


STATE_TYPES = {
    "SlamRunState": SlamRunState,
    "SlamState": SlamState,
    "OccupancyGrid": OccupancyGrid,
    "History": History,
    "ScanInput": ScanInput,
}
Records = Generator[tuple[dict[str, Any], Checkpoint], None, None]


def truth_in_map(anchor: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(3,)`` truth pose in the map frame: ``anchor ⊕ truth`` with ``anchor = T_map_truth``."""
    return np.asarray(compose(anchor, truth), dtype=np.float64)


class SlamRun:
    """A PF-SLAM run over a log (a :class:`vizloc.run.kinds.RunKind`).

    ``n_scans``: the log's scan count when the caller knows it (else it is counted once).
    """

    name = NAME
    state_types = STATE_TYPES
    compress = COMPRESSED

    def __init__(
        self,
        log: str | Path,
        cfg: SlamConfig | None = None,
        seed: int = 0,
        odometry_noise: OdometryNoise | None = None,
        snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
        max_scans: int | None = None,
        n_scans: int | None = None,
    ) -> None:
        if int(seed) != seed or not 0 <= seed < 2**63:
            raise ConfigError("seed", f"must be an integer in [0, 2^63), got {seed!r}")
        if max_scans is not None and max_scans < 1:
            raise ConfigError("max_scans", f"must be ≥ 1, got {max_scans}")
        if snapshot_every < 1:
            raise ConfigError("snapshot_every", f"must be ≥ 1, got {snapshot_every}")
        self.log = Path(log)
        self.cfg = cfg or SlamConfig()
        self.seed = int(seed)
        self.noise = odometry_noise
        self.snapshot_every = int(snapshot_every)
        self.max_scans = max_scans
        _, self.info = open_log(self.log)  # refuses a missing or unreadable log now
        self._n_scans = n_scans if n_scans is not None else self.info.n_scans

    def _noise_list(self) -> list[float] | None:
        return None if self.noise is None else [self.noise.sigma_xy_m, self.noise.sigma_yaw_rad]

    def meta(self) -> dict[str, Any]:
        return {
            "kind": NAME,
            "log": str(self.log),
            "log_kind": self.info.kind,
            "seed": self.seed,
            "odometry_noise": self._noise_list(),
            "snapshot_every": self.snapshot_every,
            "config": config_to_dict(self.cfg),
            "inputs": {"log": str(self.log.resolve()), "max_scans": self.max_scans},
            "status": "running",
        }

    def fingerprint(self) -> str:
        doc = {
            "cfg": config_to_dict(self.cfg),
            "seed": self.seed,
            "noise": self._noise_list(),
            "snapshot_every": self.snapshot_every,
            "max_scans": self.max_scans,
            "log": [self.info.kind, self.info.n_scans],
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]

    def initial(self) -> Checkpoint:
        rng = np.random.default_rng(self.seed)
        return Checkpoint(
            0, 0, SlamRunState(initial_state(self.cfg)), dict(rng.bit_generator.state)
        )

    def total(self) -> int:
        if self._n_scans is None:
            scans, _ = open_log(self.log)
            self._n_scans = sum(1 for _ in scans)
        n = self._n_scans
        return n if self.max_scans is None else min(n, self.max_scans)

    def _scans(self) -> Any:
        scans, _ = open_log(self.log)
        if self.noise is not None:
            noise_rng = np.random.default_rng([self.seed, 1])
            scans = add_odometry_noise(
                scans, self.noise.sigma_xy_m, self.noise.sigma_yaw_rad, noise_rng
            )
        return scans

    def steps(self, start: Checkpoint) -> Records:
        rng = start.make_rng()
        state: SlamRunState = start.state
        scans = itertools.islice(self._scans(), start.next_frame, self.max_scans)
        for k, scan in enumerate(scans, start=start.steps):
            filt, rec = slam_step(state.filter, scan, self.cfg, rng)
            anchor = state.anchor
            extra: dict[str, Any] = {"step": k}
            if rec.truth_pose is not None:
                if anchor is None:  # T_map_truth = best ⊕ truth⁻¹
                    anchor = np.asarray(
                        compose(rec.best_pose, between(rec.truth_pose, np.zeros(3)))
                    )
                extra["truth_map_pose"] = [float(v) for v in truth_in_map(anchor, rec.truth_pose)]
            state = SlamRunState(filt, anchor)
            record = step_record(rec, filt.grid, k, self.snapshot_every, scan, extra)
            yield (
                record,
                Checkpoint(
                    k + 1,
                    start.next_frame + (k + 1 - start.steps),
                    state,
                    dict(rng.bit_generator.state),
                ),
            )

    def exports(
        self, folder: Path, store: RunStore, last: Checkpoint, timing: Mapping[str, float]
    ) -> dict[str, Any]:
        n = len(store)
        table = StepTable.of_store(store)
        metrics: dict[str, Any] = {
            "scans": n,
            "seconds": timing["seconds"],
            "cpu_seconds": timing["cpu_seconds"],
            "scans_per_s": timing["steps_per_s"],
            "particles": self.cfg.n_particles,
            "seed": self.seed,
            "odometry_noise": self._noise_list(),
            "store_bytes": store.disk_bytes(),
            "loop_closures": table.closures,
        }
        grid = last.state.filter.grid
        return write_exports(
            folder, table.arrays(), grid, self.cfg, metrics, self.log, self.info, n
        )


def from_meta(meta: Mapping[str, Any], worker: str = "thread") -> SlamRun:
    """The run of a store's metadata again (SLAM runs compute on the caller's thread)."""
    noise = meta.get("odometry_noise")
    return SlamRun(
        meta["inputs"]["log"],
        config_from_mapping(meta["config"]),
        int(meta["seed"]),
        None if noise is None else OdometryNoise(float(noise[0]), float(noise[1])),
        int(meta["snapshot_every"]),
        meta["inputs"].get("max_scans"),
    )


COMPARE_TOLERANCE_M = 0.3  # two SLAM estimates this far apart have parted (the ATE goal)


def track_of(store: RunStore) -> Track:
    """What a SLAM run is compared on (:mod:`vizloc.run.compare`): the scan of each step, the
    estimate's map x, y, its distance to the truth in the map frame (NaN without truth)."""
    n = len(store)
    xy, err, ess = np.zeros((n, 2)), np.full(n, np.nan), np.zeros(n)
    truth_xy = np.full((n, 2), np.nan)
    n_particles = max(1, int(store.meta["config"]["n_particles"]))
    for k in range(n):
        rec = store.read(k, fields=("best_pose",))
        xy[k] = np.asarray(rec["best_pose"], dtype=np.float64)[:2]
        ess[k] = float(rec["ess"]) / n_particles
        truth = rec.get("truth_map_pose")
        if truth is not None:
            truth_xy[k] = truth[:2]
            err[k] = float(np.hypot(xy[k, 0] - truth[0], xy[k, 1] - truth[1]))
    return Track(
        np.arange(n), xy, err, np.ones(n, bool), ess, COMPARE_TOLERANCE_M, "m", xy, truth_xy
    )


def event_signals(store: RunStore) -> Signals:
    """What a SLAM run's bookmarks are found in (:mod:`vizloc.run.events`): its loop closures
    and its error against the truth crossing :data:`COMPARE_TOLERANCE_M`."""
    track = track_of(store)
    loops = []
    for k in range(len(store)):
        old = int(store.read(k, fields=()).get("loop_step", -1))
        if old >= 0:
            loops.append((k, old))
    has_truth = bool(np.isfinite(track.error).any())
    return Signals(
        state=None,
        position_m=track.xy_m,
        truth_m=track.truth_xy_m if has_truth else None,
        error=track.error,
        tolerance=COMPARE_TOLERANCE_M if has_truth else None,
        unit="m",
        jump_m=None,
        loops=np.asarray(loops, dtype=np.int64).reshape(-1, 2),
    )


FORK_FIXED = ("n_particles", "grid")  # the particle count; the grid's cells and rules


def config_of(meta: Mapping[str, Any]) -> SlamConfig:
    """The configuration of the SLAM run of a store's metadata."""
    return config_from_mapping(meta["config"])


def fork_config(meta: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    """The configuration (as stored) of a fork of the SLAM run of ``meta`` with ``params``
    over it; a key under :data:`FORK_FIXED`, unknown, or with a bad value is a ConfigError
    naming it."""
    parent = config_of(meta)
    for key in flat_keys(params, parent):
        if key.split(".")[0] in FORK_FIXED:
            raise ConfigError(key, "cannot change in a fork (it is the parent's to step k)")
    return config_to_dict(config_from_mapping(params, parent))


def forked(meta: Mapping[str, Any], params: Mapping[str, Any], worker: str = "thread") -> SlamRun:
    """The run of a fork of the SLAM run of ``meta`` with ``params`` (:func:`fork_config`)."""
    return from_meta({**meta, "config": fork_config(meta, params)}, worker=worker)


def step_numbers(store: RunStore) -> dict[str, Any]:
    """Every step's numbers as the run player shows them (:func:`vizloc.slam.clip.step_numbers`)."""
    from vizloc.slam.clip import step_numbers as numbers

    return numbers(store)


def clip_painter(store: RunStore, layout: str, steps: tuple[int, int]) -> Any:
    """The video-clip painter of a SLAM run (:class:`vizloc.slam.clip.SlamPainter`)."""
    from vizloc.slam.clip import SlamPainter

    return SlamPainter(store, layout, steps)


def run_slam(
    log: str | Path,
    out_dir: str | Path,
    cfg: SlamConfig | None = None,
    seed: int = 0,
    odometry_noise: OdometryNoise | None = None,
    snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
    max_scans: int | None = None,
    progress: Callable[[SlamStep], None] | None = None,
    checkpoints: CheckpointPolicy | None = None,
) -> dict[str, Any]:
    """Run PF-SLAM over ``log`` into the folder ``out_dir`` (atomically, resumable with
    ``vizloc resume``); returns the metrics."""
    run = SlamRun(log, cfg, seed, odometry_noise, snapshot_every, max_scans)
    on_step = None if progress is None else (lambda rec: progress(SlamStep.from_record(rec)))
    return run_in_folder(run, out_dir, checkpoints, on_step)
