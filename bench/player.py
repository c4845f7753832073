"""The run player in the browser: scrubbing latency and playback rate, in Chromium.

    .venv/bin/python bench/player.py [--moves 200] [--play-s 10] [--readme docs/performance.md]

A real server (``python -m app``, viser off: the 2-D panels are measured) over an 80 s
generated drive (:func:`serve.served_drive`); a visual run of its query with 2,000 particles,
then a 10,000-step run whose records are that run's, cycled (:func:`serve.write_big_run`).
Debian's Chromium (Playwright, software rendering) opens ``run.html`` on it:

1. **Scrubbing**: ``--moves`` slider moves to random steps, one after the other; each from the
   ``input`` event to the panels painted — the step's numbers, its K(t) and particle charts
   and the time-series cursor drawn (``body[data-step]`` is set by the player when they are),
   the query frame decoded (``img.complete``) and two animation frames later (the browser
   painted them). p50 / p95 / max; goal p95 ≤ 100 ms on an idle machine.
2. **Playback**: ``--play-s`` seconds of play at 1× (8 steps/s) and 4× (32 steps/s): the
   cursor's rate against the nominal one (it holds by skipping steps a slow paint cannot
   show) and how many distinct steps were painted per second. Goal: within 10 % of nominal.

The machine's load average is printed beside the figures (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from playwright.sync_api import sync_playwright
from readme_table import emit
from serve import served_drive, wait_done, write_big_run

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--no-sandbox",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
]
STEPS = 10_000
PARTICLES = 2_000
BASE_RATE = 8.0  # steps/s at 1× (static/js/timeline.js)

# One slider move: the input event, then the step shown, its frame decoded, two frames painted.
SCRUB_JS = """async (targets) => {
  const scrub = document.querySelector('#scrub');
  const img = document.querySelector('#query-frame');
  const frame = () => new Promise((r) => requestAnimationFrame(() => r()));
  const out = [];
  for (const k of targets) {
    const t0 = performance.now();
    scrub.value = String(k);
    scrub.dispatchEvent(new Event('input'));
    while (document.body.dataset.step !== String(k) || !img.complete ||
           !img.src.includes(`/steps/${k}/`)) {
      await new Promise((r) => setTimeout(r, 1));
    }
    await frame(); await frame();
    out.push(performance.now() - t0);
  }
  return out;
}"""

# Playback for ``seconds``: the cursor's advance per second and the distinct steps painted.
PLAY_JS = """async ([speed, seconds]) => {
  document.querySelector('#speed').value = String(speed);
  const seen = new Set();
  const obs = new MutationObserver(() => seen.add(document.body.dataset.step));
  obs.observe(document.body, { attributes: true, attributeFilter: ['data-step'] });
  const k0 = Number(document.body.dataset.step);
  const t0 = performance.now();
  document.querySelector('#play').click();
  await new Promise((r) => setTimeout(r, seconds * 1000));
  const cursor = Number(document.querySelector('#scrub').value);
  const t1 = performance.now();
  document.querySelector('#play').click();
  obs.disconnect();
  return { steps: cursor - k0, seconds: (t1 - t0) / 1000, painted: seen.size };
}"""


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


def measure(url: str, moves: int, play_s: float) -> dict[str, Any]:
    """Scrub and play in Chromium on ``url`` (the big run's player page)."""
    import random

    rng = random.Random(0)
    targets = [rng.randrange(STEPS) for _ in range(moves)]
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        page = browser.new_page(viewport={"width": 1400, "height": 1000})
        page.goto(url)
        page.wait_for_selector('body[data-step="0"]', timeout=60_000)
        page.evaluate(SCRUB_JS, targets[:10])  # warm: caches, JIT
        lat = page.evaluate(SCRUB_JS, targets)
        play = {}
        for speed in (1, 4):
            page.locator("#scrub").evaluate(
                "(e) => { e.value = 0; e.dispatchEvent(new Event('input')); }"
            )
            page.wait_for_selector('body[data-step="0"]', timeout=30_000)
            play[speed] = page.evaluate(PLAY_JS, [speed, play_s])
        browser.close()
    return {"latency_ms": lat, "play": play}


def table(res: dict[str, Any], moves: int, load: tuple[float, float, float]) -> list[str]:
    lat = res["latency_ms"]
    lines = [
        "Produced by `python bench/player.py --readme docs/performance.md` on this project's "
        f"2-core machine (load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the "
        "end; Chromium with software rendering, the 3-D view off).",
        "",
        "| measure | value | goal |",
        "|---|---|---|",
        f"| scrub: slider move → panels painted, {STEPS:,}-step run, {PARTICLES:,} particles "
        f"({moves} random moves; p50 / p95 / max) | {percentile(lat, 50):.0f} / "
        f"**{percentile(lat, 95):.0f}** / {max(lat):.0f} ms | p95 ≤ 100 ms |",
    ]
    for speed, p in res["play"].items():
        nominal = BASE_RATE * speed
        rate = p["steps"] / p["seconds"]
        lines.append(
            f"| playback at {speed}× ({nominal:g} steps/s nominal): cursor rate, steps painted "
            f"| {rate:.2f} steps/s = **{rate / nominal:.3f}** of nominal; "
            f"{p['painted'] / p['seconds']:.1f} painted/s | within 10 % |"
        )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", type=int, default=200, help="slider moves to time")
    ap.add_argument("--play-s", type=float, default=10.0, help="seconds of play per speed")
    ap.add_argument("--readme", default=None, help="put the table between its markers")
    args = ap.parse_args()
    with served_drive("vizloc-bench-player-") as s:
        body = {"map_id": s.map_id, "query_id": s.query_id, "truth": "track"}
        run = s.api.post("/api/runs", json={**body, "n_particles": PARTICLES})
        run.raise_for_status()
        wait_done(s.api, f"/api/runs/{run.json()['id']}")
        print(f"writing a {STEPS:,}-step run…", file=sys.stderr)
        big = write_big_run(s.work / "data", run.json()["id"], s.map_id, s.query_id, STEPS)
        print("scrubbing and playing in Chromium…", file=sys.stderr)
        res = measure(f"{s.srv.url}/run.html?run={big}&step=0", args.moves, args.play_s)
    emit(table(res, args.moves, os.getloadavg()), args.readme, "bench-player")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
