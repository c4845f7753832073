"""Video clips: render speed (steps/s) and peak memory of a short against a long clip.

    python bench/clip.py [--readme docs/performance.md] [--layout present]

Makes three runs from ``$VIZLOC_DATASETS`` into a temporary folder — visual on Gardens Point
(day_left mapped, day_right localized, 200 frames), visual on Nordland (summer mapped, winter
localized, 1,200 frames of 64×32) and PF-SLAM on the whole CARMEN aces log (440 scans) — then
renders a short and a long clip of each, both ending at the run's last step, with :func:`vizloc.media.clip.stream_clip` (painted
and H.264-encoded, the bytes the dashboard streams), each clip in a child process of its own
so its peak resident memory (``VmHWM``) is its own. The goal: ≥ 20 steps/s, and the long
clip's peak memory the short one's (flat in the length). The load average is printed with the
table (the machine is shared). ``--readme`` writes the table between the ``bench-clip``
markers.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from readme_table import emit

BENCH = Path(__file__).resolve()


def _child(run_dir: str, first: int, layout: str) -> None:
    """Render steps first … the last of the run and print speed and memory as JSON."""
    from vizloc.media.clip import clip_range, stream_clip
    from vizloc.run.store import RunStore

    store = RunStore.open(Path(run_dir) / "store")
    clip = clip_range(len(store), first, None, 8.0, layout)
    t0, c0 = time.perf_counter(), _cpu_s()
    size = sum(len(chunk) for chunk in stream_clip(store, clip))
    seconds, cpu = time.perf_counter() - t0, _cpu_s() - c0
    hwm_kb = _vm("VmHWM")
    out = {"steps": clip.frames, "seconds": seconds, "cpu_s": cpu, "bytes": size, "peak_kb": hwm_kb}
    print(json.dumps(out))


def _cpu_s() -> float:
    """User + system CPU seconds of this process, every thread (painter, encoder) together."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _vm(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1])
    raise KeyError(field)


def measure(run_dir: Path, first: int, layout: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, str(BENCH), "--child", str(run_dir), str(first), layout],
        capture_output=True,
        text=True,
        check=True,
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def make_runs(root: Path, data: Path) -> list[tuple[str, Path, int, int]]:
    """``(label, run folder, short clip's first step, long clip's first step)`` of each run;
    both clips end at the run's last step (the state a painter holds, e.g. a SLAM grid, is
    then the same, and only the length differs)."""
    from vizloc.route.engine import LocalizeConfig
    from vizloc.route.filter import RouteFilterConfig
    from vizloc.route.keyframes import MapBuildConfig, build_map
    from vizloc.route.run import run_localization
    from vizloc.slam.pf_slam import SlamConfig
    from vizloc.slam.run_slam import OdometryNoise, run_slam

    gp = data / "gardens_point_walking"
    build_map(gp / "day_left", root / "gp-map", MapBuildConfig(spacing_m=1.0))
    cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=1000))
    run_localization(root / "gp-map", gp / "day_right", root / "gp", cfg, truth="index")
    nl = data / "nordland_trimmed"
    build_map(nl / "summer", root / "nl-map", MapBuildConfig(spacing_m=1.0, stop=1200))
    cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=1000), stop=1200)
    run_localization(root / "nl-map", nl / "winter", root / "nl", cfg, truth="index")
    aces = data / "carmen_2d_laser" / "aces-corrected.log.gz"
    run_slam(
        aces, root / "aces", SlamConfig(n_particles=30), odometry_noise=OdometryNoise(0.03, 0.01)
    )
    return [
        ("visual, Gardens Point day_right (960×540 frames, 1,000 particles)", root / "gp", 150, 0),
        ("visual, Nordland winter (64×32 frames, 1,000 particles)", root / "nl", 1100, 0),
        ("PF-SLAM, CARMEN aces (30 particles)", root / "aces", 390, 0),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", default=None, help="write the table into this file's markers")
    ap.add_argument("--layout", default="present", choices=("present", "panels"))
    ap.add_argument(
        "--child", nargs=3, metavar=("RUN_DIR", "FIRST", "LAYOUT"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()
    if args.child:
        _child(args.child[0], int(args.child[1]), args.child[2])
        return
    from vizloc.io.datasets import datasets_root

    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-clip-") as tmp:
        runs = make_runs(Path(tmp), datasets_root())
        for label, run_dir, short, long in runs:
            a = measure(run_dir, short, args.layout)
            b = measure(run_dir, long, args.layout)
            rows.append((label, a, b))
    load_after = os.getloadavg()
    lines = [
        f"Produced by `python bench/clip.py --readme docs/performance.md` on this project's "
        f"2-core machine, layout `{args.layout}`, 1280×720 H.264; load average "
        f"{load_before[0]:.2f} at the start, {load_after[0]:.2f} at the end (the machine is shared).",
        "",
        "| run | clip (steps) | render speed, short / long (wall) | long clip per CPU-second | peak memory, short / long | long / short |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for label, a, b in rows:
        sa, sb = a["steps"] / a["seconds"], b["steps"] / b["seconds"]
        ma, mb = a["peak_kb"] / 1024, b["peak_kb"] / 1024
        per_cpu = b["steps"] / b["cpu_s"]
        lines.append(
            f"| {label} | {a['steps']:.0f} / {b['steps']:,.0f} | {sa:.1f} / {sb:.1f} steps/s "
            f"| **{per_cpu:.1f}** steps | {ma:.0f} / {mb:.0f} MiB | **{mb / ma:.2f}** |"
        )
    lines += [
        "",
        "Goal: ≥ 20 steps/s; peak memory flat in the clip's length (long / short ≈ 1). The wall "
        "speed is what a loaded machine gave this process; steps per CPU-second (painter and "
        "encoder threads together) is the load-independent cost: on an idle machine the wall "
        "speed is at least that (the painter and x264 overlap on the two cores).",
    ]
    emit(lines, args.readme, "bench-clip")


if __name__ == "__main__":
    main()
