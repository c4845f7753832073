"""``vizloc slam``: particle-filter SLAM over a laser log into a run folder (glue only).

    vizloc slam LOG [--params FILE] [--n-particles N] [--seed S]
                    [--odometry-noise SIGMA_XY_M,SIGMA_YAW_RAD] [--cell-m X]
                    [--max-scans K] -o RUN_DIR

LOG is a CARMEN log (``.log`` / ``.log.gz``), the Intel raw ``.npz`` or a drive folder in the
seed's CSV layout. ``--params`` is a TOML or JSON file nested like ``SlamConfig``; the flags
override it. The run folder is described in :mod:`vizloc.slam.run_slam`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Any

from vizloc.errors import ConfigError
from vizloc.slam.params import load_params
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.run_slam import OdometryNoise, run_slam


def parse_noise(text: str) -> OdometryNoise:
    """``"SIGMA_XY_M,SIGMA_YAW_RAD"`` → :class:`OdometryNoise`."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        sxy, syaw = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(
            "--odometry-noise", f"expected SIGMA_XY_M,SIGMA_YAW_RAD, got {text!r}"
        ) from None
    if not (sxy >= 0 and syaw >= 0) or sxy == float("inf") or syaw == float("inf"):
        raise ConfigError("--odometry-noise", f"both sigmas must be finite and ≥ 0, got {text!r}")
    return OdometryNoise(sxy, syaw)


def build_config(args: argparse.Namespace) -> SlamConfig:
    """The filter configuration from ``--params`` and the override flags."""
    cfg = load_params(args.params) if args.params else SlamConfig()
    if args.n_particles is not None:
        cfg = dataclasses.replace(cfg, n_particles=args.n_particles)
    if args.cell_m is not None:
        cfg = dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, cell_m=args.cell_m))
    return cfg


def run(args: argparse.Namespace) -> int:
    """Run the sub-command; prints the metrics as JSON on stdout."""
    cfg = build_config(args)
    noise = parse_noise(args.odometry_noise) if args.odometry_noise else None

    def progress(step: Any) -> None:
        if not args.quiet and step.index % 100 == 0:
            print(f"slam: scan {step.index}", end="\r", file=sys.stderr, flush=True)

    metrics = run_slam(
        args.log,
        args.output,
        cfg,
        seed=args.seed,
        odometry_noise=noise,
        max_scans=args.max_scans,
        progress=progress,
    )
    if not args.quiet:
        print(file=sys.stderr)
    print(json.dumps(metrics, indent=1, sort_keys=True))
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``slam`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser("slam", help="particle-filter SLAM over a laser log")
    p.add_argument("log", help="CARMEN .log/.log.gz, Intel raw .npz or a drive folder")
    p.add_argument("--params", help="TOML or JSON parameter file (nested like SlamConfig)")
    p.add_argument("--n-particles", "--particles", type=int, help="number of particles")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same run)")
    p.add_argument(
        "--odometry-noise",
        metavar="SIGMA_XY_M,SIGMA_YAW_RAD",
        help="Gaussian noise added to each pose increment (for logs whose odometry is the truth)",
    )
    p.add_argument("--cell-m", type=float, help="grid cell size in metres")
    p.add_argument("--max-scans", type=int, help="stop after this many scans")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("-o", "--output", required=True, help="run folder to create")
    p.set_defaults(func=run)
