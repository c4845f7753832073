"""The ``vizloc`` command line: glue only, every command calls the library.

    vizloc build-map SOURCE [--track FILE | --spacing-m X] [--keyframe-spacing-m X]
                     [--config FILE.toml] -o MAP_DIR
    vizloc localize --map MAP_DIR QUERY [--truth FILE | --truth index] [--tolerance X]
                    [--scorer NAME] [--particles N] [--config FILE.toml] [--seed S]
                    [--checkpoint-every N] -o RUN_DIR
    vizloc config [--defaults | --check FILE.toml]
    vizloc resume RUN_DIR [--checkpoint-every N]
    vizloc eval [--data-dir DIR] [--quick] [--markdown FILE]
    vizloc synth -o DIR
    vizloc slam LOG [--particles N] [--seed S] -o RUN_DIR
    vizloc demo [-o DIR] [--serve]
    vizloc serve [--host H] [--port P] [--viser-port P] [--data-dir DIR] [--token T] [--demo SYNTH_DIR]

Errors in the input (a file, a line, a parameter) print ``vizloc: error: …`` and exit with 2.
"""

from __future__ import annotations

import argparse
import errno
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from vizloc import __version__
from vizloc.errors import VizlocError


def _progress_printer(label: str, every_s: float = 1.0) -> Callable[..., None]:
    last = [0.0]

    def show(text: str, final: bool = False) -> None:
        now = time.monotonic()
        if final or now - last[0] >= every_s:
            last[0] = now
            end = "\n" if final else "\r"
            print(f"{label}: {text}", end=end, file=sys.stderr, flush=True)

    return show


def _given(args: argparse.Namespace, names: Sequence[str]) -> dict[str, Any]:
    """The options among ``names`` that were given on the command line (not None)."""
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def _cmd_build_map(args: argparse.Namespace) -> int:
    from vizloc.configfile import load_section
    from vizloc.keyframes import BuildProgress, MapBuildConfig, build_map

    base = load_section(args.config, "map", MapBuildConfig())
    names = ["keyframe_spacing_m", "keyframe_every", "spacing_m", "min_texture", "fps"]
    names += ["start", "stop", "stride"]
    cfg = replace(base, **_given(args, names))
    show = _progress_printer("build-map")

    def progress(p: BuildProgress) -> None:
        show(
            f"{p.frames_read}/{p.frames_total} frames, {p.keyframes} key frames, {p.skipped_texture} skipped"
        )

    kmap = build_map(args.source, args.output, cfg, track=args.track, progress=progress)
    show(
        f"{kmap.meta['frames_read']} frames, {kmap.size} key frames, "
        f"{kmap.meta['skipped_texture']} skipped (no texture), route {kmap.length_m:.1f} m "
        f"-> {args.output}",
        final=True,
    )
    return 0


def _step_printer(label: str) -> tuple[Callable[[Any], None], Callable[..., None]]:
    """``(progress of a Step, the printer)`` of a visual run."""
    show = _progress_printer(label)

    def progress(step: Any) -> None:
        err = "" if step.error is None else f", error {step.error:.2f}"
        show(f"step {step.step}, s = {step.estimate_s_m:.1f} m, spread {step.spread_m:.1f} m{err}")

    return progress, show


def _run_summary(m: dict[str, Any], out: Path | str) -> str:
    summary = f"{m['frames']} frames at {m.get('frames_per_s', 0):.1f} frames/s"
    if m.get("error_unit"):
        frac = m.get("fraction_within_tolerance_after_convergence")
        summary += (
            f", converged at frame {m.get('converged_at_frame')}, "
            f"{100 * (frac or 0):.1f} % within ±{m['tolerance']} {m['error_unit']} after convergence"
        )
    return summary + f" -> {out}"


def _checkpoint_policy(args: argparse.Namespace) -> Any:
    from vizloc.run_loop import CheckpointPolicy

    return CheckpointPolicy(every=args.checkpoint_every, min_s=args.checkpoint_min_s)


def _cmd_localize(args: argparse.Namespace) -> int:
    from vizloc.configfile import load_section
    from vizloc.engine import LocalizeConfig
    from vizloc.runs import run_localization

    base = load_section(args.config, "localize", LocalizeConfig())
    fcfg = replace(base.filter, **_given(args, ("particles",)))
    cfg = replace(base, filter=fcfg, **_given(args, ("scorer", "fps", "start", "stop", "stride")))
    cfg.validate()
    progress, show = _step_printer("localize")
    m = run_localization(
        args.map,
        args.query,
        args.output,
        cfg,
        truth=args.truth,
        tolerance=args.tolerance,
        odometry=args.odometry,
        seed=args.seed,
        progress=progress,
        checkpoints=_checkpoint_policy(args),
    )
    show(_run_summary(m, args.output), final=True)
    return 0


def _cmd_resume(args: argparse.Namespace) -> int:
    from vizloc.resume import resume_localization

    progress, show = _step_printer("resume")
    m, out = resume_localization(
        args.run_dir,
        progress=progress,
        checkpoints=_checkpoint_policy(args),
        note=lambda text: print(f"resume: {text}", file=sys.stderr, flush=True),
    )
    show(_run_summary(m, out), final=True)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from vizloc.evaluate import run_eval

    run_eval(data_dir=args.data_dir, quick=args.quick, markdown=args.markdown, readme=args.readme)
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    from vizloc.configfile import defaults_toml, load_section, sections

    if args.check is not None:
        for name, cls in sections().items():
            load_section(args.check, name, cls())
        print(f"{args.check}: ok")
        return 0
    print(defaults_toml(), end="")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from vizloc.demo import run_demo

    run_demo(Path(args.output), serve=args.serve, host=args.host, port=args.port)
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.serve import serve  # the web layer, imported only for this command
    from app.settings import Settings

    fields: dict[str, Any] = {
        "host": args.host,
        "port": args.port,
        "viser_port": args.viser_port,
        "data_dir": args.data_dir,
        "token": args.token,
    }
    settings = Settings(**{k: v for k, v in fields.items() if v is not None})
    serve(settings, demo_drive=None if args.demo is None else Path(args.demo))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vizloc", description="Vehicle localization workbench")
    parser.add_argument("--version", action="version", version=f"vizloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def frames_args(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--fps", type=float, default=None, help="frame rate of an image folder (default 1)"
        )
        p.add_argument("--start", type=int, default=None, help="first source frame (default 0)")
        p.add_argument("--stop", type=int, default=None, help="stop before this source frame")
        p.add_argument("--stride", type=int, default=None, help="use every k-th frame (default 1)")

    def config_arg(p: argparse.ArgumentParser, table: str) -> None:
        p.add_argument(
            "--config",
            default=None,
            help=f"TOML file whose [{table}] table sets the parameters (see `vizloc config "
            "--defaults`); options given here override it",
        )

    def checkpoint_args(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--checkpoint-every",
            type=int,
            default=50,
            help="checkpoint every N steps at least (default 50; `vizloc resume` starts there)",
        )
        p.add_argument(
            "--checkpoint-min-s",
            type=float,
            default=1.0,
            help="and at least this many seconds apart (default 1)",
        )

    from vizloc.preprocess import TEXTURE_MIN

    b = sub.add_parser("build-map", help="build a key-frame map from a reference drive")
    b.add_argument("source", help="video file or image folder of the reference drive")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--track", help="geo-reference track of the drive (CSV or GPX)")
    g.add_argument("--spacing-m", type=float, default=None, help="no track: frames this far apart")
    b.add_argument(
        "--keyframe-spacing-m", type=float, default=None, help="key frame every X m (default 1)"
    )
    b.add_argument(
        "--keyframe-every", type=int, default=None, help="key frame every k frames instead"
    )
    b.add_argument(
        "--min-texture",
        type=float,
        default=None,
        help=f"skip frames whose texture score (mean gradient) is below (default {TEXTURE_MIN})",
    )
    frames_args(b)
    config_arg(b, "map")
    b.add_argument("-o", "--output", required=True, help="map folder to create")
    b.set_defaults(func=_cmd_build_map)

    from vizloc.scorers import SCORER_NAMES

    loc = sub.add_parser("localize", help="localize a query drive against a map")
    loc.add_argument("--map", required=True, help="map folder from build-map")
    loc.add_argument("query", help="query video file or image folder")
    loc.add_argument(
        "--truth",
        default=None,
        help="'index' (query frame i = reference frame i), a correspondence table (CSV with a "
        "frame,ref_frame header, or VPR-Bench's ground_truth_new.npy), or a track file (CSV, "
        "GPX) of the query drive",
    )
    loc.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="error tolerance: frames (index 2, table 2, .npy 0.5) or metres (track 5)",
    )
    loc.add_argument(
        "--odometry", default=None, help="speed CSV (t_s,speed_mps) of the query drive"
    )
    loc.add_argument(
        "--scorer", choices=SCORER_NAMES, default=None, help="image scorer (default combined)"
    )
    loc.add_argument("--particles", type=int, default=None, help="particles (default 2000)")
    loc.add_argument("--seed", type=int, default=0)
    frames_args(loc)
    config_arg(loc, "localize")
    checkpoint_args(loc)
    loc.add_argument("-o", "--output", required=True, help="run folder to create")
    loc.set_defaults(func=_cmd_localize)

    res = sub.add_parser(
        "resume", help="go on with an interrupted `vizloc localize` run from its checkpoint"
    )
    res.add_argument(
        "run_dir", help="the run folder given to localize -o (or its .NAME.partial folder)"
    )
    checkpoint_args(res)
    res.set_defaults(func=_cmd_resume)

    ev = sub.add_parser("eval", help="the accuracy tables on the public datasets")
    ev.add_argument(
        "--data-dir",
        default=None,
        help="datasets folder (default: $VIZLOC_DATASETS or ../shared/data)",
    )
    ev.add_argument("--quick", action="store_true", help="shorter sequences")
    ev.add_argument("--markdown", default=None, help="also write the table to this file")
    ev.add_argument(
        "--readme", default=None, help="replace the table between markers in this README"
    )
    ev.set_defaults(func=_cmd_eval)

    cf = sub.add_parser("config", help="print the default configuration as TOML")
    cf.add_argument(
        "--defaults", action="store_true", help="print the defaults (the default action)"
    )
    cf.add_argument("--check", default=None, help="check a config file instead and say ok")
    cf.set_defaults(func=_cmd_config)

    d = sub.add_parser("demo", help="generate a drive, build its map, localize, report")
    d.add_argument("-o", "--output", default="vizloc-demo", help="demo folder")
    d.add_argument("--serve", action="store_true", help="open the dashboard on the demo instead")
    d.add_argument("--host", default=None, help="dashboard interface (default 127.0.0.1)")
    d.add_argument("--port", type=int, default=None, help="dashboard port (default 8000)")
    d.set_defaults(func=_cmd_demo)

    sv = sub.add_parser(
        "serve", help="the web dashboard (FastAPI + viser), settings from VIZLOC_* too"
    )
    sv.add_argument("--host", default=None, help="interface (default 127.0.0.1: loopback only)")
    sv.add_argument("--port", type=int, default=None, help="API and pages port (default 8000)")
    sv.add_argument(
        "--viser-port", type=int, default=None, help="viser port (default 8080; moves if busy)"
    )
    sv.add_argument("--data-dir", default=None, help="data folder (catalogue, sources, maps, runs)")
    sv.add_argument(
        "--token",
        default=None,
        help="access token (default VIZLOC_TOKEN; off loopback one is generated and printed)",
    )
    sv.add_argument(
        "--demo", default=None, help="a `vizloc synth` folder to seed an empty data folder with"
    )
    sv.set_defaults(func=_cmd_serve)

    for module in ("vizloc.cli_synth", "vizloc.cli_slam"):
        try:
            mod = __import__(module, fromlist=["add_parser"])
        except ImportError as exc:  # pragma: no cover - only while a module is being written
            if exc.name != module:
                raise
            continue
        mod.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except VizlocError as exc:
        print(f"vizloc: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        where = f": {exc.filename}" if exc.filename else ""
        print(f"vizloc: error: the disk is full{where} ({exc.strerror})", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        # a run says where it stopped and how to go on; anything else leaves nothing behind
        reason = str(exc) or "interrupted (nothing half-written was left behind)"
        print(f"vizloc: {reason}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
