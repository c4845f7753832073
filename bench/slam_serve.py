"""PF-SLAM runs in the dashboard: job speed and scrubbing latency on a real uvicorn server.

    python bench/slam_serve.py [--log carmen_2d_laser/intel-corrected.log.gz] [--particles 30]
                               [--samples 200] [--seed 0] [--readme docs/performance.md]

Uploads a CARMEN log from ``$VIZLOC_DATASETS`` to a loopback server (viser off), runs PF-SLAM
as a background job to the end, then fetches ``/steps/{k}/grid.png`` (the grid rebuilt from a
snapshot + deltas; whole, and cropped to the known cells), ``/steps/{k}`` (JSON with particles) and ``/steps/{k}/scan`` at random
steps k (each step once: the first fetch of a step rebuilds and encodes it), then the same
``grid.png`` again (the kept bytes, :mod:`app.image_cache`): p50 / p95 / p99 latencies in ms,
the in-process parts (``grid_at``, the look-up image, the PNG encoding as served and as OpenCV's
default level 1), and the job's scans/s against :func:`vizloc.slam.run_slam.run_slam` on the
same log in the same process. ``--readme`` puts the table between the ``bench-slam-serve``
markers.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

from app.settings import Settings
from app.testing import LiveServer
from vizloc.io.datasets import datasets_root
from vizloc.route.evaluate import replace_between_markers
from vizloc.run.folder import STORE_DIR
from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.replay import grid_at, grid_image, grid_png
from vizloc.slam.run_slam import run_slam

MARK_START = "<!-- bench-slam-serve:start -->"
MARK_END = "<!-- bench-slam-serve:end -->"
AGAIN = 50  # steps fetched a second time, the last shown first


def _percentiles(ms: list[float], bold_p95: bool = False) -> str:
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    mid = f"**{p95:.1f}**" if bold_p95 else f"{p95:.1f}"
    return f"{p50:.1f} / {mid} / {p99:.1f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default="carmen_2d_laser/intel-corrected.log.gz")
    ap.add_argument("--particles", type=int, default=30)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--readme", type=Path, default=None, help="write the table into this README")
    args = ap.parse_args()
    log = datasets_root() / args.log
    with tempfile.TemporaryDirectory(prefix="bench-slam-serve-") as tmp:
        t0 = time.perf_counter()
        direct = run_slam(log, Path(tmp) / "direct", SlamConfig(n_particles=args.particles))
        direct_s = time.perf_counter() - t0
        settings = Settings(data_dir=Path(tmp) / "data", viser=False)
        with LiveServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=120) as api:
            t0 = time.perf_counter()
            r = api.post(f"/api/sources?filename={log.name}", content=log.read_bytes())
            r.raise_for_status()
            upload_s = time.perf_counter() - t0
            src = r.json()
            body = {"kind": "slam", "source_id": src["id"], "n_particles": args.particles}
            t0 = time.perf_counter()
            run = api.post("/api/runs", json=body).json()
            while (run := api.get(f"/api/runs/{run['id']}").json())["status"] != "done":
                assert run["status"] in ("queued", "running"), run
                time.sleep(0.2)
            job_s = time.perf_counter() - t0
            n = run["steps"]
            rng = np.random.default_rng(args.seed)
            steps = rng.choice(n, size=min(args.samples, n), replace=False)  # each step once
            times: dict[str, list[float]] = {
                "grid.png": [],
                "grid.png?crop=1": [],
                "step JSON": [],
                "scan": [],
                "grid.png again": [],
            }
            shape = ""
            for k in steps:
                for name, path in (
                    ("grid.png", f"/steps/{k}/grid.png"),
                    ("grid.png?crop=1", f"/steps/{k}/grid.png?crop=1"),
                    ("step JSON", f"/steps/{k}"),
                    ("scan", f"/steps/{k}/scan"),
                ):
                    t = time.perf_counter()
                    resp = api.get(f"/api/runs/{run['id']}{path}")
                    times[name].append(1e3 * (time.perf_counter() - t))
                    resp.raise_for_status()
                    if name == "grid.png":
                        shape = resp.headers["X-Grid-Shape"]
            cache = srv.app.state.vizloc.images
            before = cache.stats()
            for k in steps[::-1][:AGAIN]:  # scrubbing back over the steps shown last
                t = time.perf_counter()
                api.get(f"/api/runs/{run['id']}/steps/{k}/grid.png").raise_for_status()
                times["grid.png again"].append(1e3 * (time.perf_counter() - t))
            after = cache.stats()
            again_hits = after["hits"] - before["hits"]
            # the same steps in-process: rebuild (grid_at), image (look-up), PNG encoding
            store = RunStore.open(Path(tmp) / "data" / "runs" / run["id"] / STORE_DIR)
            gcfg = GridConfig(**store.meta["config"]["grid"])
            parts: dict[str, list[float]] = {
                "grid_at": [],
                "grid_image": [],
                "PNG": [],
                "PNG default": [],
            }
            sizes: dict[str, list[int]] = {"PNG": [], "PNG default": []}
            for k in steps:
                t = time.perf_counter()
                grid = grid_at(store, int(k))
                t1 = time.perf_counter()
                img = grid_image(grid, gcfg)
                t2 = time.perf_counter()
                data = grid_png(img)
                t3 = time.perf_counter()
                _, old = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                t4 = time.perf_counter()
                parts["grid_at"].append(1e3 * (t1 - t))
                parts["grid_image"].append(1e3 * (t2 - t1))
                parts["PNG"].append(1e3 * (t3 - t2))
                parts["PNG default"].append(1e3 * (t4 - t3))
                sizes["PNG"].append(len(data))
                sizes["PNG default"].append(len(old))
            store.close()
    load = Path("/proc/loadavg").read_text().split()[0]
    job = (
        f"dashboard job {n / job_s:.1f} scans/s vs run_slam {direct['scans'] / direct_s:.1f} "
        f"scans/s = {direct_s / job_s:.2f}; ATE job {run['metrics']['ate_rmse_m']:.3f} m, "
        f"run_slam {direct['ate_rmse_m']:.3f} m"
    )
    print(f"log {args.log}: {n} scans, {args.particles} particles; final grid {shape} cells")
    print(f"upload + validation: {upload_s:.2f} s ({src['bytes'] / 1e6:.1f} MB)")
    print(job)
    for name, ms in times.items():
        print(f"{name} at {len(steps)} random steps (p50 / p95 / p99): {_percentiles(ms)}")
    for name, ms in parts.items():
        print(f"  in-process {name} (p50 / p95 / p99): {_percentiles(ms)}")
    kb = {name: np.median(v) / 1e3 for name, v in sizes.items()}
    table = (
        "Produced by `python bench/slam_serve.py --readme docs/performance.md` "
        f"({args.log}, {n} scans, {args.particles} particles, "
        f"a {shape.replace(',', ' × ')}-cell grid; a real uvicorn "
        f"server on loopback; {len(steps)} distinct random steps; load average {load} on the "
        "2 shared cores).\n\n"
        "| measure | p50 / p95 / p99 |\n|---|---|\n"
        f"| `grid.png` of a step fetched the first time (rebuild + image + PNG) | "
        f"{_percentiles(times['grid.png'], True)} |\n"
        f"| … one of the {len(times['grid.png again'])} steps shown last, again ({again_hits} "
        f"answered from the kept bytes; {after['items']} images, {after['bytes'] / 2**20:.0f} MiB "
        f"kept) | {_percentiles(times['grid.png again'])} |\n"
        f"| `grid.png?crop=1`, first time | {_percentiles(times['grid.png?crop=1'])} |\n"
        f"| … of which `grid_at` (snapshot + ≤ 49 deltas, in-process) | "
        f"{_percentiles(parts['grid_at'])} (goal ≤ 100 ms) |\n"
        f"| … of which the look-up image | {_percentiles(parts['grid_image'])} |\n"
        f"| … of which the PNG encoding (RLE deflate, no row filter; median {kb['PNG']:.0f} kB) | "
        f"{_percentiles(parts['PNG'])} |\n"
        f"| the PNG encoding before (OpenCV's level 1 with adaptive filters; {kb['PNG default']:.0f} kB) | "
        f"{_percentiles(parts['PNG default'])} |\n"
        f"| step JSON with particles / `scan` | {_percentiles(times['step JSON'])} · "
        f"{_percentiles(times['scan'])} |\n\n"
        f"The {job}.\n"
    )
    print(table)
    if args.readme is not None:
        replace_between_markers(args.readme, table, MARK_START, MARK_END)


if __name__ == "__main__":
    main()
