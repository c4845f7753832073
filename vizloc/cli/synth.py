"""``vizloc synth -o DIR [--seed S] [--duration-s X] [--size WxH] [--fps F]``: the demo drive.

Glue only: parses the arguments into a :class:`vizloc.synth.drive.SynthConfig` and calls
:func:`vizloc.synth.drive.generate_drive`. Exit code 0 on success, 2 on a bad parameter or path.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from vizloc.errors import ConfigError, VizlocError
from vizloc.synth.drive import SynthConfig, generate_drive


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` → ``(640, 480)``; raises :class:`ConfigError` naming ``--size``."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ConfigError("--size", f"{text!r} is not WIDTHxHEIGHT (e.g. 640x480)")
    return int(parts[0]), int(parts[1])


def add_parser(subparsers: Any) -> None:
    """Register the ``synth`` sub-command on an ``argparse`` sub-parsers object."""
    p = subparsers.add_parser(
        "synth",
        help="generate the demo drive (map + query video, GPS tracks)",
        description="Render two traversals of a procedural street (map and query, different "
        "light, lateral offset and speed) with geo-referenced tracks.",
    )
    d = SynthConfig()
    p.add_argument("-o", "--out", required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=d.seed, help=f"random seed (default {d.seed})")
    p.add_argument(
        "--duration-s",
        type=float,
        default=d.duration_s,
        help=f"map video length in seconds (default {d.duration_s:g})",
    )
    p.add_argument(
        "--size",
        default=f"{d.width_px}x{d.height_px}",
        help=f"frame size WxH, even numbers (default {d.width_px}x{d.height_px})",
    )
    p.add_argument("--fps", type=float, default=d.fps, help=f"frame rate (default {d.fps:g})")
    p.add_argument(
        "--render-scale",
        type=float,
        default=d.render_scale,
        help=f"render at this fraction of the size, then upscale (default {d.render_scale:g})",
    )
    p.add_argument(
        "--no-slam",
        action="store_true",
        help="skip the SLAM sensor drive (encoder/gyro/LiDAR/stereo CSV layout) in DIR/slam",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate the drive described by ``args``; returns the process exit code."""
    try:
        width, height = parse_size(args.size)
        cfg = SynthConfig(
            seed=args.seed,
            duration_s=args.duration_s,
            fps=args.fps,
            width_px=width,
            height_px=height,
            render_scale=args.render_scale,
        )
        t0 = time.perf_counter()
        manifest = generate_drive(args.out, cfg)
        slam_dir = None
        if not args.no_slam:
            from vizloc.slam.synth import write_sensor_drive

            slam_dir = write_sensor_drive(
                Path(args.out) / "slam",
                seed=args.seed,
                duration_s=max(10.0, args.duration_s),
                overwrite=True,
            )
    except VizlocError as exc:
        print(f"vizloc synth: error: {exc}", file=sys.stderr)
        return 2
    m, q = manifest["map"], manifest["query"]
    assert isinstance(m, dict) and isinstance(q, dict)
    print(
        f"wrote {args.out}: map {m['frames']} frames / {m['length_m']:.0f} m, "
        f"query {q['frames']} frames, {width}x{height} @ {cfg.fps:g} fps "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    if slam_dir is not None:
        print(f"wrote {slam_dir}: SLAM sensor drive (encoders, gyro, LiDAR, stereo, truth)")
    return 0
