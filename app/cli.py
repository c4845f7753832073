"""The web commands of ``vizloc``: ``vizloc serve`` and ``vizloc demo --serve``.

The library's command line (:mod:`vizloc.cli.main`) finds this module through the
``vizloc.commands`` entry point (``pyproject.toml``) and hands it its sub-parsers, so the
library never imports the web layer: without ``app`` installed those two are simply absent.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.serve import serve, serve_demo
from app.settings import Settings


def _given(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def _cmd_serve(args: argparse.Namespace) -> int:
    settings = Settings(**_given(args, "host", "port", "viser_port", "data_dir", "token"))
    serve(settings, demo_drive=None if args.demo is None else Path(args.demo))
    return 0


def _serve_demo(root: Path, args: argparse.Namespace) -> int:
    print(
        "vizloc demo: opening the dashboard on the demo (the first start generates the drive, ~1 min)…"
    )
    serve_demo(root, Settings(**_given(args, "host", "port")))
    return 0


def register(sub: Any) -> None:
    """Add ``serve`` to the ``vizloc`` sub-parsers and give ``demo`` its ``--serve``."""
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
    demo = sub.choices.get("demo")
    if demo is not None:
        demo.set_defaults(serve_demo=_serve_demo)
