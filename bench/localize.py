"""Speed of visual localization, as ratios measured in one run (these machines are noisy).

    python bench/localize.py [--cache DIR] [--quick] [--stages]

1. Pipeline vs decode: frames/s of the whole pipeline (decode, describe, score against a
   1,000-key-frame map, filter with 2,000 particles, append every step to a RunStore) on a
   3-minute 640×480 H.264 query video, against decode-only frames/s of the same file (both
   with the allocator setting a run makes, :mod:`vizloc.allocator`), measured in turn
   ``--rounds`` times; the median ratio. Goal: ratio ≥ 0.5.
2. Scoring cost per frame once converged at 1k, 10k and 50k key frames (random descriptors of
   the default scorer, particles concentrated as after convergence; the three sizes measured
   in turn). Goal: 50k ≤ 3 × the 1k cost.
3. Peak RSS while localizing a 10-minute video (the query drive's frames looped), exports and
   report included, measured as the VmHWM of a fresh child process. Goal: ≤ 500 MB.

``--stages`` prints only the CPU ms per frame of each stage of the pipeline (decode, describe,
unpickle, filter step, store append), one after another in one process: where a frame's time
goes.

Generated inputs are cached in ``--cache`` (default ``.vizloc-cache/bench``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

import vizloc.blas
from vizloc.allocator import keep_freed_memory
from vizloc.errors import InputError
from vizloc.io.sources import open_source, probe
from vizloc.io.videoio import write_video
from vizloc.route import engine
from vizloc.route import filter as rf
from vizloc.route.describe import scoring_query
from vizloc.route.engine import LocalizeConfig, localize, make_context, score_frame
from vizloc.route.keyframes import MapBuildConfig, build_map, load_map
from vizloc.route.scoring import make_scorer
from vizloc.run.store import RunStore
from vizloc.synth.drive import SynthConfig, generate_drive


def prepare(cache: Path, duration_s: float) -> tuple[Path, Path]:
    """A generated drive of ``duration_s`` and its 1,000-key-frame map (cached)."""
    drive = cache / f"drive-{int(duration_s)}s"
    if not (drive / "manifest.json").is_file():
        print(f"generating a {duration_s:.0f} s drive…", file=sys.stderr)
        generate_drive(drive, SynthConfig(duration_s=duration_s))
    map_dir = cache / f"map-{int(duration_s)}s-1000kf"
    if (map_dir / "map.json").is_file():
        try:
            make_context(load_map(map_dir), LocalizeConfig())
        except InputError as exc:  # made by another version of the descriptors
            print(f"{exc.reason}: rebuilding it", file=sys.stderr)
            shutil.rmtree(map_dir)
    if not (map_dir / "map.json").is_file():
        manifest = json.loads((drive / "manifest.json").read_text())
        every = max(1, manifest["map"]["frames"] // 1000)
        print(f"building a ~1,000-key-frame map (every {every} frames)…", file=sys.stderr)
        build_map(
            drive / "map.mp4",
            map_dir,
            MapBuildConfig(keyframe_every=every),
            track=drive / "map_track.csv",
        )
    return drive, map_dir


def decode_fps(video: Path, color: bool = True) -> float:
    """Frames/s of decoding alone: the colour frames with FFmpeg's own threading (the
    baseline), or ``color=False`` the grey ones on one thread (what the describing child
    decodes)."""
    started = time.perf_counter()
    n = 0
    with open_source(video, threads=0 if color else 1) as src:
        for _ in src.frames(color=color):
            n += 1
    return n / (time.perf_counter() - started)


def pipeline_fps(
    map_dir: Path, video: Path, particles: int, stop: int | None = None, one_thread: bool = True
) -> float:
    """Frames/s of the whole pipeline; ``one_thread=False`` leaves BLAS its default threads
    (``--blas-ab``: what :mod:`vizloc.blas` saves, in the same run)."""
    return pipeline_run(map_dir, video, particles, stop, one_thread)[0]


def pipeline_run(
    map_dir: Path, video: Path, particles: int, stop: int | None = None, one_thread: bool = True
) -> tuple[float, float, float, float]:
    """``(frames/s, CPU ms per frame of this process, of the describing child, share of the
    steps that scored every key frame)``: where a frame's time goes in the real pipeline (user
    + system time, the child's once it ended)."""
    kmap = load_map(map_dir)
    cfg = LocalizeConfig(filter=replace(rf.RouteFilterConfig(), n_particles=particles), stop=stop)
    ctx = make_context(kmap, cfg)
    engine.one_blas_thread = vizloc.blas.one_blas_thread if one_thread else contextlib.nullcontext
    with tempfile.TemporaryDirectory() as tmp:
        store = RunStore.create(Path(tmp) / "store", {"kind": "visual"})
        before = [
            resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
        ]
        started = time.perf_counter()
        n = 0
        whole = 0  # steps that scored every key frame
        for step in localize(ctx, video, seed=0):
            store.append(step.to_record())
            n += 1
            whole += step.scored_idx.size == kmap.size
        elapsed = time.perf_counter() - started
        after = [
            resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
        ]
        store.close()
    own, child = (
        1000 * (b.ru_utime + b.ru_stime - a.ru_utime - a.ru_stime) / n
        for a, b in zip(before, after, strict=True)
    )
    return n / elapsed, own, child, whole / n


def stage_costs_ms(map_dir: Path, video: Path, frames: int = 300) -> dict[str, float]:
    """CPU ms per frame of each stage of the pipeline, one after another in this process:
    decode (a pass of its own: the grey frames on one thread, as the describing child decodes
    them); describe (the scorer's descriptor, its scoring query and their pickling, OpenCV on
    one thread: what the describing child does); the unpickling, the filter step and the store
    append (what the filter's process does), on frames decoded beforehand. CPU time moves less
    with the machine's load than frame rates."""
    kmap = load_map(map_dir)
    ctx = make_context(kmap, LocalizeConfig())
    cv2.setNumThreads(1)  # as in the describing child (vizloc.route.describe)
    clock = time.process_time
    started = clock()
    with open_source(video, threads=1) as src:  # as the describing child decodes
        n = sum(1 for _ in src.frames(stop=frames, color=False))
    spent = {"decode": clock() - started}
    spent.update(dict.fromkeys(("describe", "unpickle", "step", "append"), 0.0))
    with open_source(video) as src:
        decoded = list(src.frames(stop=frames, color=False))
    start = engine.initial_checkpoint(ctx, 0)
    rng, state = start.make_rng(), start.state
    with tempfile.TemporaryDirectory() as tmp:
        store = RunStore.create(Path(tmp) / "store", {"kind": "visual"})
        for k, frame in enumerate(decoded):
            t1 = clock()
            described = ctx.scorer.describe(frame.gray_image())
            sent = pickle.dumps(scoring_query(ctx.scorer, described), 5)
            t2 = clock()
            query = pickle.loads(sent)
            t3 = clock()
            with vizloc.blas.one_blas_thread():
                state, step = engine.localize_step(state, frame, k, ctx, rng, query)
            t4 = clock()
            store.append(step.to_record())
            t5 = clock()
            for name, dt in zip(
                ("describe", "unpickle", "step", "append"),
                (t2 - t1, t3 - t2, t4 - t3, t5 - t4),
                strict=True,
            ):
                spent[name] += dt
        store.close()
    return {name: 1000 * total / n for name, total in spent.items()}


def _converged_steps(m: int, whole_map: bool) -> Callable[[int], list[float]]:
    """A function timing ``n`` steps (score the subset + update; seconds each) with ``m``
    random key frames, the default scorer, its query prepared beforehand and one BLAS
    thread, as in a run; ``whole_map``: steps that are not localized (searching or lost),
    which score every key frame."""
    rng = np.random.default_rng(0)
    scorer = make_scorer(LocalizeConfig().scorer)
    image = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    descriptor = scorer.describe(image)
    query = scoring_query(scorer, descriptor)
    descriptors = rng.standard_normal((m, *descriptor.shape)).astype(np.float32)
    s = np.arange(m, dtype=np.float64)
    model = rf.RouteModel(s, 1.0, 1.0)
    cfg = rf.RouteFilterConfig(n_particles=2000)
    state = rf.init_state(model, cfg, rng)
    parts = state.particles.copy()
    parts[:, 0] = rng.normal(m / 2, 2.0, len(parts))
    state = replace(state, particles=parts, converged=not whole_map)

    class Ctx:  # the fields score_frame reads
        pass

    ctx = Ctx()
    ctx.scorer = scorer  # type: ignore[attr-defined]
    ctx.descriptors = descriptors  # type: ignore[attr-defined]
    ctx.model = model  # type: ignore[attr-defined]
    ctx.cfg = LocalizeConfig(filter=cfg)  # type: ignore[attr-defined]

    def run(n: int) -> list[float]:
        nonlocal state
        times = []
        with vizloc.blas.one_blas_thread():
            for t in range(n):
                t0 = time.perf_counter()
                _, _, z, _, _ = score_frame(ctx, image, state, rng, query)  # type: ignore[arg-type]
                new_state, _ = rf.update(state, state.particles, z, float(t), model, cfg, rng)
                times.append(time.perf_counter() - t0)
                state = replace(new_state, particles=parts, converged=not whole_map)
        return times

    return run


def scoring_costs_ms(
    sizes: tuple[int, ...], frames: int, whole_map: bool = False, rounds: int = 4
) -> dict[int, float]:
    """Median ms per step for each map size in ``sizes`` (:func:`_converged_steps`), the
    sizes measured in turn, ``rounds`` times ``frames / rounds`` steps each (the machine's
    speed drifts: a ratio of sizes measured one after the other moved from 1.1 to 2.5)."""
    runs = {m: _converged_steps(m, whole_map) for m in sizes}
    times: dict[int, list[float]] = {m: [] for m in sizes}
    for _ in range(rounds):
        for m, run in runs.items():
            times[m] += run(max(1, frames // rounds))
    return {m: 1000 * float(np.median(t)) for m, t in times.items()}


def loop_video(src_video: Path, out: Path, minutes: float) -> Path:
    if out.is_file():
        return out
    meta = probe(src_video)
    need = int(minutes * 60 * meta.fps)

    def frames():  # ping-pong through the drive until the length is reached
        n = 0
        while True:
            with open_source(src_video) as src:
                for f in src.frames():
                    yield f.image
                    n += 1
                    if n >= need:
                        return

    print(f"encoding a {minutes:.0f}-minute video…", file=sys.stderr)
    write_video(out, frames(), meta.fps, "h264")
    return out


def peak_rss_mb(map_dir: Path, video: Path) -> tuple[float, float]:
    """Peak resident memory (MB) of a fresh process running a whole localization, and of the
    frame-describing child process it starts: ``(run process, describing child)``.

    The run process's figure is its VmHWM (its own address space; ``ru_maxrss`` is no good
    for it, since Linux carries that across ``execve``, so it would report at least this big
    bench process's peak). The child's is ``ru_maxrss`` of the run process's children, which
    for the same reason also counts the run process's size when it started the child: an
    upper bound, so their sum bounds the pair's peak from above.
    """
    code = (
        "import resource,tempfile;from pathlib import Path;"
        "from vizloc.route.run import run_localization;"
        "d=tempfile.mkdtemp();"
        f"run_localization({str(map_dir)!r},{str(video)!r},Path(d)/'run');"
        "print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1],"
        "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    own, child = out.stdout.strip().splitlines()[-1].split()
    return int(own) / 1024.0, int(child) / 1024.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=".vizloc-cache/bench")
    ap.add_argument("--quick", action="store_true", help="skip the 10-minute RSS run")
    ap.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="decode-only and pipeline runs, in turn (median ratio)",
    )
    ap.add_argument("--readme", default=None, help="put the figures between the README's markers")
    ap.add_argument(
        "--blas-ab",
        action="store_true",
        help="only the pipeline on 600 frames, one BLAS thread vs the default, alternating twice",
    )
    ap.add_argument(
        "--stages",
        action="store_true",
        help="only the CPU ms per frame of each stage (decode, describe, step, store append, …)",
    )
    args = ap.parse_args()
    # The allocator setting a run makes (vizloc.allocator), for the decode-only baseline too.
    keep_freed_memory()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    drive, map_dir = prepare(cache, 180.0)
    if args.stages:
        ms = stage_costs_ms(map_dir, drive / "query.mp4")
        print("CPU per frame: " + ", ".join(f"{k} {v:.2f} ms" for k, v in ms.items()))
        return 0
    if args.blas_ab:
        for _ in range(2):
            one = pipeline_fps(map_dir, drive / "query.mp4", 2000, 600, one_thread=True)
            default = pipeline_fps(map_dir, drive / "query.mp4", 2000, 600, one_thread=False)
            print(f"pipeline, one BLAS thread {one:.1f} frames/s; default threads {default:.1f}")
        return 0
    print(f"map: {load_map(map_dir).size} key frames")
    query = drive / "query.mp4"
    meta = probe(query)
    print(
        f"query video: {meta.frames} frames, {meta.width}x{meta.height} {meta.codec}, {meta.duration_s:.0f} s"
    )
    n_kf = load_map(map_dir).size
    load_before = os.getloadavg()[0]
    pairs = []  # (decode only, pipeline), in turn: the machine's speed drifts by ±20 %
    cpu = []  # CPU ms per frame in the pipeline: (the filter's process, the describing child)
    grey = []  # decoding the grey frames alone, on one thread (what the child decodes)
    for k in range(args.rounds):
        dec_fps = decode_fps(query)
        grey.append(decode_fps(query, color=False))
        pipe_fps, own_ms, child_ms, whole_share = pipeline_run(map_dir, query, 2000)
        pairs.append((dec_fps, pipe_fps))
        cpu.append((own_ms, child_ms))
        print(
            f"   round {k + 1}: decode only {dec_fps:.1f} (grey, one thread: {grey[-1]:.1f}), "
            f"pipeline {pipe_fps:.1f} frames/s "
            f"({1000 / pipe_fps:.2f} ms a frame; CPU ms a frame: filter's process {own_ms:.2f}, "
            f"describing child {child_ms:.2f})"
        )
    own_ms, child_ms = (float(np.median([c[i] for c in cpu])) for i in (0, 1))
    ratios = sorted(pipe / dec for dec, pipe in pairs)
    dec, pipe = (float(np.median([p[i] for p in pairs])) for i in (0, 1))
    ratio = float(np.median(ratios))
    spread = f" ({ratios[0]:.2f}–{ratios[-1]:.2f})" if len(ratios) > 1 else ""
    grey_ratio = float(np.median([p[1] / g for p, g in zip(pairs, grey, strict=True)]))
    lines = [
        f"| whole pipeline vs decode only ({meta.duration_s / 60:.1f}-min 640×480 H.264, {n_kf} key frames, "
        f"2,000 particles; median of {len(pairs)} rounds in turn) | {pipe:.0f} vs {dec:.0f} frames/s "
        f"| **{ratio:.2f}**{spread} | ≥ 0.5 |",
        f"| … against decoding only the grey frames, on one thread (what the describing child "
        f"decodes) | {pipe:.0f} vs {float(np.median(grey)):.0f} frames/s | {grey_ratio:.2f} | – |",
        f"| … a frame's CPU in the pipeline: the filter's process, the decoding and describing "
        f"child (a frame lasts {1000 / pipe:.2f} ms) | {own_ms:.2f} + {child_ms:.2f} ms | – | – |",
    ]
    print(
        f"1. decode only {dec:.1f} frames/s; whole pipeline {pipe:.1f} frames/s; ratio {ratio:.2f}{spread} (goal >= 0.5)"
    )
    costs = scoring_costs_ms((1000, 10000, 50000), 200)
    ratio = costs[50000] / costs[1000]
    print(
        "2. converged step cost: "
        + ", ".join(f"{m // 1000}k {c:.2f} ms" for m, c in costs.items())
        + f"; 50k / 1k = {ratio:.2f} (goal <= 3)"
    )
    lines.append(
        "| converged step cost at 1k / 10k / 50k key frames (the default scorer) | "
        + " / ".join(f"{c:.2f}" for c in costs.values())
        + f" ms | **{ratio:.2f}** (50k / 1k) | ≤ 3 |"
    )
    whole = scoring_costs_ms((1000, 10000, 50000), 8, whole_map=True)
    print(
        "   a step scoring the whole map: "
        + ", ".join(f"{m // 1000}k {c:.1f} ms" for m, c in whole.items())
    )
    lines.append(
        "| … a step that scores the whole map (searching, or lost: "
        f"{100 * whole_share:.0f} % of the bench query's steps) "
        "at 1k / 10k / 50k | " + " / ".join(f"{c:.1f}" for c in whole.values()) + " ms | – | – |"
    )
    if not args.quick:
        long_video = loop_video(query, cache / "query-10min.mp4", 10.0)
        own, child = peak_rss_mb(map_dir, long_video)
        rss = own + child
        minutes = probe(long_video).duration_s / 60
        print(
            f"3. peak RSS localizing a {minutes:.1f}-minute video: {own:.0f} MB run process + "
            f"≤ {child:.0f} MB frame-describing child = ≤ {rss:.0f} MB (goal <= 500)"
        )
        lines.append(
            f"| peak RSS localizing a {minutes:.0f}-minute 640×480 video (exports included; run "
            f"process + frame-describing child, an upper bound) | {own:.0f} + {child:.0f} MB | – | ≤ 500 MB |"
        )
    table = (
        "Produced by `python bench/localize.py --readme README.md` on this project's 2-core machine "
        f"(each ratio is measured within one run; load average {load_before:.2f} before the "
        f"pipeline rounds, {os.getloadavg()[0]:.2f} at the end).\n\n| measure | figures | ratio | goal |\n|---|---|---:|---|\n"
        + "\n".join(lines)
        + "\n"
    )
    print(table)
    if args.readme:
        from vizloc.route.evaluate import replace_between_markers

        replace_between_markers(
            Path(args.readme), table, "<!-- bench-localize:start -->", "<!-- bench-localize:end -->"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
