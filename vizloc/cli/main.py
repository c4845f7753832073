"""The ``vizloc`` command line: glue only, every command calls the library.

    vizloc build-map SOURCE [--track FILE | --spacing-m X] [--keyframe-spacing-m X]
                     [--config FILE.toml] -o MAP_DIR
    vizloc localize --map MAP_DIR QUERY [--truth FILE | --truth index] [--tolerance X]
                    [--scorer NAME] [--n-particles N] [--config FILE.toml] [--seed S]
                    [--checkpoint-every N] -o RUN_DIR
    vizloc config [--defaults | --check FILE.toml]
    vizloc resume RUN_DIR [--checkpoint-every N]
    vizloc sweep SPEC.toml -o SWEEP_DIR [--address ADDR] [--max-parallel N]
    vizloc fork RUN_DIR --step K [--config FILE.toml] [--set KEY=VALUE ...] -o NEW_RUN
    vizloc eval [--data-dir DIR] [--quick] [--markdown FILE] [--readme FILE ...]
    vizloc synth -o DIR
    vizloc slam LOG [--n-particles N] [--seed S] -o RUN_DIR
    vizloc demo [-o DIR] [--serve]
    vizloc clip RUN_DIR [--from K] [--to L] [--fps F] [--layout present|panels] -o OUT.mp4
    vizloc bundle RUN_DIR [--fps F] [--no-recording] -o OUT.zip
    vizloc serve …    (registered by the dashboard, ``app.cli``)

Errors in the input (a file, a line, a parameter) print ``vizloc: error: …`` and exit with 2.
"""

from __future__ import annotations

import argparse
import errno
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from vizloc import __version__
from vizloc.cli import fork as cli_fork
from vizloc.cli import media as cli_media
from vizloc.cli import slam as cli_slam
from vizloc.cli import sweep as cli_sweep
from vizloc.cli import synth as cli_synth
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
    from vizloc.route.configfile import load_section
    from vizloc.route.keyframes import ASSUMED_SPACING_M, BuildProgress, MapBuildConfig, build_map

    base = load_section(args.config, "map", MapBuildConfig())
    names = ["keyframe_spacing_m", "keyframe_every", "spacing_m", "min_texture", "fps"]
    names += ["start", "stop", "stride"]
    cfg = replace(base, **_given(args, names))
    if args.track is None and cfg.spacing_m is None:
        print(
            f"vizloc: warning: {args.source} has no track and no --spacing-m: its frames are "
            f"assumed {ASSUMED_SPACING_M:g} m apart along a straight line (give --track FILE "
            "or --spacing-m X)",
            file=sys.stderr,
        )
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


def _step_printer(label: str) -> tuple[Callable[[dict[str, Any]], None], Callable[..., None]]:
    """``(progress of a step record, the printer)`` of a run of any kind."""
    show = _progress_printer(label)

    def progress(rec: dict[str, Any]) -> None:
        text = f"step {rec['step']}"
        if "estimate_s_m" in rec:
            text += f", s = {rec['estimate_s_m']:.1f} m, spread {rec['spread_m']:.1f} m"
        if rec.get("error") is not None:
            text += f", error {rec['error']:.2f}"
        show(text)

    return progress, show


def _run_summary(m: dict[str, Any], out: Path | str) -> str:
    if "scans" in m:  # a SLAM run
        ate = m.get("ate_rmse_m")
        summary = f"{m['scans']} scans at {m.get('scans_per_s', 0):.1f} scans/s"
        return summary + ("" if ate is None else f", ATE {ate:.3f} m") + f" -> {out}"
    summary = f"{m['frames']} frames at {m.get('frames_per_s', 0):.1f} frames/s"
    if m.get("error_unit"):
        frac = m.get("fraction_within_tolerance_after_convergence")
        summary += (
            f", converged at frame {m.get('converged_at_frame')}, "
            f"{100 * (frac or 0):.1f} % within ±{m['tolerance']} {m['error_unit']} after convergence"
        )
    return summary + f" -> {out}"


def _checkpoint_policy(args: argparse.Namespace) -> Any:
    from vizloc.run.driver import CheckpointPolicy

    return CheckpointPolicy(every=args.checkpoint_every, min_s=args.checkpoint_min_s)


def _cmd_localize(args: argparse.Namespace) -> int:
    from vizloc.route.configfile import load_section
    from vizloc.route.engine import LocalizeConfig
    from vizloc.route.run import VisualRun
    from vizloc.run.folder import run_in_folder

    base = load_section(args.config, "localize", LocalizeConfig())
    fcfg = replace(base.filter, **_given(args, ("n_particles",)))
    given = _given(
        args, ("scorer", "fps", "start", "stop", "stride", "query_scale", "query_aspect")
    )
    cfg = replace(base, filter=fcfg, **given)
    cfg.validate()
    progress, show = _step_printer("localize")
    policy = _checkpoint_policy(args)
    run = VisualRun(args.map, args.query, cfg, args.truth, args.tolerance, args.odometry, args.seed)
    m = run_in_folder(run, args.output, policy, progress)
    show(_run_summary(m, args.output), final=True)
    return 0


def _cmd_resume(args: argparse.Namespace) -> int:
    from vizloc.run.resume import resume_in_folder

    progress, show = _step_printer("resume")
    m, out = resume_in_folder(
        args.run_dir,
        on_step=progress,
        checkpoints=_checkpoint_policy(args),
        note=lambda text: print(f"resume: {text}", file=sys.stderr, flush=True),
    )
    show(_run_summary(m, out), final=True)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from vizloc.route.evaluate import run_eval

    run_eval(data_dir=args.data_dir, quick=args.quick, markdown=args.markdown, readme=args.readme)
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    from vizloc.route.configfile import defaults_toml, load_section, sections

    if args.check is not None:
        for name, cls in sections().items():
            load_section(args.check, name, cls())
        print(f"{args.check}: ok")
        return 0
    print(defaults_toml(), end="")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.serve:
        serve_demo = getattr(args, "serve_demo", None)
        if serve_demo is None:
            raise VizlocError(
                "--serve: the dashboard is not installed (its `app` package registers it)"
            )
        return int(serve_demo(Path(args.output), args))
    from vizloc.synth.demo import run_demo

    run_demo(Path(args.output))
    return 0


def _register_plugins(sub: Any) -> None:
    """Commands of other packages (the dashboard's ``serve``), by ``vizloc.commands`` entry
    point: each is a function that takes the sub-parsers."""
    for ep in entry_points(group="vizloc.commands"):
        ep.load()(sub)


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

    from vizloc.route.preprocess import TEXTURE_MIN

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

    from vizloc.route.scoring import SCORER_NAMES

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
    loc.add_argument(
        "--n-particles", "--particles", type=int, default=None, help="particles (default 2000)"
    )
    loc.add_argument(
        "--query-scale",
        type=float,
        default=None,
        help="the query camera's scale relative to the map's, if known: 0.92 undoes an 8 %% crop "
        "(default 1; combined scorer)",
    )
    loc.add_argument(
        "--query-aspect",
        default=None,
        metavar="{fit,stretch}",
        help="a query of another aspect ratio than the map's frames: fit (default) takes it to "
        "share the map camera's horizontal field of view and crops or mirrors rows to the map's "
        "aspect; stretch resizes it as it is",
    )
    loc.add_argument("--seed", type=int, default=0)
    frames_args(loc)
    config_arg(loc, "localize")
    checkpoint_args(loc)
    loc.add_argument("-o", "--output", required=True, help="run folder to create")
    loc.set_defaults(func=_cmd_localize)

    res = sub.add_parser(
        "resume",
        help="go on with an interrupted `vizloc localize` or `vizloc slam` run from its checkpoint",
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
        "--readme",
        action="append",
        help="write the tables between this file's eval / eval-summary markers (repeatable)",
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

    cli_slam.add_parser(sub)
    cli_fork.add_parser(sub)
    cli_sweep.add_parser(sub)
    cli_synth.add_parser(sub)
    cli_media.add_parsers(sub)
    _register_plugins(sub)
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
