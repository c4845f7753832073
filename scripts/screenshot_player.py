"""The run player's screenshots of the docs, on real data.

    .venv/bin/python scripts/screenshot_player.py [--out-dir docs]

A real dashboard (uvicorn and viser on loopback, a temporary data folder) gets Gardens Point
day_left and night_right as uploaded image zips (from ``$VIZLOC_DATASETS``), builds the map of
day_left (no track: 1 m per frame, given), runs night_right against it (frame-index truth,
±2 frames), and runs PF-SLAM over the CARMEN ACES log with the README's odometry noise
(σ 0.03 m / 0.01 rad). Then, in Chromium:

* ``presenter-visual.png``: presenter mode of the Gardens Point run a few steps after it
  localized (the caption of that event under the scrub bar);
* ``presenter-slam.png``: presenter mode of the SLAM run a few steps after its first loop
  closure;
* ``run-player-bookmarks.png``: the run player of the Gardens Point run, its bookmarks on the
  scrub bar, at the first time it found its fix again after losing it.

It prints each run's events (``GET /api/runs/{id}/events``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
from playwright.sync_api import Page, sync_playwright

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.io.datasets import datasets_root

FLAGS = [
    "--headless", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--no-sandbox", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic",
]  # fmt: skip
SLAM_LOG = "carmen_2d_laser/aces-corrected.log.gz"
AFTER_EVENT = 3  # steps after the event the pictures show (its caption is still up)


def wait(api: httpx.Client, url: str) -> dict[str, Any]:
    while (body := api.get(url).json())["status"] not in ("done", "failed", "interrupted"):
        time.sleep(0.5)
    assert body["status"] == "done", body
    return dict(body)


def upload_folder(api: httpx.Client, folder: Path, tmp: Path) -> str:
    z = tmp / f"gp_{folder.name}.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in sorted(folder.glob("*.jpg")):
            zf.write(f, f.name)
    res = api.post(f"/api/sources?filename={z.name}", content=z.read_bytes())
    assert res.status_code == 201, res.text
    return str(res.json()["id"])


def events(api: httpx.Client, run_id: str) -> list[dict[str, Any]]:
    found = list(api.get(f"/api/runs/{run_id}/events").json()["events"])
    for e in found:
        print(f"  {run_id} step {e['step']}: {e['kind']} — {e['caption']}")
    return found


def scene_painted(page: Page, frame: str, timeout_s: float = 90) -> None:
    """Wait until the embedded 3-D view shows the step (the scene step set, the canvas up)."""
    view = page.frame_locator(frame)
    view.locator("canvas").first.wait_for(timeout=timeout_s * 1000)
    # viser's notice that WebGL runs in software is about this headless browser, not the run
    notice = view.locator(".mantine-Notification-root button")
    if notice.count():
        notice.first.click()
    page.wait_for_timeout(4000)  # software WebGL: let the scene settle


def shoot(page: Page, url: str, step: int, frame: str, out: Path, present: bool) -> None:
    page.goto(url)
    selector = f'body[data-step="{step}"]' + (".present" if present else "")
    page.wait_for_selector(selector, timeout=60_000)
    page.wait_for_selector(f'body[data-scene-step="{step}"]', timeout=60_000)
    scene_painted(page, frame)
    page.screenshot(path=str(out), full_page=not present)
    print(f"{out}: {url}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", type=Path, default=Path("docs"))
    args = ap.parse_args()
    data = datasets_root()
    gp = data / "gardens_point_walking"
    with (
        tempfile.TemporaryDirectory() as tmp_name,
        LiveServer(Settings(data_dir=Path(tmp_name) / "data", viser_port=free_port())) as srv,
        httpx.Client(base_url=srv.url, timeout=120) as api,
    ):
        tmp = Path(tmp_name)
        ref = upload_folder(api, gp / "day_left", tmp)
        query = upload_folder(api, gp / "night_right", tmp)
        log = data / SLAM_LOG
        slam_src = api.post(f"/api/sources?filename={log.name}", content=log.read_bytes())
        assert slam_src.status_code == 201, slam_src.text
        noise = {"sigma_xy_m": 0.03, "sigma_yaw_rad": 0.01}
        slam_body = {"kind": "slam", "source_id": slam_src.json()["id"], "odometry_noise": noise}
        slam = api.post("/api/runs", json=slam_body).json()
        m = api.post("/api/maps", json={"source_id": ref, "spacing_m": 1.0}).json()
        wait(api, f"/api/maps/{m['id']}")
        body = {"map_id": m["id"], "query_id": query, "truth": "index", "tolerance": 2}
        visual = wait(api, f"/api/runs/{api.post('/api/runs', json=body).json()['id']}")
        slam = wait(api, f"/api/runs/{slam['id']}")
        v_events, s_events = events(api, visual["id"]), events(api, slam["id"])
        localized = next(e["step"] for e in v_events if e["kind"] == "localized")
        loop = next(e["step"] for e in s_events if e["kind"] == "loop_closed")
        first = next(e["step"] for e in v_events if e["kind"] == "recovered")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=FLAGS)
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            k = localized + AFTER_EVENT
            url = f"{srv.url}/run.html?run={visual['id']}&step={k}&present=1"
            shoot(page, url, k, "#viser", args.out_dir / "presenter-visual.png", True)
            k = loop + AFTER_EVENT
            url = f"{srv.url}/run.html?run={slam['id']}&step={k}&present=1"
            shoot(page, url, k, "#slam-viser", args.out_dir / "presenter-slam.png", True)
            page.set_viewport_size({"width": 1400, "height": 1000})
            url = f"{srv.url}/run.html?run={visual['id']}&step={first}"
            shoot(page, url, first, "#viser", args.out_dir / "run-player-bookmarks.png", False)
            browser.close()


if __name__ == "__main__":
    main()
