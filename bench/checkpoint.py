"""Cost of resume checkpoints (filter state + RNG state) against the run's own steps, one run.

    .venv/bin/python bench/checkpoint.py [--keyframes 1000] [--particles 2000] [--steps 400]
                                         [--readme docs/robustness.md]

A generated route (``--keyframes`` distinct places, 96×64 images) is mapped with one key frame
per place; a degraded traversal of it is localized for ``--steps`` steps, each appended to a
RunStore. After every step, in the same run (so a noisy shared machine shifts all of them
alike), the bench times

* the step itself (``localize_step`` through :func:`vizloc.route.engine.localize_steps`, plus the
  store append),
* a checkpoint without fsync (:func:`vizloc.run.checkpoint.save_checkpoint`; enough for a killed
  process: the page cache survives it),
* every 50 steps: fsync of the store (the 50 steps since the last one) and a checkpoint with
  fsync (survives a power cut). The dashboard's default writes one every 50 steps but at most
  one a second (``VIZLOC_CHECKPOINT_MIN_S``), so its share of the time is at most cost / 1 s.

Reported: mean and median ms of each, the overhead per step of a checkpoint every step and
every 50 steps (the dashboard's default, ``VIZLOC_CHECKPOINT_EVERY``), the checkpoint's size
against the store's bytes per step, and the time a resume takes to reopen the store at its
checkpoint (:func:`vizloc.run.resume.open_for_resume`).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vizloc.io.sources import open_source
from vizloc.route.engine import (
    LocalizeConfig,
    LocalizeContext,
    initial_checkpoint,
    localize_steps,
    make_context,
    run_fingerprint,
)
from vizloc.route.evaluate import replace_between_markers
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.run import STATE_TYPES, VisualRun, run_meta
from vizloc.route.truth import IndexTruth
from vizloc.run.checkpoint import save_checkpoint
from vizloc.run.resume import open_for_resume
from vizloc.run.store import RunStore

MARK_START = "<!-- bench-checkpoint:start -->"
MARK_END = "<!-- bench-checkpoint:end -->"
EVERY = 50  # the dashboard's default checkpoint interval [steps]


def _places(folder: Path, n: int, seed: int, gain: float, noise: float) -> Path:
    rng = np.random.default_rng(0)
    noisy = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(n):
        base = cv2.resize(rng.random((8, 12)).astype(np.float32), (96, 64), cv2.INTER_CUBIC)
        img = base * 220 * gain + 20 + noisy.normal(0, noise, base.shape)
        cv2.imwrite(str(folder / f"f{i:05d}.png"), np.clip(img, 0, 255).astype(np.uint8))
    return folder


def _measure(
    ctx: LocalizeContext, query: Path, out: Path, steps: int
) -> tuple[dict[str, np.ndarray], int, float]:
    key = run_fingerprint(ctx, 0)
    store = RunStore.create(out, run_meta(ctx, query, 0, ctx.kmap.path))
    t: dict[str, list[float]] = {"step": [], "no fsync": [], "fsync": []}
    ckpt_bytes = 0
    with store, open_source(query) as src:
        gen = localize_steps(ctx, src, initial_checkpoint(ctx, 0))
        t0 = time.perf_counter()
        for step, ckpt in gen:
            store.append(step.to_record())
            t1 = time.perf_counter()
            save_checkpoint(store.path, ckpt, STATE_TYPES, key, fsync=False)
            t2 = time.perf_counter()
            if ckpt.steps % EVERY == 0:  # as the dashboard does: 50 steps of store data to flush
                store.sync()
                ckpt_bytes = save_checkpoint(store.path, ckpt, STATE_TYPES, key, fsync=True)
                t["fsync"].append(time.perf_counter() - t2)
            t["step"].append(t1 - t0)
            t["no fsync"].append(t2 - t1)
            if ckpt.steps >= steps:
                break
            t0 = time.perf_counter()
        gen.close()
        record_bytes = store.disk_bytes() / len(store)
    out = {k: np.array(v[5:]) * 1e3 for k, v in t.items() if k != "fsync"}
    out["fsync"] = np.array(t["fsync"]) * 1e3
    return out, ckpt_bytes, record_bytes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=int, default=1000)
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--readme", type=Path)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="vizloc-bench-ckpt-"))
    try:
        ref = _places(root / "ref", args.keyframes, 1, 1.0, 0.0)
        query = _places(root / "query", args.keyframes, 2, 0.8, 8.0)
        kmap = build_map(ref, root / "map", MapBuildConfig(spacing_m=1.0))
        cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=args.particles))
        ctx = make_context(kmap, cfg, IndexTruth(kmap))
        ms, ck, rec = _measure(ctx, query, root / "run", args.steps)
        t = time.perf_counter()
        store, ckpt, _ = open_for_resume(root / "run", VisualRun.from_context(ctx, query, 0))
        store.close()
        reopen_ms = (time.perf_counter() - t) * 1e3
    finally:
        shutil.rmtree(root, ignore_errors=True)
    step = float(ms["step"].mean())
    lines = [
        "Produced by `python bench/checkpoint.py --readme docs/robustness.md` "
        f"({args.keyframes} key frames, {args.particles:,} particles, {args.steps} steps, "
        "all timed in one run).",
        "",
        "| what | mean / median ms | overhead per step |",
        "|---|---:|---:|",
        f"| a filter step + store append | {step:.2f} / {np.median(ms['step']):.2f} | – |",
    ]
    for name in ("no fsync", "fsync"):
        mean, med = float(ms[name].mean()), float(np.median(ms[name]))
        if name == "no fsync":
            what, over = "checkpoint, no fsync", [f"every step {mean / step:.0%}"]
            over.append(f"every {EVERY} steps {mean / EVERY / step:.1%}")
        else:
            what = f"store fsync ({EVERY} steps of data) + checkpoint fsync"
            over = [f"every {EVERY} steps {mean / EVERY / step:.1%}"]
            # the dashboard's default also waits >= 1 s between two: at most this share of time
            over.append(f"default (≥ {EVERY} steps and ≥ 1 s apart) ≤ {mean / 1000:.1%}")
        lines.append(f"| {what} | {mean:.2f} / {med:.2f} | {'; '.join(over)} |")
    lines += [
        "",
        f"Size: the checkpoint is one file of {ck / 1024:.0f} KiB, rewritten in place (temp + "
        f"rename), so the run folder grows by that once, not per step; the store holds "
        f"{rec / 1024:.0f} KiB per step. Resume: reopening the store at its checkpoint (step "
        f"{ckpt.steps}) took {reopen_ms:.1f} ms; then the steps since the last checkpoint are "
        "computed again (by default ≥ 50 steps and ≥ 1 s apart).",
    ]
    text = "\n".join(lines)
    print(text)
    if args.readme is not None:
        replace_between_markers(args.readme, text + "\n", MARK_START, MARK_END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
