"""The PF-SLAM run job: one scan per filter step, stored as it is computed, exported at the end.

The job drives :func:`vizloc.slam.pf_slam.step` itself (not :func:`vizloc.slam.run_slam.run_slam`)
so that it passes the job runner's gate between two steps: pause, single step, cancel and the
live feed behave exactly as for a visual run (:mod:`app.jobs`). Each step goes to the run's
RunStore through :func:`vizloc.slam.replay.append_step`, with two extras:

* the scan itself (:func:`vizloc.slam.replay.scan_fields`), so ``…/steps/{k}/scan`` can draw
  its rays;
* ``truth_map_pose``: the log's truth in the map frame. The filter's map frame puts the first
  scan at the origin; the log's truth lives in its own frame. At the first step with truth,
  ``T_map_truth = best_pose ⊕ truth⁻¹`` is fixed, and every truth pose is shown as
  ``T_map_truth ⊕ truth`` (for a CARMEN corrected log the first scan has truth and the
  frames then agree exactly; for the sparse Intel matches it anchors at the first match).

When the run stops (done, or cancelled: ``interrupted``) the run folder gets the exports of
``vizloc slam`` (:func:`vizloc.slam.run_slam.write_exports`: trajectory CSV/TUM, grid npz/PNG,
free-space PNG, metrics.json) over the steps computed.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vizloc.run.store import RunStore
from vizloc.slam.logs import add_odometry_noise, open_log
from vizloc.slam.motion import between, compose
from vizloc.slam.params import config_to_dict
from vizloc.slam.pf_slam import SlamConfig, initial_state
from vizloc.slam.pf_slam import step as slam_step
from vizloc.slam.replay import append_step, scan_fields
from vizloc.slam.run_slam import STORE_DIR, OdometryNoise, StepTable, write_exports

if TYPE_CHECKING:
    from app.jobs import JobRunner, _Job


@dataclass(frozen=True)
class SlamRunSpec:
    """What a SLAM run job needs; paths are resolved by the caller."""

    run_id: str
    log_path: Path
    run_dir: Path
    cfg: SlamConfig
    seed: int
    total: int  # scans the run will step through (the log's, or max_scans)
    odometry_noise: OdometryNoise | None = None
    max_scans: int | None = None
    snapshot_every: int = 50
    delay_s: float = 0.0
    start_paused: bool = False


def truth_in_map(anchor: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(3,)`` truth pose in the map frame: ``anchor ⊕ truth`` with ``anchor = T_map_truth``."""
    return np.asarray(compose(anchor, truth), dtype=np.float64)


def run_slam_job(runner: JobRunner, job: _Job, spec: SlamRunSpec) -> None:
    """The body of a SLAM run job (called by :class:`app.jobs.JobRunner` in the job's thread).

    Uses the runner's gate and progress writes, as the visual run body does.
    """
    if job.cancel:
        runner._finish_run(job, "interrupted", error="cancelled before it started")
        return
    with job.cond:
        job.status = "paused" if job.paused else "running"
        job.total = spec.total
    runner._flush_run(job, force=True, started_at=time.time())
    scans, info = open_log(spec.log_path)
    noise = spec.odometry_noise
    if noise is not None:
        noise_rng = np.random.default_rng([spec.seed, 1])  # as vizloc.slam.run_slam
        scans = add_odometry_noise(scans, noise.sigma_xy_m, noise.sigma_yaw_rad, noise_rng)
    meta: dict[str, Any] = {
        "kind": "slam",
        "log": str(spec.log_path),
        "log_kind": info.kind,
        "seed": spec.seed,
        "odometry_noise": None if noise is None else [noise.sigma_xy_m, noise.sigma_yaw_rad],
        "snapshot_every": spec.snapshot_every,
        "config": config_to_dict(spec.cfg),
        "status": "running",
    }
    rng = np.random.default_rng(spec.seed)
    state = initial_state(spec.cfg)
    table = StepTable()
    anchor: np.ndarray | None = None
    started = time.perf_counter()
    cpu_started = time.process_time()
    spec.run_dir.mkdir(parents=True, exist_ok=True)
    with RunStore.create(spec.run_dir / STORE_DIR, meta) as store:
        for k, scan in enumerate(itertools.islice(scans, spec.max_scans)):
            if not runner._gate(job, spec.delay_s):
                break
            state, rec = slam_step(state, scan, spec.cfg, rng)
            extra = scan_fields(scan)
            if rec.truth_pose is not None:
                if anchor is None:  # T_map_truth = best ⊕ truth⁻¹
                    anchor = np.asarray(
                        compose(rec.best_pose, between(rec.truth_pose, np.zeros(3)))
                    )
                extra["truth_map_pose"] = [float(v) for v in truth_in_map(anchor, rec.truth_pose)]
            append_step(store, rec, state.grid, spec.snapshot_every, extra)
            table.add(rec)
            with job.cond:
                job.steps = k + 1
                job.cond.notify_all()
            runner._flush_run(job)
        cancelled = job.cancel
        elapsed = time.perf_counter() - started
        status = "interrupted" if cancelled else "done"
        store.update_meta(status=status, seconds=elapsed, scans=len(store))
        n = len(store)
        metrics: dict[str, Any] | None = None
        if n:
            metrics = {
                "scans": n,
                "seconds": elapsed,
                "cpu_seconds": time.process_time() - cpu_started,
                "scans_per_s": n / max(elapsed, 1e-9),
                "particles": spec.cfg.n_particles,
                "seed": spec.seed,
                "odometry_noise": meta["odometry_noise"],
                "store_bytes": store.disk_bytes(),
            }
            write_exports(
                spec.run_dir, table.arrays(), state.grid, spec.cfg, metrics, spec.log_path, info, n
            )
    runner._finish_run(job, status, metrics=metrics, error="cancelled" if cancelled else None)
