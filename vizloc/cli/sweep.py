"""``vizloc sweep``: many drives × parameters × seeds from one spec, on Ray (glue only;
:mod:`vizloc.sweep`).

    vizloc sweep SPEC.toml -o SWEEP_DIR [--address auto|ray://HOST:PORT] [--max-parallel N]

The spec's format: :mod:`vizloc.sweep.spec`. Every trial is an ordinary run folder under
``SWEEP_DIR/trials/``; ``results.csv`` and ``summary.md`` sum them up; the same command on a
killed sweep's folder skips what finished and redoes the rest.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from vizloc.errors import ConfigError


def run(args: argparse.Namespace) -> int:
    from vizloc.sweep.engine import run_sweep
    from vizloc.sweep.spec import load_spec

    if args.max_parallel is not None and args.max_parallel < 1:
        raise ConfigError("--max-parallel", f"must be ≥ 1, got {args.max_parallel}")
    spec = load_spec(args.spec)
    rows = run_sweep(spec, Path(args.output), args.address, args.max_parallel, not args.quiet)
    print((Path(args.output) / "summary.md").read_text(encoding="utf-8"))
    failed = sum(r["status"] != "ok" for r in rows)
    print(f"sweep: {len(rows)} trials, {failed} failed -> {args.output}", file=sys.stderr)
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``sweep`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser("sweep", help="cases x parameters x seeds from one spec, on Ray")
    p.add_argument("spec", help="the sweep spec (TOML)")
    p.add_argument("-o", "--output", required=True, help="the sweep folder (a restart goes on)")
    p.add_argument("--address", help="a Ray cluster: auto, ray://HOST:PORT, or HOST:PORT")
    p.add_argument("--max-parallel", type=int, help="trials at once (default: the CPUs)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
