"""Binding a tab's 3-D view to a run's step: ``PUT /api/views/{id}/run``, visual and PF-SLAM.

    .venv/bin/python bench/views.py [--log carmen_2d_laser/aces-corrected.log.gz] [--moves 100]
                                    [--grid-every 10] [--readme docs/performance.md]

A real server (``python -m app`` with viser on) over an 80 s generated drive (a visual run of
its query, 2,000 particles, :func:`serve.served_drive`'s drive) and a CARMEN log from
``$VIZLOC_DATASETS`` (a PF-SLAM run, 30 particles). A view is made (``POST /api/views``, camera
``follow``) and a client bound to it: a socket through the dashboard's proxy
(``/viser/views/<id>``) speaking viser's protocol, as the page's iframe does, reading every
message viser sends it. Then, one request after the other, ``--moves`` PUTs to random steps
(scrubbing) and ``--moves`` PUTs to consecutive steps from a random one (playing): each from
the request to its answer (the step drawn into the client's scene: the messages queued for
the socket), and the bytes viser sent the client per step.

The same runs are measured on two servers, one after the other, on the same data folder:
``VIZLOC_SCENE_GRID_EVERY=1`` (the SLAM grid image rebuilt and sent on every step, as before)
and ``--grid-every`` (the grid of every that many steps, :mod:`app.scene_slam`); the ratios
are after / before, within this one run. The machine's load average is printed beside them.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import msgspec
import numpy as np
import viser
from readme_table import emit
from serve import ServerProcess, prepare, wait_done
from websockets.sync.client import connect

from app.testing import free_port, viser_camera_message
from vizloc.io.datasets import datasets_root
from vizloc.synth.drive import SynthConfig, generate_drive

CAMERA = viser_camera_message(1280, 720)
PARTICLES = 2_000
SLAM_PARTICLES = 30


class ViewClient:
    """viser's client of one view, through the proxy: counts the bytes it is sent."""

    def __init__(self, base_url: str, view_id: str) -> None:
        url = base_url.replace("http://", "ws://") + f"/viser/views/{view_id}"
        self.ws = connect(
            url,
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=20,
        )
        self.ws.send(msgspec.msgpack.encode(CAMERA))
        self.received = 0
        self.thread = threading.Thread(target=self._drain, daemon=True)
        self.thread.start()

    def _drain(self) -> None:
        try:
            for msg in self.ws:
                self.received += len(msg)
        except Exception:  # closed
            return

    def close(self) -> None:
        self.ws.close()
        self.thread.join(10)


def settle(client: ViewClient, quiet_s: float = 0.3, limit_s: float = 10.0) -> None:
    """Wait until viser has sent the client nothing for ``quiet_s`` seconds."""
    deadline = time.monotonic() + limit_s
    last, since = client.received, time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.02)
        if client.received != last:
            last, since = client.received, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return


def bind(api: httpx.Client, url: str) -> tuple[str, ViewClient]:
    view = api.post("/api/views", json={"camera": "follow"})
    view.raise_for_status()
    vid = view.json()["id"]
    client = ViewClient(url, vid)
    deadline = time.monotonic() + 30
    while not api.get(f"/api/views/{vid}").json()["connected"]:
        if time.monotonic() > deadline:
            raise RuntimeError("the view's client did not connect")
        time.sleep(0.05)
    return vid, client


def put_steps(
    api: httpx.Client, vid: str, client: ViewClient, run_id: str, steps: list[int]
) -> dict[str, Any]:
    """PUT each step, one after the other: latencies (ms) and bytes sent to the client each."""
    lat, sent = [], []
    for k in steps:
        before = client.received
        t = time.perf_counter()
        r = api.put(f"/api/views/{vid}/run", json={"run_id": run_id, "step": int(k)})
        lat.append((time.perf_counter() - t) * 1e3)
        r.raise_for_status()
        settle(client, quiet_s=0.05)  # the step's messages arrived: the next one is its own
        sent.append(client.received - before)
    return {"ms": lat, "bytes": sent}


def measure(url: str, runs: dict[str, tuple[str, int]], moves: int, seed: int) -> dict[str, Any]:
    """Scrub and play each run's steps through one bound view."""
    out: dict[str, Any] = {}
    with httpx.Client(base_url=url, timeout=120) as api:
        vid, client = bind(api, url)
        try:
            for name, (rid, n) in runs.items():
                rng = random.Random(seed)
                api.put(f"/api/views/{vid}/run", json={"run_id": rid, "step": 0}).raise_for_status()
                settle(client)  # the run's static layers (map, trails) are sent once
                scrub = [rng.randrange(n) for _ in range(moves)]
                start = rng.randrange(max(1, n - moves))
                play = [min(n - 1, start + i) for i in range(moves)]
                out[name] = {
                    "scrub": put_steps(api, vid, client, rid, scrub),
                    "play": put_steps(api, vid, client, rid, play),
                }
        finally:
            client.close()
    return out


def make_runs(work: Path, log: Path) -> dict[str, tuple[str, int]]:
    """The visual and SLAM runs, computed on a server of their own; {name: (run id, steps)}."""
    drive = work / "drive"
    generate_drive(drive, SynthConfig(duration_s=80, fps=8, width_px=160, height_px=120))
    with (
        ServerProcess(work / "data") as srv,
        httpx.Client(base_url=srv.url, timeout=300) as api,
    ):
        map_id, query_id = prepare(api, drive)
        body = {"map_id": map_id, "query_id": query_id, "truth": "track"}
        vis = api.post("/api/runs", json={**body, "n_particles": PARTICLES})
        vis.raise_for_status()
        src = api.post(f"/api/sources?filename={log.name}", content=log.read_bytes())
        src.raise_for_status()
        body = {"kind": "slam", "source_id": src.json()["id"], "n_particles": SLAM_PARTICLES}
        slam = api.post("/api/runs", json=body)
        slam.raise_for_status()
        v = wait_done(api, f"/api/runs/{vis.json()['id']}")
        s = wait_done(api, f"/api/runs/{slam.json()['id']}")
    return {"visual": (v["id"], int(v["steps"])), "slam": (s["id"], int(s["steps"]))}


def _p(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def table(
    res: dict[int, dict[str, Any]],
    every: int,
    runs: dict[str, tuple[str, int]],
    log: str,
    moves: int,
    load: tuple[float, float, float],
) -> list[str]:
    before, after = res[1], res[every]
    lines = [
        "Produced by `python bench/views.py --readme docs/performance.md` on this project's "
        f"2-core machine (load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the "
        f"end): a visual run of {runs['visual'][1]:,} steps ({PARTICLES:,} particles) and a "
        f"PF-SLAM run of {runs['slam'][1]:,} scans of `{log}` ({SLAM_PARTICLES} particles); "
        f"{moves} PUTs each, one after the other, to one bound view (camera `follow`); "
        f"the SLAM grid of every step (before) vs of every {every} steps (after), two servers "
        "on the same runs.",
        "",
        "| run | moves | before: p50 / p95 ms, kB sent per step | after: p50 / p95 ms, kB "
        "per step | after / before (p50 · kB) |",
        "|---|---|---:|---:|---:|",
    ]
    for name in ("visual", "slam"):
        for mode, label in (("scrub", "random steps"), ("play", "consecutive steps")):
            b, a = before[name][mode], after[name][mode]
            bp50, ap50 = _p(b["ms"], 50), _p(a["ms"], 50)
            bkb, akb = np.mean(b["bytes"]) / 1e3, np.mean(a["bytes"]) / 1e3
            lines.append(
                f"| {name} | {label} | {bp50:.1f} / {_p(b['ms'], 95):.1f} ms, {bkb:.0f} kB "
                f"| {ap50:.1f} / {_p(a['ms'], 95):.1f} ms, {akb:.0f} kB "
                f"| **{ap50 / bp50:.2f}** · {akb / max(bkb, 1e-9):.2f} |"
            )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default="carmen_2d_laser/aces-corrected.log.gz")
    ap.add_argument("--moves", type=int, default=100, help="PUTs per run and mode")
    ap.add_argument("--grid-every", type=int, default=10, help="the SLAM grid policy measured")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--readme", default=None, help="put the table between its markers")
    args = ap.parse_args()
    log = datasets_root() / args.log
    with tempfile.TemporaryDirectory(prefix="vizloc-bench-views-") as tmp:
        work = Path(tmp)
        print("computing a visual and a SLAM run…", file=sys.stderr)
        runs = make_runs(work, log)
        res: dict[int, dict[str, Any]] = {}
        for every in (1, args.grid_every):
            env = {
                "VIZLOC_VISER": "true",
                "VIZLOC_VISER_PORT": str(free_port()),
                "VIZLOC_SCENE_GRID_EVERY": str(every),
            }
            with ServerProcess(work / "data", env=env) as srv:
                print(f"grid every {every}: binding a view, PUTs…", file=sys.stderr)
                res[every] = measure(srv.url, runs, args.moves, args.seed)
    lines = table(res, args.grid_every, runs, args.log, args.moves, os.getloadavg())
    emit(lines, args.readme, "bench-views")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
