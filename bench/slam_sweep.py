"""PF-SLAM parameter sweep: ATE RMSE of one configuration over logs × seeds, nothing stored.

    .venv/bin/python bench/slam_sweep.py '{"beta": 1.0}' aces:0-4 intel:0-4 [--jobs 2]
    .venv/bin/python bench/slam_sweep.py '{"proposal": "window_max", "estimate": "best"}' intel_raw:0-4

The first argument is a JSON object of :class:`vizloc.slam.pf_slam.SlamConfig` overrides,
nested like a parameter file (``{"match": {"step_yaw_rad": 0.01}}``); each further argument
``LOG:SEEDS`` names a log (``intel_raw`` or a CARMEN corrected log: ``intel``, ``aces``,
``freiburg-079``) and a seed or a range. CARMEN logs get bench/slam.py's odometry noise
(σ 0.03 m / 0.01 rad), drawn from ``default_rng([seed, 1])`` as in ``run_slam``, so a seed here
gives the same ATE as ``bench/slam.py`` and ``vizloc slam``. Prints the ATE of every run, then
per log the mean, the worst and how many runs meet the issue's goal (Intel raw ≤ 0.25 m,
CARMEN ≤ 0.3 m). The README's "what was tried" numbers come from this.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from slam import CARMEN_NOISE, log_path

from vizloc.errors import VizlocError
from vizloc.slam.evaluate import ate_rmse
from vizloc.slam.logs import add_odometry_noise, open_log
from vizloc.slam.params import config_from_mapping
from vizloc.slam.pf_slam import run


def goal_m(name: str) -> float:
    """The issue's ATE goal for a log."""
    return 0.25 if name == "intel_raw" else 0.3


def one(overrides: str, name: str, seed: int) -> tuple[str, int, float, float]:
    """``(log, seed, ATE RMSE, seconds)`` of one whole-log run (the final trajectory: loop
    closures correct the estimates before them)."""
    cfg = config_from_mapping(json.loads(overrides))
    scans, _ = open_log(log_path(name))
    if name != "intel_raw":
        rng = np.random.default_rng([seed, 1])
        scans = add_odometry_noise(scans, CARMEN_NOISE.sigma_xy_m, CARMEN_NOISE.sigma_yaw_rad, rng)
    t0 = time.perf_counter()
    est, truth = [], []
    for _, rec in run(scans, cfg, np.random.default_rng(seed)):
        if rec.corrected_poses is not None:  # a loop closure moved the earlier estimates
            est[: len(rec.corrected_poses) - 1] = list(rec.corrected_poses[:-1, :2])
        est.append(rec.best_pose[:2])
        truth.append(rec.truth_pose[:2] if rec.truth_pose is not None else (np.nan, np.nan))
    e, t = np.array(est), np.array(truth)
    has = np.isfinite(t[:, 0])
    ate, _ = ate_rmse(e[has], t[has])
    return name, seed, float(ate), time.perf_counter() - t0


def parse_runs(specs: list[str]) -> list[tuple[str, int]]:
    """``LOG:A`` or ``LOG:A-B`` → ``[(LOG, seed), …]``."""
    out = []
    for spec in specs:
        name, _, seeds = spec.partition(":")
        lo, _, hi = seeds.partition("-")
        if not name or not lo.isdigit() or (hi and not hi.isdigit()):
            raise ValueError(f"{spec!r}: expected LOG:SEED or LOG:FIRST-LAST")
        out += [(name, s) for s in range(int(lo), int(hi or lo) + 1)]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("overrides", help="JSON object of SlamConfig overrides ('{}': the defaults)")
    ap.add_argument("runs", nargs="+", help="LOG:SEEDS, e.g. aces:0-4")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (processes)")
    args = ap.parse_args(argv)
    try:
        config_from_mapping(json.loads(args.overrides))
        runs = parse_runs(args.runs)
    except (ValueError, VizlocError) as exc:
        ap.error(str(exc))
    for name in {n for n, _ in runs}:
        if not log_path(name).is_file():
            ap.error(f"{name}: no such log ({log_path(name)})")
    results: dict[str, list[float]] = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(one, args.overrides, n, s) for n, s in runs]
        for f in futures:
            name, seed, ate, secs = f.result()
            results.setdefault(name, []).append(ate)
            print(f"{name} seed {seed}: ATE {ate:.3f} m ({secs:.0f} s)", flush=True)
    for name, ates in results.items():
        ok = sum(a <= goal_m(name) for a in ates)
        print(
            f"{name}: mean {np.mean(ates):.3f} m, worst {np.max(ates):.3f} m, "
            f"{ok}/{len(ates)} runs ≤ {goal_m(name)} m   {args.overrides}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
