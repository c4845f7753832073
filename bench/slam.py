"""PF-SLAM benchmark: correlation speed, the whole Intel raw log, CARMEN logs, run storage.

    .venv/bin/python bench/slam.py                 # everything, seeds 0–4 (about 50 min on 2 cores)
    .venv/bin/python bench/slam.py --part corr     # vectorised vs loop correlation only
    .venv/bin/python bench/slam.py --part intel    # the 2,726-scan Intel raw log
    .venv/bin/python bench/slam.py --part carmen   # intel, aces, freiburg-079 with odometry noise
    .venv/bin/python bench/slam.py --json out.json
    .venv/bin/python bench/slam.py --seeds 0       # seed 0 only (about 10 minutes)
    .venv/bin/python bench/slam.py --jobs 2 --spread-budget-s 1200   # spread 2 runs at a time

Accuracy is reported for seed 0 (timings, storage and the map agreement come from that run) and
as the spread over ``--seeds`` (default 0–4): mean and worst ATE RMSE, worst map agreement. The
seed sets both the filter's generator and, for CARMEN, the odometry noise drawn onto the
corrected increments. ``--spread-budget-s`` bounds the extra seeds' wall time: once it is spent,
the seeds not yet run are skipped and the table names the seeds actually run. The spread runs
come after every timed run, so ``--jobs`` never slows a timed one. Every run is a sweep trial
(:func:`vizloc.sweep.engine.run_trials`: a Ray task making the run folder ``vizloc slam`` would
make); one local Ray with ``--jobs`` workers runs them, the timed ones alone.

``corr``: 100 particles, 180 beams, 5 cm cells, a 9×9×9 (dx, dy, dyaw) window, on Intel raw
scans matched against the map of the scans before them; the likelihood field is built once per
scan and timed apart, both correlations read the same field. The vectorised
:func:`vizloc.slam.scan_match.correlate` is timed against a plain loop over particles and shifts
(numpy over the beams of one shift only), which lives here and nowhere else; both must give the
same scores. Every number printed is measured in this run.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.io.datasets import datasets_root
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.logs import open_log
from vizloc.slam.motion import MotionNoise, predict
from vizloc.slam.pf_slam import SlamConfig, match_points, run
from vizloc.slam.replay import grid_at
from vizloc.slam.run_slam import OdometryNoise
from vizloc.slam.scan_match import (
    LikelihoodField,
    MatchConfig,
    correlate,
    likelihood_field,
    match_window,
)
from vizloc.sweep.engine import run_trials, start_ray
from vizloc.sweep.spec import Case
from vizloc.sweep.trial import TrialTask

CARMEN_NOISE = OdometryNoise(sigma_xy_m=0.03, sigma_yaw_rad=0.01)


def loop_correlate(
    poses: np.ndarray, points: np.ndarray, lf: LikelihoodField, cfg: MatchConfig
) -> np.ndarray:
    """The same correlation as ``correlate``: one particle, one shift at a time. ``(N, Y, S, S)``."""
    h, w = lf.field.shape
    yaw_off, xy_off = cfg.yaw_offsets_rad(), cfg.xy_offsets_cells()
    out = np.zeros((len(poses), yaw_off.size, xy_off.size, xy_off.size), dtype=np.int64)
    for n in range(len(poses)):
        x, y, th0 = poses[n]
        for k in range(yaw_off.size):
            th = th0 + yaw_off[k]
            c, s = np.cos(th), np.sin(th)
            for j in range(xy_off.size):
                for i in range(xy_off.size):
                    wx = x + c * points[:, 0] - s * points[:, 1]
                    wy = y + s * points[:, 0] + c * points[:, 1]
                    cx = (
                        np.floor((wx - lf.origin_xy_m[0]) / lf.cell_m).astype(np.int64)
                        - lf.col0
                        + xy_off[i]
                    )
                    cy = (
                        np.floor((wy - lf.origin_xy_m[1]) / lf.cell_m).astype(np.int64)
                        - lf.row0
                        + xy_off[j]
                    )
                    ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
                    out[n, k, j, i] = int(lf.field[cy[ok], cx[ok]].sum(dtype=np.int64))
    return out


def bench_correlation(n_vector: int = 30, n_loop: int = 3) -> dict[str, Any]:
    """Scans/s of the correlation step, vectorised and looped, on the same scans and map."""
    path = datasets_root() / "intel_lab_raw" / "intel_raw_scans_odometry.npz"
    cfg = SlamConfig(
        n_particles=100,
        match_max_range_m=30.0,
        grid=GridConfig(cell_m=0.05),
        match=MatchConfig(shifts_xy=9, shifts_yaw=9),
    )
    stream, _ = open_log(path)
    scans = list(itertools.islice(stream, 200 + n_vector))
    *_, (state, _) = run(scans[:200], cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    cases = []
    for scan in scans[200:]:
        points = match_points(scan, cfg)
        poses = predict(state.particles, scan.odom_increment, MotionNoise(), rng)
        cases.append((poses, points))
    grid = state.grid
    beams = [p.shape[0] for _, p in cases]

    t0 = time.perf_counter()
    fields = []
    for poses, points in cases:
        win = match_window(poses, points, grid.cell_m, grid.origin_xy_m, cfg.match)
        fields.append(likelihood_field(grid, cfg.match, win))
    field_s = (time.perf_counter() - t0) / len(cases)

    t0, c0 = time.perf_counter(), time.process_time()
    results = [
        correlate(poses, points, lf, cfg.match)
        for (poses, points), lf in zip(cases, fields, strict=True)
    ]
    vec_s = (time.perf_counter() - t0) / len(cases)
    vec_cpu = (time.process_time() - c0) / len(cases)

    t0, c0 = time.perf_counter(), time.process_time()
    for (poses, points), lf, res in zip(
        cases[:n_loop], fields[:n_loop], results[:n_loop], strict=True
    ):
        scores = loop_correlate(poses, points, lf, cfg.match)
        if not np.array_equal(scores, res.scores):
            raise AssertionError("loop and vectorised correlation disagree")
    loop_s = (time.perf_counter() - t0) / n_loop
    loop_cpu = (time.process_time() - c0) / n_loop
    return {
        "particles": 100,
        "window": "9x9x9",
        "cell_m": 0.05,
        "beams_per_scan_median": float(np.median(beams)),
        "beams_per_scan_max": int(max(beams)),
        "likelihood_field_ms": 1e3 * field_s,
        "vectorised_scans_per_s": 1.0 / vec_s,
        "loop_scans_per_s": 1.0 / loop_s,
        "speedup": loop_s / vec_s,
        "vectorised_cpu_ms": 1e3 * vec_cpu,
        "loop_cpu_ms": 1e3 * loop_cpu,
        "speedup_cpu": loop_cpu / vec_cpu,
        "scans_timed_vectorised": len(cases),
        "scans_timed_loop": n_loop,
    }


def _record_lengths(store_dir: Path) -> np.ndarray:
    """Bytes of each record, from ``steps.idx`` (24-byte entries: offset u64, length u64, crc)."""
    raw = np.fromfile(
        store_dir / "steps.idx",
        dtype=np.dtype([("off", "<u8"), ("len", "<u8"), ("crc", "<u4"), ("pad", "<u4")]),
    )
    return raw["len"].astype(np.float64)


def bench_storage(run_dir: Path, samples: int = 40) -> dict[str, Any]:
    """Disk bytes per step, a projection to 10,000 steps of a 1000×1000 grid, rebuild times.

    Projection: (mean bytes of a step without snapshot) × 10,000 + (snapshot bytes per cell,
    from this run's snapshots) × 10⁶ cells × 10,000 / snapshot_every.
    """
    with RunStore.open(run_dir / "store") as store:
        n = len(store)
        size = store.disk_bytes()
        every = int(store.meta["snapshot_every"])
        lengths = _record_lengths(run_dir / "store")[:n]
        has_snap = np.array(["grid_snapshot" in store.read(k) for k in range(n)])
        cells = np.array([np.prod(store.read(k)["grid_shape"]) for k in range(n)], dtype=np.float64)
        rng = np.random.default_rng(0)
        ks = rng.choice(n, size=min(samples, n), replace=False)
        times = []
        for k in ks:
            t0 = time.perf_counter()
            grid_at(store, int(k))
            times.append(time.perf_counter() - t0)
    delta_mean = float(lengths[~has_snap].mean())
    snap_per_cell = float(np.mean((lengths[has_snap] - delta_mean) / cells[has_snap]))
    projected = delta_mean * 10_000 + snap_per_cell * 1e6 * 10_000 / every
    return {
        "steps": n,
        "store_mb": size / 1e6,
        "bytes_per_step": size / n,
        "delta_record_bytes_mean": delta_mean,
        "snapshot_bytes_per_cell": snap_per_cell,
        "snapshots": int(has_snap.sum()),
        "largest_grid_cells": int(cells.max()),
        "projected_mb_10000_steps_1e6_cells": projected / 1e6,
        "grid_at_ms_median": 1e3 * float(np.median(times)),
        "grid_at_ms_max": 1e3 * float(np.max(times)),
    }


def log_path(name: str) -> Path:
    """``intel_raw`` or the name of a CARMEN corrected log."""
    if name == "intel_raw":
        return datasets_root() / "intel_lab_raw" / "intel_raw_scans_odometry.npz"
    return datasets_root() / "carmen_2d_laser" / f"{name}-corrected.log.gz"


def task_of(name: str, seed: int, out_dir: Path, particles: int | None) -> TrialTask:
    """One whole-log run as a sweep trial: Intel raw as is, a CARMEN log with
    :data:`CARMEN_NOISE` (``vizloc slam`` with the same configuration makes the same folder)."""
    noise = None if name == "intel_raw" else (CARMEN_NOISE.sigma_xy_m, CARMEN_NOISE.sigma_yaw_rad)
    case = Case(name, "slam", log=log_path(name), odometry_noise=noise)
    base = {} if particles is None else {"n_particles": particles}
    return TrialTask(f"{name}-seed{seed}", case, base, {}, seed, str(out_dir))


def run_tasks(tasks: Iterable[TrialTask], jobs: int = 1, keep: bool = True) -> list[dict[str, Any]]:
    """The metrics of ``tasks`` run through the sweep engine, ``jobs`` at a time (Ray); a
    failed trial stops the bench with its error. ``keep`` false: each run folder is removed
    once its metrics are in (the spread's runs, to bound the disk)."""
    folders: dict[str, str] = {}

    def noted() -> Iterator[TrialTask]:  # taken lazily by the engine
        for task in tasks:
            folders[task.id] = task.folder
            yield task

    def done(result: dict[str, Any]) -> None:
        if not keep:
            shutil.rmtree(folders[result["id"]], ignore_errors=True)

    results = run_trials(noted(), max_parallel=jobs, on_result=done)
    for r in results:
        if r["status"] != "ok":
            raise SystemExit(f"bench/slam.py: trial {r['id']} failed: {r['error']}")
    return [r["metrics"] for r in results]


def run_one(name: str, seed: int, out_dir: Path, particles: int | None) -> dict[str, Any]:
    """One whole-log run (a timed one: nothing else runs beside it)."""
    return run_tasks([task_of(name, seed, out_dir, particles)])[0]


def seed_spread(seeds: list[int], runs: dict[int, dict[str, Any] | None]) -> dict[str, Any]:
    """ATE (and worst map agreement, when known) over the seeds that ran (None: skipped)."""
    done = {s: m for s, m in runs.items() if m is not None}
    ate = {s: float(done[s]["ate_rmse_m"]) for s in seeds if s in done}
    out: dict[str, Any] = {
        "seeds_run": list(ate),
        "seeds_skipped": [s for s in seeds if s not in ate],
        "ate_by_seed": ate,
        "ate_mean_m": float(np.mean(list(ate.values()))),
        "ate_worst_m": float(np.max(list(ate.values()))),
    }
    if all("map_agreement" in m for m in done.values()):
        out["map_agreement_worst"] = float(min(m["map_agreement"] for m in done.values()))
    return out


def bench_spread(
    first: dict[str, dict[str, Any]],
    seeds: list[int],
    tmp: Path,
    particles: int | None,
    budget_s: float,
    jobs: int,
) -> dict[str, dict[str, Any]]:
    """Every log of ``first`` (its ``seeds[0]`` metrics) over the other seeds, ``jobs`` runs at
    a time through the sweep engine; runs not started within ``budget_s`` are skipped."""
    deadline = time.time() + budget_s
    order = [(name, s) for s in seeds[1:] for name in first]

    def within_budget() -> Iterator[TrialTask]:  # taken as a slot frees
        for name, s in order:
            if time.time() >= deadline:
                return
            yield task_of(name, s, tmp / f"spread-{name}-seed{s}", particles)

    metrics = run_tasks(within_budget(), jobs, keep=False)
    results: dict[tuple[str, int], dict[str, Any] | None] = dict.fromkeys(order)
    results.update(zip(order, metrics, strict=False))  # the first len(metrics) ran
    out = {}
    for name, m in first.items():
        runs: dict[int, dict[str, Any] | None] = {seeds[0]: m}
        runs.update({s: results[(name, s)] for s in seeds[1:]})
        out[name] = seed_spread(seeds, runs)
    return out


def bench_intel(tmp: Path, particles: int | None, seed: int) -> dict[str, Any]:
    """The whole Intel raw log with the default configuration (or ``particles``)."""
    m = run_one("intel_raw", seed, tmp / "intel_raw", particles)
    out = {
        k: m[k]
        for k in (
            "scans",
            "seconds",
            "cpu_seconds",
            "scans_per_s",
            "truth_scans",
            "ate_rmse_m",
            "ate_rmse_online_m",
            "loop_closures",
            "ate_rmse_dead_reckoning_m",
            "particles",
        )
    }
    out["storage"] = bench_storage(tmp / "intel_raw")
    return out


def bench_carmen(tmp: Path, logs: list[str], seed: int) -> dict[str, Any]:
    """CARMEN corrected logs with Gaussian odometry noise (σ_xy 0.03 m, σ_yaw 0.01 rad per scan)."""
    out: dict[str, Any] = {}
    ran = run_tasks([task_of(name, seed, tmp / name, None) for name in logs])  # one at a time
    for name, m in zip(logs, ran, strict=True):
        keys = (
            "scans",
            "seconds",
            "ate_rmse_m",
            "ate_rmse_online_m",
            "loop_closures",
            "ate_rmse_dead_reckoning_m",
            "map_agreement",
            "map_coverage",
            "map_occupied_recall",
        )
        out[name] = {k: m[k] for k in keys}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--part", choices=("all", "corr", "intel", "carmen"), default="all")
    ap.add_argument(
        "--particles", type=int, help="particles for the Intel run (default: SlamConfig)"
    )
    ap.add_argument(
        "--logs", default="intel,aces,freiburg-079", help="CARMEN logs (comma separated)"
    )
    ap.add_argument(
        "--seeds",
        default="0,1,2,3,4",
        help="seeds of the spread, the first one timed (comma separated)",
    )
    ap.add_argument(
        "--spread-budget-s",
        type=float,
        default=3600.0,
        help="wall-clock budget of the seeds after the first (default 3600)",
    )
    ap.add_argument(
        "--jobs", type=int, default=1, help="spread runs at a time (Ray workers, default 1)"
    )
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument(
        "--readme", help="with --part all: put the table between this file's slam markers"
    )
    ap.add_argument(
        "--table-from",
        metavar="JSON",
        help="run nothing: write the README table (--readme) from a --json file of an earlier run",
    )
    args = ap.parse_args(argv)
    if args.table_from:
        if not args.readme:
            ap.error("--table-from needs --readme")
        from vizloc.route.evaluate import replace_between_markers

        saved = json.loads(Path(args.table_from).read_text(encoding="utf-8"))
        replace_between_markers(
            Path(args.readme), readme_table(saved), "<!-- slam:start -->", "<!-- slam:end -->"
        )
        return 0
    try:
        seeds = [int(v) for v in args.seeds.split(",") if v.strip()]
    except ValueError:
        ap.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        ap.error(f"--seeds: expected distinct integers ≥ 0, got {args.seeds!r}")
    results: dict[str, Any] = {"seeds": seeds}
    if args.part != "corr":
        start_ray(None, max(1, args.jobs))  # one local Ray for every run; timed runs go alone
    with tempfile.TemporaryDirectory(prefix="vizloc-bench-slam-") as tmp_name:
        tmp = Path(tmp_name)
        if args.part in ("all", "corr"):
            results["correlation"] = c = bench_correlation()
            print(
                f"correlation 100 particles x 9x9x9 x {c['beams_per_scan_median']:.0f} beams: "
                f"vectorised {c['vectorised_scans_per_s']:.1f} scans/s, loop {c['loop_scans_per_s']:.2f} scans/s, "
                f"speedup {c['speedup']:.1f}x wall, {c['speedup_cpu']:.1f}x CPU "
                f"({c['vectorised_cpu_ms']:.1f} vs {c['loop_cpu_ms']:.0f} ms CPU a scan); "
                f"likelihood field {c['likelihood_field_ms']:.1f} ms a scan (not in either)",
                flush=True,
            )
        if args.part in ("all", "intel"):
            results["intel_raw"] = r = bench_intel(tmp, args.particles, seeds[0])
            s = r["storage"]
            print(
                f"intel raw {r['scans']} scans, {r['particles']} particles: {r['seconds']:.1f} s wall, "
                f"{r['cpu_seconds']:.1f} s CPU "
                f"({r['scans_per_s']:.1f} scans/s); ATE at {r['truth_scans']} matched scans: "
                f"SLAM {r['ate_rmse_m']:.3f} m, dead reckoning {r['ate_rmse_dead_reckoning_m']:.2f} m",
                flush=True,
            )
            print(
                f"  store {s['store_mb']:.1f} MB ({s['bytes_per_step'] / 1e3:.1f} kB/step, grid up to "
                f"{s['largest_grid_cells'] / 1e6:.2f} Mcells); projected 10,000 steps of a 1000x1000 grid: "
                f"{s['projected_mb_10000_steps_1e6_cells']:.0f} MB; grid_at median {s['grid_at_ms_median']:.1f} ms, "
                f"max {s['grid_at_ms_max']:.1f} ms",
                flush=True,
            )
        if args.part in ("all", "carmen"):
            logs = [s for s in args.logs.split(",") if s]
            results["carmen"] = cm = bench_carmen(tmp, logs, seeds[0])
            for name, r in cm.items():
                print(
                    f"carmen {name} ({r['scans']} scans, noise 0.03 m / 0.01 rad per scan): ATE SLAM "
                    f"{r['ate_rmse_m']:.3f} m, dead reckoning {r['ate_rmse_dead_reckoning_m']:.2f} m; "
                    f"map agreement {100 * r['map_agreement']:.1f} % of {100 * r['map_coverage']:.0f} % "
                    f"co-known cells, occupied recall {100 * r['map_occupied_recall']:.1f} %; {r['seconds']:.0f} s",
                    flush=True,
                )
        first: dict[str, dict[str, Any]] = dict(results.get("carmen", {}))
        if "intel_raw" in results:
            first = {"intel_raw": results["intel_raw"], **first}
        if len(seeds) > 1 and first:
            spread = bench_spread(
                first, seeds, tmp, args.particles, args.spread_budget_s, args.jobs
            )
            for name, sp in spread.items():
                first[name]["spread"] = sp
                print(f"{name}: {spread_text(sp)}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1), encoding="utf-8")
    if args.readme:
        from vizloc.route.evaluate import replace_between_markers

        replace_between_markers(
            Path(args.readme), readme_table(results), "<!-- slam:start -->", "<!-- slam:end -->"
        )
    return 0


def spread_text(sp: dict[str, Any]) -> str:
    """One line: the ATE of every seed run, mean and worst, the seeds skipped."""
    each = ", ".join(f"{s}: {a:.3f}" for s, a in sp["ate_by_seed"].items())
    out = f"seeds {each} m; mean {sp['ate_mean_m']:.3f} m, worst {sp['ate_worst_m']:.3f} m"
    if "map_agreement_worst" in sp:
        out += f"; worst map agreement {100 * sp['map_agreement_worst']:.1f} %"
    if sp["seeds_skipped"]:
        out += f" (skipped, budget spent: {sp['seeds_skipped']})"
    return out


def _seeds_label(seeds: list[int]) -> str:
    return (
        f"{seeds[0]}–{seeds[-1]}"
        if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1))
        else ", ".join(str(s) for s in seeds)
    )


def readme_table(results: dict[str, Any]) -> str:
    """The SLAM accuracy and speed figures of one bench run as Markdown."""
    seeds = results.get("seeds", [0])
    rows = [
        f"| log | scans | PF-SLAM ATE RMSE, seed {seeds[0]} (online estimates; loop closures) "
        "| ATE mean / worst (seeds), runs ≤ goal "
        f"| dead-reckoning ATE RMSE, seed {seeds[0]} | map agreement (co-known cells), seed "
        f"{seeds[0]} / worst |",
        "|---|---:|---:|---:|---:|---:|",
    ]

    def spread_cells(r: dict[str, Any], goal: float) -> tuple[str, str]:
        sp = r.get("spread")
        if sp is None:
            return "–", "–"
        ates = list(sp["ate_by_seed"].values())
        ok = sum(a <= goal for a in ates)
        ate = (
            f"{sp['ate_mean_m']:.3f} / {sp['ate_worst_m']:.3f} m ({_seeds_label(sp['seeds_run'])}), "
            f"{ok} of {len(ates)} ≤ {goal} m"
        )
        agree = f"{100 * sp['map_agreement_worst']:.1f} %" if "map_agreement_worst" in sp else "–"
        return ate, agree

    def seed0(r: dict[str, Any]) -> str:
        if "ate_rmse_online_m" not in r:  # results saved before loop closure
            return f"{r['ate_rmse_m']:.3f} m"
        return f"{r['ate_rmse_m']:.3f} m ({r['ate_rmse_online_m']:.3f} m; {r['loop_closures']})"

    if "intel_raw" in results:
        r = results["intel_raw"]
        ate, _ = spread_cells(r, 0.25)
        rows.append(
            f"| Intel raw odometry (at {r['truth_scans']} matched scans) | {r['scans']} | {seed0(r)} | "
            f"{ate} | {r['ate_rmse_dead_reckoning_m']:.2f} m | – |"
        )
    for name, r in results.get("carmen", {}).items():
        ate, agree = spread_cells(r, 0.3)
        rows.append(
            f"| CARMEN {name}, odometry noise σ 0.03 m / 0.01 rad | {r['scans']} | {seed0(r)} | "
            f"{ate} | {r['ate_rmse_dead_reckoning_m']:.2f} m | {100 * r['map_agreement']:.1f} % / {agree} |"
        )
    out = (
        f"Produced by `python bench/slam.py --readme README.md` (seed {seeds[0]} timed; the "
        "spread is over the seeds named, each seed drawing both the filter's noise and the "
        "CARMEN odometry noise).\n\n" + "\n".join(rows) + "\n"
    )
    if "correlation" in results:
        c = results["correlation"]
        out += (
            f"\nScan correlation, 100 particles × 9×9×9 window × {c['beams_per_scan_median']:.0f} beams: "
            f"vectorised {c['vectorised_scans_per_s']:.1f} scans/s vs a per-particle, per-shift loop "
            f"{c['loop_scans_per_s']:.2f} scans/s — **{c['speedup']:.0f}×** in the same run "
            f"({c['speedup_cpu']:.0f}× in CPU time).\n"
        )
    if "intel_raw" in results:
        r = results["intel_raw"]
        out += (
            f"Whole Intel raw log: {r['seconds']:.0f} s wall ({r['scans_per_s']:.1f} scans/s), "
            f"{r['cpu_seconds']:.0f} s CPU.\n"
        )
    return out


if __name__ == "__main__":
    sys.exit(main())
