"""The dashboard under load: scrubbing clients and computing runs at once, measured in one run.

    .venv/bin/python bench/load.py [--seconds 60] [--clients 20] [--rate-hz 10] [--readme README.md]

Loopback only and bounded: the bench starts its own server (``python -m app`` on a free port
of 127.0.0.1, viser off, a temp data folder, via bench/serve.py's ``served_drive``), runs
three phases of fixed length and stops everything at the end (runs still computing are
cancelled; the temp folder is removed).

1. **Alone**: the same filter run (generated drive from :mod:`vizloc.synth.drive`, 2,000
   particles, seed 0) three times, one at a time, nothing else on the server: the filter's
   frames/s from each run's own loop time (``metrics.frames_per_s``), median of three.
2. **Scrubbing only** (``--idle-seconds``), right after 1.: ``--clients`` threads, each a keep-alive
   connection asking ``GET /api/runs/{id}/steps/{k}`` (particles included) for random ``k`` of
   the finished run from 1., at ``--rate-hz`` each (0 = as fast as it answers): the latency
   baseline.
3. **Computing only** (``--compute-seconds``): the clients paused, 2 runs at once — how much of the
   loss is the two runs sharing one process (the job threads share the GIL) before any client.
4. **Load** (``--seconds``): the same clients, and 2 runs computing at once all the time (a
   finished run is replaced by a new one with the next seed). Step latency p50/p95/p99, errors
   (any non-200 answer or transport error), and the frames/s of every run that finished inside
   the window; their median over the median alone is the ratio (goal ≥ 0.7).
"""

from __future__ import annotations

import argparse
import http.client
import importlib.util
import signal
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MARK_START = "<!-- bench-load:start -->"
MARK_END = "<!-- bench-load:end -->"
RUN_TIMEOUT_S = 300.0
PARTICLES = 2000
FINAL = ("done", "failed", "interrupted")
COMPUTING = 2  # runs at once during the load phase (the server's default VIZLOC_MAX_JOBS)


def _bench_serve() -> Any:
    """bench/serve.py as a module (its served_drive(), wait_done(), percentiles_ms() and
    write_readme())."""
    spec = importlib.util.spec_from_file_location("bench_serve", ROOT / "bench" / "serve.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def start_run(api: httpx.Client, map_id: str, query_id: str, seed: int) -> str:
    body = {
        "map_id": map_id,
        "query_id": query_id,
        "truth": "track",
        "n_particles": PARTICLES,
        "seed": seed,
    }
    r = api.post("/api/runs", json=body)
    r.raise_for_status()
    return str(r.json()["id"])


def frames_per_s(run: dict[str, Any]) -> float:
    return float(run["metrics"]["frames_per_s"])


class Scrubbers:
    """``n`` client threads fetching random steps of ``run_id`` until :meth:`stop`."""

    def __init__(self, url: str, run_id: str, steps: int, n: int, rate_hz: float) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname or "127.0.0.1", int(parts.port or 80)
        self.run_id, self.steps, self.rate_hz = run_id, steps, rate_hz
        self.latency_s: list[float] = []
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._go = threading.Event()
        self._go.set()
        self.threads = [
            threading.Thread(target=self._client, args=(seed,), daemon=True) for seed in range(n)
        ]

    def __enter__(self) -> Scrubbers:
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self.threads:
            t.join(30)

    def pause(self) -> None:
        """Clients stop asking (after their request in flight) until :meth:`resume`."""
        self._go.clear()
        time.sleep(0.5)

    def resume(self) -> None:
        self._go.set()

    def take(self) -> tuple[list[float], list[str]]:
        """The samples so far, and start afresh."""
        with self._lock:
            lat, err = self.latency_s, self.errors
            self.latency_s, self.errors = [], []
        return lat, err

    def _client(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else 0.0
        next_at = time.perf_counter() + period * rng.random()  # spread the clients' phases
        while not self._stop.is_set():
            if not self._go.is_set():  # paused: a browser would not keep the socket either
                conn.close()
                self._go.wait(0.1)
                next_at = time.perf_counter()
                continue
            if period:
                wait = next_at - time.perf_counter()
                if wait > 0 and self._stop.wait(wait):
                    break
                next_at += period
            k = int(rng.integers(self.steps))
            error = None
            t0 = time.perf_counter()
            try:
                conn.request("GET", f"/api/runs/{self.run_id}/steps/{k}")
                resp = conn.getresponse()
                body = resp.read()
                if resp.status != 200 or not body.startswith(b"{"):
                    error = f"HTTP {resp.status}"
            except (OSError, http.client.HTTPException) as exc:
                error = type(exc).__name__
                conn.close()
                conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
            dt = time.perf_counter() - t0
            with self._lock:
                self.latency_s.append(dt)
                if error is not None:
                    self.errors.append(error)
        conn.close()


def _fmt(values: list[float]) -> str:
    return ", ".join(f"{v:.0f}" for v in values) or "none"


def _stop_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(143)  # unwinds the with-blocks: server stopped, temp folder removed


def computing_phase(
    api: httpx.Client, map_id: str, query_id: str, seconds: float, first_seed: int
) -> tuple[list[float], int]:
    """Keep :data:`COMPUTING` runs going for ``seconds``; frames/s of those that finished."""
    seed = first_seed
    active = {start_run(api, map_id, query_id, seed + i) for i in range(COMPUTING)}
    seed += COMPUTING
    rates: list[float] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for rid in list(active):
            run = api.get(f"/api/runs/{rid}").json()
            if run["status"] in ("failed", "interrupted"):
                raise RuntimeError(f"run {rid} {run['status']}: {run.get('error')}")
            if run["status"] == "done":
                active.discard(rid)
                rates.append(frames_per_s(run))
                active.add(start_run(api, map_id, query_id, seed))
                seed += 1
        time.sleep(0.2)
    for rid in active:  # unfinished at the end of the window: not counted
        api.post(f"/api/runs/{rid}/cancel")
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while active and time.monotonic() < deadline:  # their exports are written before the next phase
        if all(api.get(f"/api/runs/{r}").json()["status"] in FINAL for r in active):
            break
        time.sleep(0.2)
    return rates, len(active)


def table(r: dict[str, Any], args: argparse.Namespace) -> str:
    idle, load = r["idle_ms"], r["load_ms"]
    rate = "as fast as answered" if args.rate_hz <= 0 else f"{args.rate_hz:g} Hz each"
    rows = [
        "Produced by `python bench/load.py --readme README.md` on this project's 2-core machine "
        "(one server, loopback; every figure from the same bench run).",
        "",
        "| measure | value | goal |",
        "|---|---|---|",
        f"| step fetch, {args.clients} scrubbing clients ({rate}), nothing computing "
        f"(p50 / p95 / p99) | {idle[0]:.1f} / {idle[1]:.1f} / {idle[2]:.1f} ms "
        f"({r['idle_n']:,} requests) | – |",
        f"| step fetch, {args.clients} scrubbing clients + {COMPUTING} runs computing for "
        f"{args.seconds:g} s (p50 / p95 / p99) | {load[0]:.1f} / **{load[1]:.1f}** / "
        f"{load[2]:.1f} ms ({r['load_n']:,} requests) | – |",
        f"| errors during the load phase | **{r['errors']}** of {r['load_n']:,} requests | none |",
        f"| filter frames/s per run under load vs the same run alone ({PARTICLES:,} particles, "
        f"median of {len(r['loaded_fps'])} vs {len(r['alone_fps'])} runs) | "
        f"{r['loaded']:.0f} vs {r['alone']:.0f} = **{r['ratio']:.2f}** | ≥ 0.7 |",
        f"| filter frames/s per run, {COMPUTING} runs computing and no clients, vs alone "
        f"(median of {len(r['pair_fps'])} runs) | {r['pair']:.0f} vs {r['alone']:.0f} = "
        f"**{r['pair'] / r['alone']:.2f}** | – |",
        f"| both runs together under load vs one run alone | "
        f"{COMPUTING * r['loaded']:.0f} vs {r['alone']:.0f} frames/s = "
        f"**{COMPUTING * r['ratio']:.2f}** | – |",
    ]
    return "\n".join(rows) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the load phase")
    ap.add_argument("--idle-seconds", type=float, default=10.0, help="scrubbing-only phase")
    ap.add_argument("--compute-seconds", type=float, default=20.0, help="two runs, no clients")
    ap.add_argument("--clients", type=int, default=20, help="scrubbing clients")
    ap.add_argument("--rate-hz", type=float, default=10.0, help="requests/s per client (0: max)")
    ap.add_argument("--readme", type=Path, default=None, help="put the table between markers")
    args = ap.parse_args()
    spans = (args.seconds, args.idle_seconds, args.compute_seconds)
    if not (all(0 < v <= 600 for v in spans) and 1 <= args.clients <= 200):
        ap.error("--seconds, --idle-seconds, --compute-seconds: (0, 600]; --clients: 1..200")
    signal.signal(signal.SIGTERM, _stop_on_sigterm)
    serve = _bench_serve()
    started = time.perf_counter()
    with serve.served_drive("vizloc-bench-load-") as b:
        srv, api, map_id, query_id = b.srv, b.api, b.map_id, b.query_id
        alone_runs = [
            serve.wait_done(api, f"/api/runs/{start_run(api, map_id, query_id, s)}")
            for s in range(3)
        ]
        alone_fps = [frames_per_s(r) for r in alone_runs]
        scrubbed = alone_runs[0]
        print(f"1. alone: {', '.join(f'{v:.0f}' for v in alone_fps)} frames/s", file=sys.stderr)
        with Scrubbers(
            srv.url, scrubbed["id"], scrubbed["steps"], args.clients, args.rate_hz
        ) as sc:
            time.sleep(args.idle_seconds)
            idle_lat, idle_err = sc.take()
            print(f"2. scrubbing only: {len(idle_lat)} requests", file=sys.stderr)
            sc.pause()
            pair_fps, _ = computing_phase(api, map_id, query_id, args.compute_seconds, 50)
            print(f"3. two runs, no clients: {_fmt(pair_fps)} frames/s", file=sys.stderr)
            sc.take()
            sc.resume()
            loaded_fps, cut = computing_phase(api, map_id, query_id, args.seconds, 100)
            load_lat, load_err = sc.take()
        print(
            f"4. load: {len(load_lat)} requests, {len(load_err)} errors, runs "
            f"{', '.join(f'{v:.0f}' for v in loaded_fps)} frames/s ({cut} cut off)",
            file=sys.stderr,
        )
    if not loaded_fps or not pair_fps:
        print("no run finished inside the load window: lengthen --seconds", file=sys.stderr)
        return 1
    alone, loaded = statistics.median(alone_fps), statistics.median(loaded_fps)
    result = {
        "idle_ms": serve.percentiles_ms(idle_lat),
        "idle_n": len(idle_lat),
        "load_ms": serve.percentiles_ms(load_lat),
        "load_n": len(load_lat),
        "errors": len(load_err) + len(idle_err),
        "error_kinds": sorted(set(load_err + idle_err)),
        "alone_fps": alone_fps,
        "loaded_fps": loaded_fps,
        "alone": alone,
        "loaded": loaded,
        "ratio": loaded / alone,
        "pair_fps": pair_fps,
        "pair": statistics.median(pair_fps),
    }
    text = table(result, args)
    print(text)
    if result["error_kinds"]:
        print(f"error kinds: {result['error_kinds']}", file=sys.stderr)
    print(f"bench took {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return int(serve.write_readme(args.readme, text, MARK_START, MARK_END))


if __name__ == "__main__":
    sys.exit(main())
