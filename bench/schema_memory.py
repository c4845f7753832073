"""The dashboard server's memory under schemathesis (issue #17: one server sat at 642 MB RSS).

Seeds a data folder through the API (two generated drives with tracks, a built map, a
finished run), starts ``vizloc serve`` on it as its own process (loopback, viser off), runs
the schemathesis CLI against its ``/openapi.json`` (``--examples`` per operation, 2 workers,
a fixed seed, the 5xx check) and samples the server's RSS every 0.5 s. Prints one JSON line:
RSS at start, peak and end, anonymous memory, threads and open descriptors at the end.

    python bench/schema_memory.py --examples 50
    MALLOC_ARENA_MAX=2 python bench/schema_memory.py --examples 50   # glibc: two arenas

Bounded in time (``--timeout-s``); all traffic is to 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from helpers import wait_status  # noqa: E402

from app.settings import Settings  # noqa: E402
from app.testing import LiveServer, free_port  # noqa: E402
from vizloc.synth.drive import SynthConfig, generate_drive  # noqa: E402


def seed(data: Path, drive: Path) -> None:
    generate_drive(
        drive, SynthConfig(duration_s=6, fps=6, width_px=128, height_px=96, render_scale=0.5)
    )
    with (
        LiveServer(Settings(data_dir=data, viser=False)) as srv,
        httpx.Client(base_url=srv.url, timeout=60) as api,
    ):
        ids = []
        for name in ("map", "query"):
            files = {
                "file": (f"{name}.mp4", (drive / f"{name}.mp4").read_bytes()),
                "track": (f"{name}_track.csv", (drive / f"{name}_track.csv").read_bytes()),
            }
            res = api.post("/api/sources", files=files)
            assert res.status_code == 201, res.text
            ids.append(res.json()["id"])
        m = api.post("/api/maps", json={"source_id": ids[0]}).json()
        wait_status(api, f"/api/maps/{m['id']}", "done")
        body = {"map_id": m["id"], "query_id": ids[1], "n_particles": 200}
        wait_status(api, f"/api/runs/{api.post('/api/runs', json=body).json()['id']}", "done")


def status_mb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) // 1024
    raise KeyError(field)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=50, help="schemathesis -n (per operation)")
    ap.add_argument("--timeout-s", type=float, default=1500)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="vizloc-schema-memory-"))
    try:
        data = work / "data"
        seed(data, work / "drive")
        port = free_port()
        env = {**os.environ, "VIZLOC_VISER": "false", "VIZLOC_MAX_UPLOAD_MB": "64"}
        cmd = [sys.executable, "-m", "vizloc.cli", "serve", "--port", str(port)]
        srv = subprocess.Popen(
            [*cmd, "--data-dir", str(data)],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 60
            while True:
                assert srv.poll() is None, "the server exited at start-up"
                assert time.monotonic() < deadline, "the server did not start"
                try:
                    httpx.get(f"http://127.0.0.1:{port}/api/config", timeout=2)
                    break
                except httpx.TransportError:
                    time.sleep(0.2)
            samples: list[int] = []
            done = threading.Event()

            def sample() -> None:
                while not done.is_set():
                    samples.append(status_mb(srv.pid, "VmRSS"))
                    done.wait(0.5)

            sampler = threading.Thread(target=sample)
            sampler.start()
            st = subprocess.run(
                [
                    str(Path(sys.executable).with_name("schemathesis")),
                    "run",
                    f"http://127.0.0.1:{port}/openapi.json",
                    "-n",
                    str(args.examples),
                    "--request-timeout",
                    "30",
                    "--seed",
                    "1",
                    "-w",
                    "2",
                    "--checks",
                    "not_a_server_error",
                ],
                cwd=work,
                capture_output=True,
                text=True,
                timeout=args.timeout_s,
            )
            done.set()
            sampler.join()
            rollup = Path(f"/proc/{srv.pid}/smaps_rollup").read_text().splitlines()
            anon = next(line for line in rollup if line.startswith("Anonymous:"))
            out = {
                "examples": args.examples,
                "malloc_arena_max": os.environ.get("MALLOC_ARENA_MAX"),
                "rss_start_mb": samples[0],
                "rss_peak_mb": max(samples),
                "rss_end_mb": samples[-1],
                "anonymous_mb": int(anon.split()[1]) // 1024,
                "threads": len(os.listdir(f"/proc/{srv.pid}/task")),
                "descriptors": len(os.listdir(f"/proc/{srv.pid}/fd")),
                "schemathesis_exit": st.returncode,
            }
            print(json.dumps(out))
        finally:
            srv.terminate()
            srv.wait(30)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
