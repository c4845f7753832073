"""``vizloc clip`` and ``vizloc bundle``: a run folder's video clip and offline bundle (glue only).

    vizloc clip RUN_DIR [--from K] [--to L] [--fps F] [--layout present|panels] -o OUT.mp4
    vizloc bundle RUN_DIR [--fps F] -o OUT.zip

Both write under a temporary name and rename at the end (an error or a Ctrl-C leaves nothing).
The bundle's ``.viser`` recording needs the dashboard's viser scene: a package that provides one
registers it under the ``vizloc.recorders`` entry point (the dashboard, ``app.recording``);
without it the bundle says in its manifest that the recording is absent.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from vizloc.errors import InputError
from vizloc.media.bundle import Recorder, write_bundle
from vizloc.media.clip import DEFAULT_FPS, LAYOUTS, clip_range, write_clip
from vizloc.run.store import RunStore


def _store(run_dir: str) -> RunStore:
    p = Path(run_dir)
    if not (p / "store").is_dir():
        raise InputError(p, "not a run folder (no store/ inside)")
    return RunStore.open(p / "store")


def _printer(label: str, total: int) -> Any:
    def progress(i: int) -> None:
        if i == total or i % 25 == 0:
            end = "\n" if i == total else "\r"
            print(f"{label}: frame {i}/{total}", end=end, file=sys.stderr, flush=True)

    return progress


def _cmd_clip(args: argparse.Namespace) -> int:
    store = _store(args.run_dir)
    active = store.meta.get("status") == "running"
    clip = clip_range(len(store), args.first, args.last, args.fps, args.layout, active)
    n = write_clip(store, clip, args.output, _printer("clip", clip.frames))
    print(f"clip: {n} frames (steps {clip.first}–{clip.last}) at {clip.fps:g} fps -> {args.output}")
    return 0


def recorder() -> tuple[Recorder | None, str]:
    """The ``.viser`` recorder a package registered (``vizloc.recorders``), or why there is none."""
    for ep in entry_points(group="vizloc.recorders"):
        try:
            found: Recorder = ep.load()
        except ImportError as exc:
            return None, f"the 3-D recorder {ep.value} cannot be loaded ({exc})"
        return found, ""
    return None, "no 3-D recorder: the dashboard (app) is not installed"


def _cmd_bundle(args: argparse.Namespace) -> int:
    store = _store(args.run_dir)
    record, why = (None, "left out (--no-recording)") if args.no_recording else recorder()
    run_dir = Path(args.run_dir).resolve()
    total = len(store)
    manifest = write_bundle(
        store,
        args.output,
        run_dir.name,
        exports_dir=run_dir,
        recorder=record,
        recorder_absent=why,
        fps=args.fps,
        progress=_printer("bundle clip", total),
    )
    rec = manifest["recording"]
    note = (
        f"recording {rec['frames']} frames" if "file" in rec else f"no recording: {rec['absent']}"
    )
    print(f"bundle: {total} steps, {len(manifest['files'])} files, {note} -> {args.output}")
    return 0


def add_parsers(sub: Any) -> None:
    """Register ``clip`` and ``bundle`` on the ``vizloc`` sub-parsers."""
    c = sub.add_parser("clip", help="an H.264 MP4 of a run's steps (one frame per step)")
    c.add_argument("run_dir", help="a run folder (vizloc localize / slam -o)")
    c.add_argument("--from", dest="first", type=int, default=None, help="first step (default 0)")
    c.add_argument(
        "--to",
        dest="last",
        type=int,
        default=None,
        help="last step, included (default: the newest)",
    )
    c.add_argument(
        "--fps",
        type=float,
        default=DEFAULT_FPS,
        help=f"frames (steps) per second (default {DEFAULT_FPS:g})",
    )
    c.add_argument(
        "--layout", choices=LAYOUTS, default="present", help="present (for an audience) or panels"
    )
    c.add_argument("-o", "--output", required=True, help="the MP4 file to write")
    c.set_defaults(func=_cmd_clip)

    b = sub.add_parser(
        "bundle", help="a zip with an offline player, the clip, the 3-D recording and a manifest"
    )
    b.add_argument("run_dir", help="a finished run folder")
    b.add_argument(
        "--fps",
        type=float,
        default=DEFAULT_FPS,
        help=f"the clip's frames per second (default {DEFAULT_FPS:g})",
    )
    b.add_argument("--no-recording", action="store_true", help="leave the .viser recording out")
    b.add_argument("-o", "--output", required=True, help="the zip file to write")
    b.set_defaults(func=_cmd_bundle)
