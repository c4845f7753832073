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
CARMEN ≤ 0.3 m). The "what was tried" numbers of docs/slam.md come from this.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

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


def one(overrides: str, name: str, seed: int) -> dict[str, Any]:
    """One whole-log run: ``log``, ``seed``, ``ate_m`` (the final trajectory: loop closures
    correct the estimates before them), ``dr_ate_m`` (dead reckoning), ``scans``, ``seconds``."""
    cfg = config_from_mapping(json.loads(overrides))
    scans, _ = open_log(log_path(name))
    if name != "intel_raw":
        rng = np.random.default_rng([seed, 1])
        scans = add_odometry_noise(scans, CARMEN_NOISE.sigma_xy_m, CARMEN_NOISE.sigma_yaw_rad, rng)
    t0 = time.perf_counter()
    est, dr, truth = [], [], []
    for _, rec in run(scans, cfg, np.random.default_rng(seed)):
        if rec.corrected_poses is not None:  # a loop closure moved the earlier estimates
            est[: len(rec.corrected_poses) - 1] = list(rec.corrected_poses[:-1, :2])
        est.append(rec.best_pose[:2])
        dr.append(rec.dead_reckoning[:2])
        truth.append(rec.truth_pose[:2] if rec.truth_pose is not None else (np.nan, np.nan))
    secs = time.perf_counter() - t0
    e, d, t = np.array(est), np.array(dr), np.array(truth)
    has = np.isfinite(t[:, 0])
    ate, _ = ate_rmse(e[has], t[has])
    dr_ate, _ = ate_rmse(d[has], t[has])
    return {
        "log": name,
        "seed": seed,
        "ate_m": float(ate),
        "dr_ate_m": float(dr_ate),
        "scans": len(est),
        "seconds": secs,
    }


def readme_table(overrides: str, specs: list[str], runs: list[dict[str, Any]]) -> str:
    """The runs of one sweep as Markdown, a row per log."""
    by_log: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        by_log.setdefault(r["log"], []).append(r)
    rows = [
        "| log | scans | ATE RMSE by seed | mean / worst | runs ≤ goal | dead reckoning, mean |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for name, rs in by_log.items():
        ates = [r["ate_m"] for r in rs]
        each = ", ".join(f"{r['seed']}: {r['ate_m']:.3f}" for r in rs)
        ok = sum(a <= goal_m(name) for a in ates)
        dr = np.mean([r["dr_ate_m"] for r in rs])
        rows.append(
            f"| {name} | {rs[0]['scans']} | {each} m | {np.mean(ates):.3f} / {max(ates):.3f} m "
            f"| {ok} of {len(ates)} ≤ {goal_m(name)} m | {dr:.2f} m |"
        )
    return (
        f"Produced by `python bench/slam_sweep.py '{overrides}' {' '.join(specs)} --readme "
        "docs/slam.md`; CARMEN logs with odometry noise "
        "σ 0.03 m / 0.01 rad, the final trajectory's ATE.\n\n" + "\n".join(rows) + "\n"
    )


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
    ap.add_argument("--readme", help="put the table between this file's slam-other markers")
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
    done: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(one, args.overrides, n, s) for n, s in runs]
        for f in futures:
            r = f.result()
            done.append(r)
            results.setdefault(r["log"], []).append(r["ate_m"])
            print(
                f"{r['log']} seed {r['seed']}: ATE {r['ate_m']:.3f} m, dead reckoning "
                f"{r['dr_ate_m']:.2f} m ({r['seconds']:.0f} s)",
                flush=True,
            )
    for name, ates in results.items():
        ok = sum(a <= goal_m(name) for a in ates)
        print(
            f"{name}: mean {np.mean(ates):.3f} m, worst {np.max(ates):.3f} m, "
            f"{ok}/{len(ates)} runs ≤ {goal_m(name)} m   {args.overrides}"
        )
    if args.readme:
        from vizloc.route.evaluate import replace_between_markers

        replace_between_markers(
            Path(args.readme),
            readme_table(args.overrides, args.runs, done),
            "<!-- slam-other:start -->",
            "<!-- slam-other:end -->",
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
