"""Forking a long run near its end against computing it there again.

    .venv/bin/python bench/fork.py                      # a 10,000-step visual run, forked at 9,000
    .venv/bin/python bench/fork.py --readme docs/performance.md

A fork at step k needs its parent's exact state after step k. The run driver keeps thinned
checkpoints in the store (``store/checkpoints/``), so the fork starts from the nearest one and
recomputes at most the steps since it (each checked against the stored step). The bench times,
in one run on this machine: the parent's steps ``0 … k`` as computed (what a fork without
checkpoints would recompute), and a fork at k from the request to its first new step. The query
is 10,000 frames of 64×48 generated places (the map holds 2,000 places; the query passes them
five times), 1,000 particles.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from readme_table import emit

from vizloc.route.engine import LocalizeConfig
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.run import VisualRun
from vizloc.run.driver import CheckpointPolicy, drive
from vizloc.run.folder import STORE_DIR, run_in_folder
from vizloc.run.fork import start_fork
from vizloc.run.store import RunStore


def places(n: int, rng: np.random.Generator, w: int = 64, h: int = 48) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        img = cv2.resize(rng.random((h // 8, w // 8)).astype(np.float32), (w, h))
        for _ in range(4):
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.circle(img, c, int(rng.integers(2, 8)), float(rng.random()), -1)
        out.append(np.clip(img * 220 + 20, 0, 255).astype(np.uint8))
    return out


def write(folder: Path, images: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / f"f{i:05d}.png"), im)
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--places", type=int, default=2_000)
    ap.add_argument("--at", type=int, default=9_000, help="the step to fork at")
    ap.add_argument("--readme", help="put the table between this file's bench-fork markers")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="vizloc-bench-fork-") as tmp_name:
        tmp = Path(tmp_name)
        world = places(args.places, rng)
        ref = write(tmp / "ref", world)
        noisy = [
            np.clip(world[i % args.places] * 0.8 + rng.normal(0, 8, world[0].shape), 0, 255)
            for i in range(args.steps)
        ]
        query = write(tmp / "query", [q.astype(np.uint8) for q in noisy])
        build_map(ref, tmp / "map", MapBuildConfig(spacing_m=1.0, keyframe_spacing_m=1.0))
        cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=1000))
        parent = VisualRun(tmp / "map", query, cfg, seed=0)
        marks: list[float] = []
        began = time.perf_counter()
        run_in_folder(
            parent,
            tmp / "parent",
            CheckpointPolicy(),
            lambda rec: marks.append(time.perf_counter()),
        )
        to_k = marks[args.at] - began
        whole = marks[-1] - began
        hist = sorted((tmp / "parent" / STORE_DIR / "checkpoints").glob("*.bin"))
        hist_mb = sum(f.stat().st_size for f in hist) / 1e6
        t0 = time.perf_counter()
        with RunStore.open(tmp / "parent" / STORE_DIR) as store:
            child, fstore, start = start_fork(store, args.at, {}, tmp / "fork-store")
            first: list[float] = []
            stop = iter(range(2))
            with fstore:
                drive(child, fstore, start, CheckpointPolicy(), gate=lambda: next(stop, 1) == 0,
                      on_step=lambda rec: first.append(time.perf_counter()))  # fmt: skip
        fork_s = first[0] - t0
    lines = [
        "Produced by `python bench/fork.py --readme docs/performance.md` (one run on this "
        "project's 2-core machine).",
        "",
        "| measure | value |",
        "|---|---|",
        f"| the parent: {args.steps:,} steps, 1,000 particles, {args.places:,} key frames | {whole:.1f} s |",
        f"| its steps 0 … {args.at:,} as computed (what a fork without checkpoints recomputes) | {to_k:.1f} s |",
        f"| a fork at step {args.at:,}: request to its first new step | {fork_s:.2f} s = **{fork_s / to_k:.3f}** of that |",
        f"| checkpoints the parent's store kept | {len(hist)} ({hist_mb:.1f} MB) |",
    ]
    emit(lines, args.readme, "bench-fork")


if __name__ == "__main__":
    main()
