"""Speed of the dashboard server, as ratios and percentiles measured in one run.

    .venv/bin/python bench/serve.py [--upload-mb 1024] [--fetches 400] [--readme docs/performance.md]

The bench starts a real server itself (``python -m app`` in a subprocess: uvicorn on a free
loopback port, viser off, a fresh data folder in a temp dir) and stops it at the end.

1. Step-fetch latency at random scrub positions on a 10,000-step run with 2,000 particles:
   p50 / p95 / p99 of ``GET /api/runs/{id}/steps/{k}`` with and without the particles, and of
   ``.../steps/{k}/particles.bin``, one keep-alive client. The run's RunStore is written
   directly with real engine records (those of the run in 3., cycled and renumbered) and
   catalogued in the data folder the server serves. Goal: p95 ≤ 20 ms.
2. Upload throughput of a large file (random bytes, ``--upload-mb``) through the raw
   streaming route ``POST /api/sources?filename=…`` against ``shutil.copyfile`` of the same
   file on the same disk (best of two rounds each). The file is not a video: the server
   streams it to ``uploads/``, probes it, replies 422 and deletes it, so what is measured is
   the streaming path plus the validation that rejects it. The server's RSS is sampled every
   10 ms during the upload (flat memory: peak − before). For context, the same file to a bare
   uvicorn ASGI app that only writes the body (:data:`BARE_APP`): the HTTP stack's ceiling.
   The client is ``socket.sendfile`` (next to no CPU). Goal: ratio ≥ 0.5.
3. Live delivery: a real run (generated drive, 2,000 particles, no delay between steps)
   followed over ``WS /api/runs/{id}/live`` from its creation; steps/s received (first to last
   step message) against steps/s the job computed (its loop time in the store's meta).
   Goal: ratio ≥ 0.9 and every step delivered.
"""

from __future__ import annotations

import argparse
import http.client
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
from websockets.sync.client import connect

from app.catalog import Catalog, new_id
from app.testing import free_port, vm_kb
from vizloc.errors import VizlocError
from vizloc.route.evaluate import replace_between_markers
from vizloc.run.folder import STORE_DIR
from vizloc.run.store import RunStore
from vizloc.synth.drive import SynthConfig, generate_drive

ROOT = Path(__file__).resolve().parent.parent
MARK_START = "<!-- bench-serve:start -->"
MARK_END = "<!-- bench-serve:end -->"
CHUNK = 1 << 20  # upload / file generation chunk [bytes]
START_TIMEOUT_S = 60.0
JOB_TIMEOUT_S = 300.0


# A bare ASGI app that writes a request body to argv[2]: the ceiling of uvicorn's body path.
BARE_APP = """
import sys, uvicorn
async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    with open(sys.argv[2], "wb") as out:
        more = True
        while more:
            msg = await receive()
            out.write(msg.get("body", b""))
            more = msg.get("more_body", False)
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b""})
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning")
"""


class ServerProcess:
    """``python -m app`` on a free loopback port (viser off unless ``env`` turns it on),
    terminated on exit.

    With ``bare_out``, the server is :data:`BARE_APP` writing each body to that file instead.
    """

    def __init__(
        self, data_dir: Path, bare_out: Path | None = None, env: dict[str, str] | None = None
    ) -> None:
        self.data_dir = data_dir
        self.bare_out = bare_out
        self.env = {"VIZLOC_VISER": "false", **(env or {})}
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def __enter__(self) -> ServerProcess:
        cmd = [sys.executable, "-m", "app", "--port", str(self.port)]
        cmd += ["--data-dir", str(self.data_dir)]
        ready = "/api/sources"
        if self.bare_out is not None:
            cmd = [sys.executable, "-c", BARE_APP, str(self.port), str(self.bare_out)]
            ready = "/"
        env = {**os.environ, **self.env}
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__(None, None, None)
                raise RuntimeError("the server did not start")
            try:
                if httpx.get(self.url + ready, timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                time.sleep(0.1)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def wait_done(api: httpx.Client, url: str) -> dict[str, Any]:
    """The job at ``url`` once done; RuntimeError if it failed, was interrupted or timed out."""
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while True:
        body: dict[str, Any] = api.get(url).json()
        if body["status"] in ("done", "failed", "interrupted"):
            if body["status"] != "done":
                raise RuntimeError(f"{url}: {body['status']} ({body.get('error')})")
            return body
        if time.monotonic() > deadline:
            raise RuntimeError(f"{url}: still {body['status']} after {JOB_TIMEOUT_S:g} s")
        time.sleep(0.1)


def prepare(api: httpx.Client, drive: Path) -> tuple[str, str]:
    """Upload the generated drive's map and query videos, build the map; (map id, query id)."""
    files = {
        "file": ("map.mp4", (drive / "map.mp4").read_bytes(), "video/mp4"),
        "track": ("map_track.csv", (drive / "map_track.csv").read_bytes(), "text/csv"),
    }
    m = api.post("/api/sources", files=files)
    m.raise_for_status()
    q = api.post(
        "/api/sources",
        params={"filename": "query.mp4"},
        content=(drive / "query.mp4").read_bytes(),
    )
    q.raise_for_status()
    qid = q.json()["id"]
    t = api.put(
        f"/api/sources/{qid}/track",
        params={"filename": "query_track.csv"},
        content=(drive / "query_track.csv").read_bytes(),
    )
    t.raise_for_status()
    kmap = api.post("/api/maps", json={"source_id": m.json()["id"]})
    kmap.raise_for_status()
    mid = kmap.json()["id"]
    wait_done(api, f"/api/maps/{mid}")
    return mid, qid


@dataclass(frozen=True)
class Served:
    """A bench server over a generated drive, the drive's map built and its query uploaded."""

    work: Path  # the temp folder (drive/, data/), removed on exit
    srv: ServerProcess
    api: httpx.Client
    map_id: str
    query_id: str


@contextmanager
def served_drive(prefix: str) -> Iterator[Served]:
    """An 80 s generated drive in a temp folder, a server on it and a client (:func:`prepare`)."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        work = Path(tmp)
        print("generating a drive…", file=sys.stderr)
        drive = work / "drive"
        generate_drive(drive, SynthConfig(duration_s=80, fps=8, width_px=160, height_px=120))
        with (
            ServerProcess(work / "data") as srv,
            httpx.Client(base_url=srv.url, timeout=120) as api,
        ):
            print(f"server pid {srv.pid} on {srv.url}; building the map…", file=sys.stderr)
            map_id, query_id = prepare(api, drive)
            yield Served(work, srv, api, map_id, query_id)


def write_readme(readme: Path | None, text: str, start: str, end: str) -> int:
    """Put ``text`` between the markers of ``readme`` (if given); the exit status (0 or 1)."""
    if readme is not None:
        try:
            replace_between_markers(readme, text, start, end)
        except VizlocError as exc:
            print(f"--readme: {exc}", file=sys.stderr)
            return 1
    return 0


def live_delivery(
    srv: ServerProcess, api: httpx.Client, map_id: str, query_id: str, particles: int
) -> dict[str, Any]:
    """Start a run and follow it over the live WebSocket; rates of the job and the feed."""
    body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": particles}
    r = api.post("/api/runs", json=body)
    r.raise_for_status()
    rid = r.json()["id"]
    ws_url = srv.url.replace("http://", "ws://") + f"/api/runs/{rid}/live"
    arrivals: list[float] = []
    steps_seen: list[int] = []
    with connect(ws_url, open_timeout=10, close_timeout=10) as ws:
        deadline = time.monotonic() + JOB_TIMEOUT_S
        for raw in ws:
            msg = json.loads(raw)
            if msg["type"] == "step":
                arrivals.append(time.perf_counter())
                steps_seen.append(int(msg["step"]))
            if time.monotonic() > deadline:
                raise RuntimeError("the live feed did not end")
    run = wait_done(api, f"/api/runs/{rid}")
    meta = json.loads((srv.data_dir / "runs" / rid / STORE_DIR / "meta.json").read_text())
    n = int(run["steps"])
    job_rate = n / float(meta["seconds"])
    ws_rate = (len(arrivals) - 1) / max(arrivals[-1] - arrivals[0], 1e-9)
    return {
        "run_id": rid,
        "steps": n,
        "received": len(steps_seen),
        "in_order": steps_seen == list(range(n)),
        "job_steps_per_s": job_rate,
        "ws_steps_per_s": ws_rate,
        "ratio": ws_rate / job_rate,
    }


def write_big_run(data_dir: Path, template_run: str, map_id: str, query_id: str, steps: int) -> str:
    """Catalogue a finished ``steps``-step run whose records are the template's, cycled."""
    template = RunStore.open(data_dir / "runs" / template_run / STORE_DIR)
    records = [dict(template.read(k)) for k in range(len(template))]
    meta = template.meta
    template.close()
    rid = new_id("run")
    catalog = Catalog(data_dir / "catalog.sqlite")
    source = catalog.get_run(template_run)
    assert source is not None
    with RunStore.create(data_dir / "runs" / rid / STORE_DIR, meta) as store:
        for k in range(steps):
            rec = records[k % len(records)]
            rec["step"] = k
            store.append(rec)
        store.update_meta(steps=steps)  # a finished run's metadata counts its steps
    now = time.time()
    catalog.add_run(
        id=rid,
        map_id=map_id,
        query_id=query_id,
        status="done",
        path=str(data_dir / "runs" / rid),
        steps=steps,
        total=steps,
        truth=source["truth"],
        seed=0,
        config=source["config"],
        started_at=now,
        finished_at=now,
    )
    return rid


def percentiles_ms(samples_s: list[float]) -> tuple[float, float, float]:
    p50, p95, p99 = np.percentile(np.array(samples_s) * 1e3, [50, 95, 99])
    return float(p50), float(p95), float(p99)


def fetch_latency(
    api: httpx.Client, run_id: str, steps: int, particles: int, fetches: int, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """p50/p95/p99 [ms] of the three step routes at the same random scrub positions."""
    rng = np.random.default_rng(seed)
    ks = rng.integers(0, steps, size=fetches)
    routes = {
        "JSON step with particles": ("/steps/{k}", {}),
        "JSON step without particles": ("/steps/{k}", {"particles": "false"}),
        "particles.bin": ("/steps/{k}/particles.bin", {}),
    }
    out = {}
    for name, (tail, params) in routes.items():
        url = f"/api/runs/{run_id}" + tail
        for k in ks[:5]:  # warm-up: the map and the store are opened on first use
            api.get(url.format(k=int(k)), params=params).raise_for_status()
        times = []
        for k in ks:
            t0 = time.perf_counter()
            r = api.get(url.format(k=int(k)), params=params)
            times.append(time.perf_counter() - t0)
            r.raise_for_status()
        if tail.endswith(".bin"):
            assert len(r.content) == particles * 12, len(r.content)
        else:
            body = r.json()
            assert body["step"] == int(ks[-1]) and body["n_particles"] == particles
            if params:
                assert body["particles"] is None
            else:
                assert len(body["particles"]["s_m"]) == particles
        out[name] = percentiles_ms(times)
    return out


def make_file(path: Path, size_mb: int, seed: int = 0) -> None:
    """``size_mb`` MiB of random bytes."""
    rng = np.random.default_rng(seed)
    with open(path, "wb") as out:
        for _ in range(size_mb):
            out.write(rng.bytes(CHUNK))
        out.flush()
        os.fsync(out.fileno())  # no writeback of this file competes with the timed writes


class RssSampler:
    """The largest ``VmRSS`` of a process, sampled every ``every_s`` in a thread."""

    def __init__(self, pid: int, every_s: float = 0.01) -> None:
        self.pid = pid
        self.every_s = every_s
        self.peak_kb = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak_kb = max(self.peak_kb, vm_kb(self.pid, "VmRSS"))
            self._stop.wait(self.every_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def post_file(url: str, target: str, path: Path) -> tuple[int, str]:
    """POST ``path`` as a raw body with ``socket.sendfile`` (status, body).

    The client costs next to no CPU (the kernel sends the file, as a browser's native upload
    does), so on these 2 cores the server's ingest is what is timed, not httpx's.
    """
    parsed = urlsplit(url)
    conn = http.client.HTTPConnection(parsed.hostname or "127.0.0.1", parsed.port, timeout=300)
    try:
        conn.putrequest("POST", target)
        conn.putheader("Content-Type", "application/octet-stream")
        conn.putheader("Content-Length", str(path.stat().st_size))
        conn.endheaders()
        assert conn.sock is not None
        with open(path, "rb") as fh:
            conn.sock.sendfile(fh)
        reply = conn.getresponse()
        return reply.status, reply.read().decode()
    finally:
        conn.close()


def upload_vs_copy(
    srv: ServerProcess, api: httpx.Client, work: Path, size_mb: int, rounds: int = 2
) -> dict[str, Any]:
    """Best-of-``rounds`` seconds of a raw streamed upload and of a disk copy of one file."""
    big = work / "big.mp4"
    make_file(big, size_mb)
    copy_s, upload_s, synced_s, bare_s = [], [], [], []
    rss_before_kb, rss_peak_kb = vm_kb(srv.pid, "VmRSS"), 0
    with ServerProcess(work, bare_out=work / "bare.bin") as bare:
        for _ in range(rounds):  # interleaved: copy, bare app, our route
            t0 = time.perf_counter()
            post_file(bare.url, "/", big)
            bare_s.append(time.perf_counter() - t0)
            (work / "bare.bin").unlink()
            t0 = time.perf_counter()
            shutil.copyfile(big, work / "copy.bin")
            copy_s.append(time.perf_counter() - t0)
            fd = os.open(work / "copy.bin", os.O_RDONLY)
            os.fsync(fd)  # the copy's pages reach the disk: the durable-copy time, for context
            os.close(fd)
            synced_s.append(time.perf_counter() - t0)
            (work / "copy.bin").unlink()
            with RssSampler(srv.pid) as rss:
                t0 = time.perf_counter()
                status, reply = post_file(srv.url, f"/api/sources?filename={big.name}", big)
                upload_s.append(time.perf_counter() - t0)
            rss_peak_kb = max(rss_peak_kb, rss.peak_kb)
            if status != 422:
                raise RuntimeError(f"expected 422 for random bytes, got {status}: {reply}")
    left = list((srv.data_dir / "uploads").iterdir())
    big.unlink()
    mb = size_mb * CHUNK / 1e6
    return {
        "mb": mb,
        "copy_mb_per_s": mb / min(copy_s),
        "synced_copy_mb_per_s": mb / min(synced_s),
        "upload_mb_per_s": mb / min(upload_s),
        "ratio": min(copy_s) / min(upload_s),
        "bare_mb_per_s": mb / min(bare_s),
        "rss_before_mb": rss_before_kb / 1024,
        "rss_peak_mb": rss_peak_kb / 1024,
        "reply": json.loads(reply)["detail"],
        # uvicorn's "auto" HTTP protocol: httptools when importable, else h11 (pure Python)
        "http": "httptools" if importlib.util.find_spec("httptools") else "h11",
        "left_behind": len(left),
    }


def table(
    lat: dict[str, tuple[float, float, float]],
    up: dict[str, Any],
    live: dict[str, Any],
    steps: int,
    particles: int,
) -> str:
    rows = [
        "| measure | value | goal |",
        "|---|---|---|",
    ]
    for name, (p50, p95, p99) in lat.items():
        rows.append(
            f"| {name}, random step of a {steps:,}-step run with {particles:,} particles "
            f"(p50 / p95 / p99) | {p50:.1f} / **{p95:.1f}** / {p99:.1f} ms | p95 ≤ 20 ms |"
        )
    rows.append(
        f"| raw streamed upload of {up['mb']:,.0f} MB (rejected as not a video after the "
        f"stream; uvicorn with {up['http']}) vs `shutil.copyfile` | {up['upload_mb_per_s']:.0f} vs "
        f"{up['copy_mb_per_s']:.0f} MB/s = **{up['ratio']:.2f}** (copy + fsync "
        f"{up['synced_copy_mb_per_s']:.0f} MB/s; a bare uvicorn app writing the body: "
        f"{up['bare_mb_per_s']:.0f} MB/s) | ≥ 0.5 |"
    )
    rows.append(
        f"| server RSS during that upload (before → peak) | {up['rss_before_mb']:.0f} → "
        f"**{up['rss_peak_mb']:.0f}** MB | flat |"
    )
    rows.append(
        f"| live WebSocket vs filter job ({live['steps']} steps, {particles:,} particles) | "
        f"{live['ws_steps_per_s']:.0f} vs {live['job_steps_per_s']:.0f} steps/s = "
        f"**{live['ratio']:.2f}**, {live['received']} of {live['steps']} delivered | ≥ 0.9 |"
    )
    return "\n".join(rows) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="steps of the scrubbed run")
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--fetches", type=int, default=400, help="requests per step route")
    ap.add_argument("--upload-mb", type=int, default=1024, help="size of the uploaded file")
    ap.add_argument("--readme", type=Path, default=None, help="put the table between markers")
    args = ap.parse_args()
    started = time.perf_counter()
    with served_drive("vizloc-bench-serve-") as b:
        srv, api, map_id, query_id = b.srv, b.api, b.map_id, b.query_id
        live = live_delivery(srv, api, map_id, query_id, args.particles)
        print(
            f"3. live: job {live['job_steps_per_s']:.1f} steps/s, WebSocket "
            f"{live['ws_steps_per_s']:.1f} steps/s, ratio {live['ratio']:.2f}; "
            f"{live['received']}/{live['steps']} steps, in order: {live['in_order']}"
        )
        print(f"writing a {args.steps}-step run…", file=sys.stderr)
        big = write_big_run(srv.data_dir, live["run_id"], map_id, query_id, args.steps)
        lat = fetch_latency(api, big, args.steps, args.particles, args.fetches)
        for name, (p50, p95, p99) in lat.items():
            print(f"1. {name}: p50 {p50:.2f} ms, p95 {p95:.2f} ms, p99 {p99:.2f} ms")
        print(f"generating a {args.upload_mb} MiB file…", file=sys.stderr)
        up = upload_vs_copy(srv, api, b.work, args.upload_mb)
        print(
            f"2. upload ({up['http']}) {up['upload_mb_per_s']:.0f} MB/s vs copy {up['copy_mb_per_s']:.0f} "
            f"MB/s (copy + fsync {up['synced_copy_mb_per_s']:.0f} MB/s, bare uvicorn app "
            f"{up['bare_mb_per_s']:.0f} MB/s): ratio {up['ratio']:.2f}; server RSS {up['rss_before_mb']:.0f} MB before, "
            f"peak {up['rss_peak_mb']:.0f} MB during; reply 422 {up['reply']!r}; "
            f"{up['left_behind']} files left in uploads/"
        )
    text = table(lat, up, live, args.steps, args.particles)
    print(text)
    print(f"bench took {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return write_readme(args.readme, text, MARK_START, MARK_END)


if __name__ == "__main__":
    sys.exit(main())
