"""``python -m app [--host H] [--port P] [--viser-port V] [--data-dir D] [--token T] [--demo DIR]``.

Flags override the ``VIZLOC_*`` environment variables (see :mod:`app.settings`). ``--demo DIR``
generates the demo drive in ``DIR/drive`` on first use and serves it with a seeded catalogue.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.serve import serve, serve_demo
from app.settings import Settings

TOKEN_HELP = (
    "access token (default VIZLOC_TOKEN; off loopback one is generated and printed); "
    "prefer VIZLOC_TOKEN: a flag is visible in ps"
)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m app", description="the vizloc dashboard")
    p.add_argument("--host", help="interface (default 127.0.0.1: loopback only)")
    p.add_argument("--port", type=int, help="API and pages port (default 8000)")
    p.add_argument("--viser-port", type=int, help="3-D view port (default 8080)")
    p.add_argument("--data-dir", type=Path, help="data folder (default vizloc-data)")
    p.add_argument("--token", help=TOKEN_HELP)
    p.add_argument("--demo", type=Path, metavar="DIR", help="serve the generated demo from DIR")
    args = p.parse_args(argv)
    given: dict[str, Any] = {
        k: v
        for k, v in {
            "host": args.host,
            "port": args.port,
            "viser_port": args.viser_port,
            "data_dir": args.data_dir,
            "token": args.token,
        }.items()
        if v is not None
    }
    settings = Settings(**given)
    if args.demo is not None:
        serve_demo(args.demo, settings)
    else:
        serve(settings)


if __name__ == "__main__":
    main()
