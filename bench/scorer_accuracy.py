"""Single-frame place-recognition accuracy and speed of the vizloc scorers on real data.

For every query frame the best map frame is ``argmax_m K_m`` over all map frames; the query is
correct when that frame is within ±tol of the true one (ground truth: same frame index).
Peakedness of K(t) at the truth is reported as the z-score of the true frame's score among all
map frames, ``z = (K_true - mean K) / std K``, averaged over queries (median in brackets).

Pairs (read with cv2 straight from ``datasets_root()``):

* Gardens Point walking: day_left → day_right and day_right → night_right, 200 frames, tol ±2.
* Nordland trimmed: summer → winter, trimmed positions 1210–2209 (files images-12110 …
  images-22100; between the tunnel runs at 11920–12030 and 22280–22340), tol ±1.

Usage::

    .venv/bin/python bench/scorer_accuracy.py            # accuracy table, default + variants
    .venv/bin/python bench/scorer_accuracy.py --speed    # ms per query at M = 1k, 10k, 50k
    .venv/bin/python bench/scorer_accuracy.py --texture  # texture_score on dark/normal frames
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from vizloc.io.datasets import datasets_root
from vizloc.route.preprocess import TEXTURE_MIN, texture_score
from vizloc.route.scorers import (
    EdgeNccConfig,
    EdgeNccScorer,
    PatchSadConfig,
    PatchSadScorer,
    Scorer,
)

NORDLAND_START = 1210  # trimmed position of the first frame of the slice
NORDLAND_COUNT = 1000


@dataclass(frozen=True)
class Pair:
    """A map traversal and a query traversal with frame-index ground truth."""

    name: str
    refs: list[np.ndarray]
    queries: list[np.ndarray]
    tol_frames: int


def _read(paths: list[Path], flags: int = cv2.IMREAD_COLOR) -> list[np.ndarray]:
    images = []
    for path in paths:
        image = cv2.imread(str(path), flags)
        if image is None:
            raise SystemExit(f"{path}: cannot read image")
        images.append(image)
    return images


def gardens_point(root: Path, sub: str) -> list[np.ndarray]:
    """The 200 frames of one Gardens Point traversal, in index order."""
    paths = sorted((root / "gardens_point_walking" / sub).glob("Image*.jpg"))
    if len(paths) != 200:
        raise SystemExit(f"{root / 'gardens_point_walking' / sub}: expected 200 frames")
    return _read(paths)


def nordland(root: Path, season: str, start: int, count: int) -> list[np.ndarray]:
    """``count`` Nordland frames from trimmed position ``start`` (0-based), grey."""
    paths = sorted((root / "nordland_trimmed" / season).glob("images-*.png"))
    if len(paths) < start + count:
        raise SystemExit(f"{root / 'nordland_trimmed' / season}: too few frames")
    return _read(paths[start : start + count], cv2.IMREAD_GRAYSCALE)


def load_pairs(root: Path) -> list[Pair]:
    """The three benchmark pairs."""
    day_left = gardens_point(root, "day_left")
    day_right = gardens_point(root, "day_right")
    night_right = gardens_point(root, "night_right")
    summer = nordland(root, "summer", NORDLAND_START, NORDLAND_COUNT)
    winter = nordland(root, "winter", NORDLAND_START, NORDLAND_COUNT)
    return [
        Pair("GP day_left→day_right", day_left, day_right, 2),
        Pair("GP day_right→night_right", day_right, night_right, 2),
        Pair("Nordland summer→winter", summer, winter, 1),
    ]


def evaluate(scorer: Scorer, pair: Pair) -> tuple[float, float, float, float]:
    """(accuracy, mean z, median z, ms per query) of ``scorer`` on ``pair``."""
    refs = np.stack([scorer.describe(im) for im in pair.refs])
    queries = [scorer.describe(im) for im in pair.queries]
    t0 = time.perf_counter()
    k = np.stack([scorer.score(q, refs) for q in queries])  # (Q, M)
    ms = (time.perf_counter() - t0) * 1e3 / len(queries)
    truth = np.arange(len(queries))
    best = np.argmax(k, axis=1)
    acc = float(np.mean(np.abs(best - truth) <= pair.tol_frames))
    std = k.std(axis=1)
    z = (k[truth, truth] - k.mean(axis=1)) / np.where(std > 0, std, 1.0)
    return acc, float(z.mean()), float(np.median(z)), ms


def variants() -> list[tuple[str, Scorer]]:
    """Default scorers first, then a few descriptor sizes, shift ranges and edge densities."""
    e, p = EdgeNccConfig, PatchSadConfig
    return [
        ("edge-ncc default", EdgeNccScorer()),
        ("patch-sad default", PatchSadScorer()),
        ("edge-ncc 48x24 sx5", EdgeNccScorer(e(size_wh_px=(48, 24), shift_x_px=5))),
        (
            "edge-ncc 96x48 sx9 sy2",
            EdgeNccScorer(e((96, 48), edge_scale=4, shift_x_px=9, shift_y_px=2)),
        ),
        ("edge-ncc no shift", EdgeNccScorer(e(shift_x_px=0, shift_y_px=0))),
        ("edge-ncc canny q0.8", EdgeNccScorer(e(canny_quantile=0.8))),
        ("patch-sad 64x32 p8 sx8", PatchSadScorer(p((64, 32), patch_px=8, shift_x_px=8))),
        ("patch-sad 32x16 p4 sx3", PatchSadScorer(p((32, 16), patch_px=4, shift_x_px=3))),
        ("patch-sad no shift", PatchSadScorer(p(shift_x_px=0))),
    ]


def accuracy_table(root: Path, only_defaults: bool) -> None:
    """Print accuracy / z-score / ms per query for every scorer variant on every pair."""
    pairs = load_pairs(root)
    chosen = variants()
    if only_defaults:
        chosen = [v for v in chosen if v[0].endswith("default")]
    header = f"{'scorer':<22}" + "".join(f"| {p.name:<34}" for p in pairs)
    print(header)
    print(f"{'':<22}" + "| acc   z-mean (median)  ms/query  " * len(pairs))
    print("-" * len(header))
    for label, scorer in chosen:
        cells = []
        for pair in pairs:
            acc, z_mean, z_med, ms = evaluate(scorer, pair)
            cells.append(f"| {acc:5.3f} {z_mean:5.2f} ({z_med:5.2f})   {ms:6.2f}    ")
        print(f"{label:<22}" + "".join(cells), flush=True)


def _time_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(min, median) wall time of ``fn()`` over ``repeats`` calls in ms, after one warm-up.

    The minimum is the cost on an idle machine; the median shows what other load added.
    """
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.min(times) * 1e3), float(np.median(times) * 1e3)


def speed_table() -> None:
    """ms of ``describe`` on a 640×480 frame and of ``score`` at M = 1k, 10k, 50k: min (median)."""
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    frame = cv2.GaussianBlur(noise, (0, 0), 2.0)  # a textured 640×480 BGR frame
    print("ms, min (median) over repeats")
    print(f"{'scorer':<10}| {'describe 640x480':<17}| {'M=1k':<14}| {'M=10k':<14}| M=50k")
    for scorer in (EdgeNccScorer(), PatchSadScorer()):
        desc = scorer.describe(frame)
        refs = np.repeat(desc[None], 50_000, axis=0)
        refs += rng.standard_normal(refs.shape, dtype=np.float32) * 0.01
        timings = [_time_ms(partial(scorer.describe, frame), 30)]
        timings += [
            _time_ms(partial(scorer.score, desc, refs[:m]), reps)
            for m, reps in ((1_000, 30), (10_000, 10), (50_000, 5))
        ]
        cells = [f"{lo:6.2f} ({med:6.2f})" for lo, med in timings]
        print(f"{scorer.name:<10}| " + " | ".join(cells))


def texture_table(root: Path) -> None:
    """texture_score quantiles on dark (mean < 15) and normal Nordland frames, and GP."""
    print(f"threshold TEXTURE_MIN = {TEXTURE_MIN}")
    for season in ("summer", "winter"):
        paths = sorted((root / "nordland_trimmed" / season).glob("images-*.png"))
        images = _read(paths, cv2.IMREAD_GRAYSCALE)
        mean = np.array([im.mean() for im in images])
        tex = np.array([texture_score(im) for im in images])
        dark = mean < 15
        qd = np.quantile(tex[dark], [0, 0.5, 0.9, 1])
        qn = np.quantile(tex[~dark], [0, 0.01, 0.5, 1])
        print(
            f"nordland {season}: dark {dark.sum()} frames, score min/med/q90/max "
            f"{qd.round(2)}, {int((tex[dark] >= TEXTURE_MIN).sum())} kept; normal "
            f"{(~dark).sum()} frames, min/q01/med/max {qn.round(2)}, "
            f"{int((tex[~dark] < TEXTURE_MIN).sum())} dropped"
        )
    for sub in ("day_left", "day_right", "night_right"):
        tex = np.array([texture_score(im) for im in gardens_point(root, sub)])
        print(f"gardens point {sub}: min {tex.min():.2f}, median {np.median(tex):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", action="store_true", help="timing table only")
    parser.add_argument("--texture", action="store_true", help="texture_score table only")
    parser.add_argument("--defaults", action="store_true", help="default scorers only")
    args = parser.parse_args()
    root = datasets_root()
    if args.speed:
        speed_table()
    elif args.texture:
        texture_table(root)
    else:
        accuracy_table(root, args.defaults)


if __name__ == "__main__":
    main()
