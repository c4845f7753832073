"""PF-SLAM benchmark: correlation speed, the whole Intel raw log, CARMEN logs, run storage.

    .venv/bin/python bench/slam.py                 # everything (about 10 minutes on 2 cores)
    .venv/bin/python bench/slam.py --part corr     # vectorised vs loop correlation only
    .venv/bin/python bench/slam.py --part intel    # the 2,726-scan Intel raw log
    .venv/bin/python bench/slam.py --part carmen   # intel, aces, freiburg-079 with odometry noise
    .venv/bin/python bench/slam.py --json out.json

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
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vizloc.datasets import datasets_root
from vizloc.slam.grid import GridConfig
from vizloc.slam.logs import open_log
from vizloc.slam.motion import MotionNoise, predict
from vizloc.slam.pf_slam import SlamConfig, _match_points, run
from vizloc.slam.replay import grid_at
from vizloc.slam.run_slam import OdometryNoise, run_slam
from vizloc.slam.scan_match import (
    LikelihoodField,
    MatchConfig,
    correlate,
    likelihood_field,
    match_window,
)
from vizloc.store import RunStore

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
    cfg = SlamConfig(n_particles=100, match_max_range_m=30.0, grid=GridConfig(cell_m=0.05))
    assert cfg.match.shifts_xy == 9 and cfg.match.shifts_yaw == 9
    stream, _ = open_log(path)
    scans = list(itertools.islice(stream, 200 + n_vector))
    *_, (state, _) = run(scans[:200], cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    cases = []
    for scan in scans[200:]:
        points = _match_points(scan, cfg)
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


def bench_intel(tmp: Path, particles: int | None) -> dict[str, Any]:
    """The whole Intel raw log with the default configuration (or ``particles``)."""
    cfg = SlamConfig() if particles is None else SlamConfig(n_particles=particles)
    path = datasets_root() / "intel_lab_raw" / "intel_raw_scans_odometry.npz"
    m = run_slam(path, tmp / "intel_raw", cfg, seed=0)
    out = {
        k: m[k]
        for k in (
            "scans",
            "seconds",
            "cpu_seconds",
            "scans_per_s",
            "truth_scans",
            "ate_rmse_m",
            "ate_rmse_dead_reckoning_m",
            "particles",
        )
    }
    out["storage"] = bench_storage(tmp / "intel_raw")
    return out


def bench_carmen(tmp: Path, logs: list[str]) -> dict[str, Any]:
    """CARMEN corrected logs with Gaussian odometry noise (σ_xy 0.03 m, σ_yaw 0.01 rad per scan)."""
    out: dict[str, Any] = {}
    for name in logs:
        path = datasets_root() / "carmen_2d_laser" / f"{name}-corrected.log.gz"
        m = run_slam(path, tmp / name, SlamConfig(), seed=0, odometry_noise=CARMEN_NOISE)
        keys = (
            "scans",
            "seconds",
            "ate_rmse_m",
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
    ap.add_argument("--json", help="also write the results to this file")
    ap.add_argument(
        "--readme", help="with --part all: put the table between the README's slam markers"
    )
    args = ap.parse_args(argv)
    results: dict[str, Any] = {}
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
            results["intel_raw"] = r = bench_intel(tmp, args.particles)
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
            results["carmen"] = cm = bench_carmen(tmp, [s for s in args.logs.split(",") if s])
            for name, r in cm.items():
                print(
                    f"carmen {name} ({r['scans']} scans, noise 0.03 m / 0.01 rad per scan): ATE SLAM "
                    f"{r['ate_rmse_m']:.3f} m, dead reckoning {r['ate_rmse_dead_reckoning_m']:.2f} m; "
                    f"map agreement {100 * r['map_agreement']:.1f} % of {100 * r['map_coverage']:.0f} % "
                    f"co-known cells, occupied recall {100 * r['map_occupied_recall']:.1f} %; {r['seconds']:.0f} s",
                    flush=True,
                )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1), encoding="utf-8")
    if args.readme:
        from vizloc.evaluate import replace_between_markers

        replace_between_markers(
            Path(args.readme), readme_table(results), "<!-- slam:start -->", "<!-- slam:end -->"
        )
    return 0


def readme_table(results: dict[str, Any]) -> str:
    """The SLAM accuracy and speed figures of one bench run as Markdown."""
    rows = [
        "| log | scans | PF-SLAM ATE RMSE | dead-reckoning ATE RMSE | map agreement (co-known cells) |",
        "|---|---:|---:|---:|---:|",
    ]
    if "intel_raw" in results:
        r = results["intel_raw"]
        rows.append(
            f"| Intel raw odometry (at {r['truth_scans']} matched scans) | {r['scans']} | {r['ate_rmse_m']:.3f} m | "
            f"{r['ate_rmse_dead_reckoning_m']:.2f} m | – |"
        )
    for name, r in results.get("carmen", {}).items():
        rows.append(
            f"| CARMEN {name}, odometry noise σ 0.03 m / 0.01 rad | {r['scans']} | {r['ate_rmse_m']:.3f} m | "
            f"{r['ate_rmse_dead_reckoning_m']:.2f} m | {100 * r['map_agreement']:.1f} % |"
        )
    out = (
        "Produced by `python bench/slam.py --readme README.md` (seed 0).\n\n"
        + "\n".join(rows)
        + "\n"
    )
    if "correlation" in results:
        c = results["correlation"]
        out += (
            f"\nScan correlation, 100 particles × 9×9×9 window × {c['beams_per_scan_median']:.0f} beams: "
            f"vectorised {c['vectorised_scans_per_s']:.1f} scans/s vs a per-particle, per-shift loop "
            f"{c['loop_scans_per_s']:.2f} scans/s — **{c['speedup']:.0f}×** in the same run.\n"
        )
    if "intel_raw" in results:
        r = results["intel_raw"]
        out += f"Whole Intel raw log: {r['seconds']:.0f} s wall ({r['scans_per_s']:.1f} scans/s).\n"
    return out


if __name__ == "__main__":
    sys.exit(main())
