"""Why query frames are described in a child process: PyAV's decode rate with a busy thread.

    python bench/decode_gil.py [--cache DIR]

Decodes the bench's 3-minute 640×480 H.264 query video (made by bench/localize.py, cached in
``--cache``) three ways, in one run: alone; with a pure-Python loop spinning on another thread
of the same process (what a filter that makes many small NumPy calls looks like to the GIL);
and with that loop in a child process. Prints frames/s and the ratios to alone.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from localize import decode_fps, prepare

SPIN = "import time\nend = time.monotonic() + float(__import__('sys').argv[1])\nx = 0\nwhile time.monotonic() < end:\n    x += 1\n"


def with_thread(video: Path) -> float:
    stop = threading.Event()

    def spin() -> None:
        x = 0
        while not stop.is_set():
            x += 1

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        return decode_fps(video)
    finally:
        stop.set()
        th.join()


def with_process(video: Path) -> float:
    proc = subprocess.Popen([sys.executable, "-c", SPIN, "600"])
    try:
        return decode_fps(video)
    finally:
        proc.kill()
        proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=".vizloc-cache/bench")
    args = ap.parse_args()
    drive, _ = prepare(Path(args.cache), 180.0)
    video = drive / "query.mp4"
    alone = decode_fps(video)
    thread = with_thread(video)
    proc = with_process(video)
    print(f"decode alone: {alone:.0f} frames/s")
    print(f"with a Python loop on a thread: {thread:.0f} frames/s ({thread / alone:.2f} of alone)")
    print(
        f"with a Python loop in a child process: {proc:.0f} frames/s ({proc / alone:.2f} of alone)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
