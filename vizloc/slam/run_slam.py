"""A PF-SLAM run from a log to a run folder (the library behind ``vizloc slam``).

The folder, written under a temporary sibling name and renamed when complete::

    store/            RunStore: one SlamStep record per scan, grid snapshots + deltas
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
:func:`vizloc.slam.logs.add_odometry_noise` with its own generator ``default_rng([seed, 1])``;
the filter draws from ``default_rng(seed)``.
"""

from __future__ import annotations

import itertools
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vizloc.errors import ConfigError, VizlocError
from vizloc.run import metrics as mx
from vizloc.run.store import RunStore, write_json_atomic
from vizloc.slam.evaluate import ate_rmse, map_agreement
from vizloc.slam.grid import (
    OccupancyGrid,
    free_space_image,
    map_from_poses,
    probability_image,
)
from vizloc.slam.logs import LogInfo, add_odometry_noise, open_log
from vizloc.slam.params import config_to_dict
from vizloc.slam.pf_slam import SlamConfig, SlamStep, run
from vizloc.slam.replay import DEFAULT_SNAPSHOT_EVERY, append_step

STORE_DIR = "store"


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

    def add(self, s: SlamStep) -> None:
        """One step; a loop closure's corrected poses replace the earlier steps' (``best``
        is the final trajectory, ``online`` the estimate as it was at each step)."""
        self.rows["t_s"].append(s.t_s)
        if s.corrected_poses is not None:
            self.rows["best"][: len(s.corrected_poses) - 1] = list(s.corrected_poses[:-1])
            self.closures += 1
        self.rows["best"].append(np.asarray(s.best_pose, dtype=np.float64))
        self.rows["online"].append(np.asarray(s.best_pose, dtype=np.float64))
        self.rows["dr"].append(np.asarray(s.dead_reckoning, dtype=np.float64))
        self.rows["truth"].append(np.full(3, np.nan) if s.truth_pose is None else s.truth_pose)
        self.rows["ess"].append(s.ess)
        self.rows["score"].append(s.score)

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


def run_slam(
    log: str | Path,
    out_dir: str | Path,
    cfg: SlamConfig | None = None,
    seed: int = 0,
    odometry_noise: OdometryNoise | None = None,
    snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
    max_scans: int | None = None,
    progress: Callable[[SlamStep], None] | None = None,
) -> dict[str, Any]:
    """Run PF-SLAM over ``log`` into the folder ``out_dir`` (atomically); returns the metrics."""
    cfg = cfg or SlamConfig()
    log = Path(log)
    out = Path(out_dir)
    if seed < 0:
        raise ConfigError("seed", f"must be ≥ 0, got {seed}")
    if max_scans is not None and max_scans < 1:
        raise ConfigError("max_scans", f"must be ≥ 1, got {max_scans}")
    if snapshot_every < 1:
        raise ConfigError("snapshot_every", f"must be ≥ 1, got {snapshot_every}")
    if out.exists():
        raise VizlocError(f"{out}: run folder already exists")
    scans, info = open_log(log)
    if odometry_noise is not None:
        noise_rng = np.random.default_rng([seed, 1])
        scans = add_odometry_noise(
            scans, odometry_noise.sigma_xy_m, odometry_noise.sigma_yaw_rad, noise_rng
        )
    meta = {
        "kind": "slam",
        "log": str(log),
        "log_kind": info.kind,
        "seed": seed,
        "odometry_noise": None
        if odometry_noise is None
        else [odometry_noise.sigma_xy_m, odometry_noise.sigma_yaw_rad],
        "snapshot_every": snapshot_every,
        "config": config_to_dict(cfg),
        "status": "running",
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.running-{int(time.time() * 1000)}")
    try:
        rows = StepTable()
        started = time.perf_counter()
        cpu_started = time.process_time()
        with RunStore.create(tmp / STORE_DIR, meta) as store:
            state = None
            for state, rec in run(
                itertools.islice(scans, max_scans), cfg, np.random.default_rng(seed)
            ):
                append_step(store, rec, state.grid, snapshot_every)
                rows.add(rec)
                if progress is not None:
                    progress(rec)
            elapsed = time.perf_counter() - started
            cpu_s = time.process_time() - cpu_started
            if state is None:
                raise VizlocError(f"{log}: the log has no scans")
            store.update_meta(status="done", seconds=elapsed, scans=len(store))
            grid = state.grid
            table = rows.arrays()
            metrics: dict[str, Any] = {
                "scans": len(store),
                "seconds": elapsed,
                "cpu_seconds": cpu_s,
                "scans_per_s": len(store) / max(elapsed, 1e-9),
                "particles": cfg.n_particles,
                "seed": seed,
                "odometry_noise": meta["odometry_noise"],
                "store_bytes": store.disk_bytes(),
                "loop_closures": rows.closures,
            }
        write_exports(tmp, table, grid, cfg, metrics, log, info, max_scans)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return metrics
