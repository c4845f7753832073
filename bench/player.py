"""The run player in the browser: scrubbing latency and playback rate, in Chromium.

    .venv/bin/python bench/player.py [--moves 200] [--play-s 10] [--readme docs/performance.md]

A real server (``python -m app``) over an 80 s generated drive (:func:`serve.served_drive`'s
drive); a visual run of its query with 2,000 particles, then a 10,000-step run whose records
are that run's, cycled (:func:`serve.write_big_run`). Debian's Chromium (Playwright, software
rendering, WebGL by SwiftShader) opens ``run.html`` on it, twice: on a server with viser off
(the 2-D panels alone), then on a second server on the same data with viser on, the page's
own 3-D view bound to the run and following the cursor (camera ``follow``), as a user sees it:

1. **Scrubbing**: ``--moves`` slider moves to random steps, one after the other; each from the
   ``input`` event to the panels painted — the step's numbers, its K(t) and particle charts
   and the time-series cursor drawn (``body[data-step]`` is set by the player when they are),
   the query frame decoded (``img.complete``) and two animation frames later (the browser
   painted them). With the 3-D view on, two more times of the same move: the view's
   ``PUT /api/views/{id}/run`` answered (``body[data-scene-step]``: the server drew the step
   into this tab's viser scene), and the scene updated in the viser client — the last message
   viser's socket worker handed the iframe for that step (the worker's ``message`` events,
   counted by an init script in the iframe) and two of the iframe's animation frames after it
   (three.js drew it). The "panels painted" time does not wait for the 3-D frame; the 3-D
   view's own time is the last column. p50 / p95 / max; goal p95 ≤ 100 ms on an idle machine.
   The 3-D view is timed twice: with software compositing (``--disable-gpu``, a machine
   without a GPU: each WebGL frame is read back into the page's process, whose next paint
   waits for it) and composited by the GPU process (as with a GPU; SwiftShader here).
2. **Playback** (3-D view off): ``--play-s`` seconds of play at 1× (8 steps/s) and 4×
   (32 steps/s): the cursor's rate against the nominal one (it holds by skipping steps a slow
   paint cannot show) and how many distinct steps were painted per second. Goal: within 10 %.

The machine's load average is printed beside the figures (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from playwright.sync_api import sync_playwright
from readme_table import emit
from serve import ServerProcess, served_drive, wait_done, write_big_run

from app.testing import free_port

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

# In viser's page (the 3-D iframe): the time of each message its socket worker hands over,
# and of the second animation frame after the latest one (the scene drawn with it).
VISER_HOOK = """
if (location.pathname.startsWith('/viser/')) {
  window.vizlocScene = { messages: 0, last: 0, painted: 0 };
  const now = () => performance.timeOrigin + performance.now();
  const W = window.Worker;
  window.Worker = class extends W {
    constructor(...args) {
      super(...args);
      this.addEventListener('message', () => {
        const s = window.vizlocScene, n = ++s.messages;
        s.last = now();
        requestAnimationFrame(() => requestAnimationFrame(() => {
          if (s.messages === n) s.painted = now();
        }));
      });
    }
  };
}
"""

# One slider move with the 3-D view on: the panels painted (as SCRUB_JS), the view's PUT
# answered (body[data-scene-step]), the viser client's scene updated and drawn for the step
# (its worker quiet for ``quiet`` ms after the last message, which then is the step's).
SCRUB_3D_JS = """async ([targets, quiet]) => {
  const scrub = document.querySelector('#scrub');
  const img = document.querySelector('#query-frame');
  const scene = () => document.querySelector('.scene-view iframe').contentWindow.vizlocScene;
  const frame = () => new Promise((r) => requestAnimationFrame(() => r()));
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  const epoch = (t) => t - performance.timeOrigin;  // an iframe's epoch ms on this page's clock
  const out = { panels: [], put: [], scene: [] };
  for (const k of targets) {
    const t0 = performance.now();
    const before = scene().messages;
    scrub.value = String(k);
    scrub.dispatchEvent(new Event('input'));
    let panels = null, put = null;
    while (panels === null || put === null) {
      if (put === null && document.body.dataset.sceneStep === String(k)) put = performance.now() - t0;
      if (panels === null && document.body.dataset.step === String(k) && img.complete &&
          img.src.includes(`/steps/${k}/`)) {
        await frame(); await frame();
        panels = performance.now() - t0;
        continue;
      }
      await sleep(1);
    }
    let last = scene().messages, since = performance.now();
    while (performance.now() - since < quiet || scene().painted < scene().last) {
      await sleep(5);
      if (scene().messages !== last) { last = scene().messages; since = performance.now(); }
    }
    out.panels.push(panels);
    out.put.push(put);
    out.scene.push(scene().messages > before ? epoch(scene().painted) - t0 : null);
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


def _browser(pw: Any, gpu_compositing: bool = False) -> Any:
    """Chromium as on a machine without a GPU (software compositing: a WebGL frame is read
    back to the page's process), or with ``gpu_compositing`` as on one with a GPU (the page
    is composited by the GPU process, SwiftShader here; a WebGL frame is handed over, not
    read back)."""
    flags = [f for f in FLAGS if not (gpu_compositing and f == "--disable-gpu")]
    return pw.chromium.launch(executable_path=CHROMIUM, args=flags, headless=True)


def _open(browser: Any, url: str) -> Any:
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.add_init_script(VISER_HOOK)
    page.goto(url)
    page.wait_for_selector('body[data-step="0"]', timeout=60_000)
    return page


def _targets(moves: int) -> list[int]:
    import random

    rng = random.Random(0)
    return [rng.randrange(STEPS) for _ in range(moves)]


def measure(url: str, moves: int, play_s: float) -> dict[str, Any]:
    """Scrub and play in Chromium on ``url`` (the big run's player page, no 3-D view)."""
    targets = _targets(moves)
    with sync_playwright() as pw:
        browser = _browser(pw)
        page = _open(browser, url)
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


def measure_3d(
    url: str, moves: int, quiet_ms: float = 150.0, gpu_compositing: bool = False
) -> dict[str, list[float]]:
    """Scrub in Chromium on ``url`` with the page's 3-D view bound and following the step."""
    targets = _targets(moves)
    with sync_playwright() as pw:
        browser = _browser(pw, gpu_compositing)
        page = _open(browser, url)
        page.wait_for_selector('body[data-scene-step="0"]', timeout=120_000)
        page.frame_locator(".scene-view iframe").locator("canvas").first.wait_for(timeout=60_000)
        page.evaluate(SCRUB_3D_JS, [targets[:10], quiet_ms])  # warm: caches, JIT, textures
        res: dict[str, list[float]] = page.evaluate(SCRUB_3D_JS, [targets, quiet_ms])
        browser.close()
    return res


def _row(what: str, lat: list[float], moves: int) -> str:
    return (
        f"| {what} ({moves} random moves; p50 / p95 / max) | {percentile(lat, 50):.0f} / "
        f"**{percentile(lat, 95):.0f}** / {max(lat):.0f} ms | p95 ≤ 100 ms |"
    )


def _rows_3d(on: dict[str, list[Any]], moves: int, how: str) -> list[str]:
    scene = [v for v in on["scene"] if v is not None]
    return [
        _row(f"scrub, 3-D view on (bound, camera `follow`, {how}): slider move → panels painted",
             on["panels"], moves),
        _row("… slider move → the view's `PUT /api/views/{id}/run` answered", on["put"], moves),
        _row(
            "… slider move → the 3-D scene updated in viser's client and drawn "
            f"({len(scene)} of {moves} moves sent it messages)",
            scene,
            moves,
        ),
    ]  # fmt: skip


def table(
    res: dict[str, Any],
    on: dict[str, list[Any]],
    on_gpu: dict[str, list[Any]],
    moves: int,
    load: tuple[float, float, float],
) -> list[str]:
    run = f"{STEPS:,}-step run, {PARTICLES:,} particles"
    lines = [
        "Produced by `python bench/player.py --readme docs/performance.md` on this project's "
        f"2-core machine (load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the "
        "end; no GPU: Chromium's WebGL is SwiftShader, compositing in software as on a machine "
        "without a GPU, or by the GPU process as on one with a GPU).",
        "",
        "| measure | value | goal |",
        "|---|---|---|",
        _row(f"scrub, 3-D view off: slider move → panels painted, {run}", res["latency_ms"], moves),
        *_rows_3d(on, moves, "software compositing"),
        *_rows_3d(on_gpu, moves, "GPU-process compositing"),
    ]
    for speed, p in res["play"].items():
        nominal = BASE_RATE * speed
        rate = p["steps"] / p["seconds"]
        lines.append(
            f"| playback at {speed}× ({nominal:g} steps/s nominal), 3-D view off: cursor rate, "
            f"steps painted | {rate:.2f} steps/s = **{rate / nominal:.3f}** of nominal; "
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
        print("scrubbing and playing in Chromium (3-D view off)…", file=sys.stderr)
        page = f"/run.html?run={big}&step=0"
        res = measure(s.srv.url + page, args.moves, args.play_s)
        s.srv.__exit__(None, None, None)  # the same data on a server with viser on
        env = {"VIZLOC_VISER": "true", "VIZLOC_VISER_PORT": str(free_port())}
        with ServerProcess(s.work / "data", env=env) as srv:
            print("scrubbing in Chromium (3-D view on)…", file=sys.stderr)
            on = measure_3d(srv.url + page, args.moves)
            print("… again, composited by the GPU process…", file=sys.stderr)
            on_gpu = measure_3d(srv.url + page, args.moves, gpu_compositing=True)
    emit(table(res, on, on_gpu, args.moves, os.getloadavg()), args.readme, "bench-player")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
