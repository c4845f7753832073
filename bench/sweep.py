"""Sweep throughput on this machine: Ray with 1 and 2 workers, and a plain process pool.

    .venv/bin/python bench/sweep.py                     # 40 short visual trials
    .venv/bin/python bench/sweep.py --readme README.md  # and the table into README.md

The same 40 trials (a generated 120-place route, 20 parameter sets × 2 seeds, 300 particles)
run three times from scratch in one bench run: through ``run_sweep`` on a local Ray with one
worker and with two, and through ``concurrent.futures.ProcessPoolExecutor`` with two processes
calling the same trial function (:func:`vizloc.sweep.trial.run_trial`), started as Ray starts
its workers (fresh processes, ``OMP_NUM_THREADS=1`` for a 1-CPU task). The map is built
before any timing. Ray's start (``ray.init``, its workers' first import) is timed apart from the
sweep; the pool's timing includes starting its processes. It prints the throughput ratio of two
Ray workers to one, Ray's overhead against the pool (with and without Ray's start), the
driver's resident memory after the first and the last quarter of the two-worker sweep's
trials (flat when results are streamed to the results file, not kept), and the load average,
since the ratios need an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from readme_table import emit

from vizloc.sweep.engine import run_sweep, start_ray, sweep_tasks
from vizloc.sweep.spec import load_spec
from vizloc.sweep.trial import ensure_map, run_trial


def places(root: Path, n: int = 120) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    ref, query = root / "ref", root / "query"
    ref.mkdir()
    query.mkdir()
    for i in range(n):
        img = cv2.resize(rng.random((8, 12)).astype(np.float32), (96, 64))
        g = np.clip(img * 220 + 20, 0, 255)
        cv2.imwrite(str(ref / f"f{i:04d}.png"), g.astype(np.uint8))
        noisy = np.clip(g * 0.75 + rng.normal(0, 10, g.shape), 0, 255)
        cv2.imwrite(str(query / f"f{i:04d}.png"), noisy.astype(np.uint8))
    return ref, query


def write_spec(root: Path, ref: Path, query: Path, trials: int) -> Path:
    sets = trials // 2
    lambdas = ", ".join(f"{0.2 + 0.05 * i:.2f}" for i in range(sets))
    spec = root / "sweep.toml"
    spec.write_text(
        f'seeds = [0, 1]\n[[case]]\nname = "route"\nmap_source = "{ref}"\n'
        f'map = {{ spacing_m = 2.0, keyframe_spacing_m = 2.0 }}\nquery = "{query}"\n'
        'truth = "index"\ntolerance = 2\n[base]\n"filter.n_particles" = 300\n'
        f'[grid]\n"filter.likelihood_lambda" = [{lambdas}]\n'
    )
    return spec


def rss_mb() -> float:
    """The driver's resident memory now (MB)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * resource.getpagesize() / 2**20


def sampler(marks: list[float]) -> Callable[[dict[str, Any]], None]:
    """A sweep's ``on_result`` that notes the driver's memory after each trial."""
    return lambda _result: marks.append(rss_mb())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--readme", help="put the table between this file's bench-sweep markers")
    args = ap.parse_args()
    import ray

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="vizloc-bench-sweep-") as tmp_name:
        root = Path(tmp_name)
        ref, query = places(root)
        spec = load_spec(write_spec(root, ref, query, args.trials))
        n = len(spec.trials())
        times, starts, rss = {}, {}, {}
        for workers in (1, 2):
            out = root / f"ray{workers}"
            ensure_map(spec.cases[0], out)  # the map is not part of the timing
            t = time.perf_counter()
            start_ray(None, workers)
            ray.get([ray.remote(num_cpus=1)(_warm).remote() for _ in range(workers)])
            starts[workers] = time.perf_counter() - t
            marks: list[float] = []
            t = time.perf_counter()
            run_sweep(spec, out, max_parallel=workers, progress=False, on_result=sampler(marks))
            times[workers] = time.perf_counter() - t
            rss[workers] = (marks[n // 4 - 1], marks[-1])
            ray.shutdown()
        out = root / "pool"
        tasks = sweep_tasks(spec, out, spec.trials())  # builds the map, untimed
        # the pool's workers as Ray's: fresh processes with one OpenMP thread per 1-CPU task
        # (Ray sets OMP_NUM_THREADS; forked workers would inherit the driver's threads)
        os.environ["OMP_NUM_THREADS"] = "1"
        t = time.perf_counter()
        spawn = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(2, mp_context=spawn) as pool:
            results = list(pool.map(run_trial, tasks))
        times["pool"] = time.perf_counter() - t
        assert all(r["status"] == "ok" for r in results), [r["error"] for r in results]
    load_after = os.getloadavg()
    scale = times[1] / times[2]
    overhead = times[2] / times["pool"] - 1
    overhead_start = (times[2] + starts[2]) / times["pool"] - 1
    loads = f"{load_before[0]:.2f} before, {load_after[0]:.2f} after"
    lines = [
        "Produced by `python bench/sweep.py --readme README.md` (one run on this project's "
        f"2-core machine; load average {loads}: the ratios need it idle).",
        "",
        "| measure | value | goal |",
        "|---|---|---|",
        f"| {n} trials, Ray with 1 / 2 workers | {times[1]:.1f} / {times[2]:.1f} s: "
        f"**{scale:.2f}×** | ≥ 1.7× |",
        f"| the same with a 2-process `ProcessPoolExecutor` | {times['pool']:.1f} s: Ray "
        f"**{100 * overhead:+.1f} %** ({100 * overhead_start:+.1f} % with Ray's "
        f"{starts[2]:.1f} s start) | ≤ +10 % |",
        f"| the driver's resident memory after {n // 4} / {n} trials (1 worker; 2 workers) | "
        f"{rss[1][0]:.0f} / {rss[1][1]:.0f} MB; {rss[2][0]:.0f} / {rss[2][1]:.0f} MB | flat |",
    ]
    emit(lines, args.readme, "bench-sweep")


def _warm() -> None:
    """A Ray worker's first task: imports vizloc's trial code, as a trial would."""
    import vizloc.sweep.trial  # noqa: F401


if __name__ == "__main__":
    main()
