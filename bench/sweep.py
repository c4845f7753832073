"""Sweep throughput on this machine: Ray with 1 and 2 workers, and a plain process pool.

    .venv/bin/python bench/sweep.py                     # 40 short visual trials
    .venv/bin/python bench/sweep.py --readme docs/performance.md

The same 40 trials (a generated 120-place route, 20 parameter sets × 2 seeds, 300 particles)
run three times from scratch in one bench run: through ``run_sweep`` on a local Ray with one
worker and with two, and through ``concurrent.futures.ProcessPoolExecutor`` with two processes
calling the same trial function. It prints the throughput ratio of two Ray workers to one, Ray's
overhead against the pool, and the driver's peak RSS after each (flat in the number of trials
when results are streamed to the results file as they come).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from readme_table import emit

from vizloc.sweep.engine import run_sweep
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
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--readme", help="put the table between this file's bench-sweep markers")
    args = ap.parse_args()
    import ray

    with tempfile.TemporaryDirectory(prefix="vizloc-bench-sweep-") as tmp_name:
        root = Path(tmp_name)
        ref, query = places(root)
        spec = load_spec(write_spec(root, ref, query, args.trials))
        ensure_map(spec.cases[0], root / "warm")  # decoders and caches warm before timing
        times, rss = {}, {}
        for workers in (1, 2):
            out = root / f"ray{workers}"
            ensure_map(spec.cases[0], out)
            t = time.perf_counter()
            run_sweep(spec, out, max_parallel=workers, progress=False)
            times[f"ray{workers}"] = time.perf_counter() - t
            rss[f"ray{workers}"] = rss_mb()
            ray.shutdown()
        out = root / "pool"
        ensure_map(spec.cases[0], out)
        t = time.perf_counter()
        with concurrent.futures.ProcessPoolExecutor(2) as pool:
            futures = [
                pool.submit(run_trial, tr.id, tr.case, spec.base, tr.params, tr.seed, str(out))
                for tr in spec.trials()
            ]
            results = [f.result() for f in futures]
        times["pool"] = time.perf_counter() - t
        assert all(r["status"] == "ok" for r in results)
    n = len(spec.trials())
    scale = times["ray1"] / times["ray2"]
    overhead = times["ray2"] / times["pool"] - 1
    lines = [
        "Produced by `python bench/sweep.py --readme docs/performance.md` (one run on this "
        "project's 2-core machine; Ray started inside the timing).",
        "",
        "| measure | value | goal |",
        "|---|---|---|",
        f"| {n} trials, Ray with 1 / 2 workers | {times['ray1']:.1f} / {times['ray2']:.1f} s: **{scale:.2f}×** | ≥ 1.7× |",
        f"| the same with a 2-process `ProcessPoolExecutor` | {times['pool']:.1f} s: Ray **{100 * overhead:+.1f} %** | ≤ +10 % |",
        f"| the driver's peak RSS after 1 / 2 Ray sweeps | {rss['ray1']:.0f} / {rss['ray2']:.0f} MB | flat |",
    ]
    emit(lines, args.readme, "bench-sweep")


if __name__ == "__main__":
    main()
