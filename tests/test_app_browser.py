"""End to end in Debian Chromium (Playwright): upload → build → run → scrub in the run player.

Screenshots of each page go to ``test-artifacts/`` (git-ignored). Chromium renders WebGL in
software (SwiftShader), flags as in STACK_NOTES; the browser is pointed at 127.0.0.1 only.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from playwright.sync_api import Browser, Page, expect, sync_playwright

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.synth import SynthConfig, generate_drive

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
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


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("browser-data")
    with LiveServer(Settings(data_dir=data, viser_port=free_port())) as srv:
        yield srv


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("browser-drive")
    generate_drive(out, SynthConfig(duration_s=8, fps=8, width_px=160, height_px=120))
    return out


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    # launch() gives every browser a fresh temporary profile (its own --user-data-dir)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        yield b
        b.close()


def _shot(page: Page, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path), full_page=True)
    return path


def _decode(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a PNG"
    return img.astype(np.int32)


def _non_background_fraction(png: bytes) -> float:
    """Fraction of pixels that differ clearly from the most common colour."""
    flat = _decode(png).reshape(-1, 3)
    keys = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    values, counts = np.unique(keys, return_counts=True)
    bg = values[np.argmax(counts)]
    bg_rgb = np.array([(bg >> 16) & 255, (bg >> 8) & 255, bg & 255])
    return float(np.mean(np.abs(flat - bg_rgb).sum(axis=1) > 30))


def _changed_fraction(a: bytes, b: bytes) -> float:
    ia, ib = _decode(a), _decode(b)
    return float(np.mean(np.abs(ia - ib).sum(axis=2) > 30))


def _trail_pixels(png: bytes) -> int:
    """Pixels of the estimate trail's red (220, 40, 40)."""
    bgr = _decode(png)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    return int(np.sum((r > 170) & (g < 90) & (b < 90)))


def _settled_shot(page: Page, ok: Callable[[bytes], bool], timeout_s: float = 40) -> bytes:
    """Screenshots of the viser iframe until ``ok`` holds (software WebGL is slow)."""
    deadline = time.monotonic() + timeout_s
    while True:
        time.sleep(1.0)
        png = page.locator("#viser").screenshot()
        if ok(png) or time.monotonic() > deadline:
            return png


def _wait_status(api: httpx.Client, url: str, status: str, timeout_s: float = 90) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while (body := api.get(url).json())["status"] != status:
        assert body["status"] != "failed", body
        assert time.monotonic() < deadline, body
        time.sleep(0.1)
    return body


def test_upload_build_run_and_scrub_in_the_browser(
    server: LiveServer, drive: Path, browser: Browser
) -> None:
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    api = httpx.Client(base_url=server.url, timeout=30)
    try:
        # library: upload the map drive with its track, then the query drive with its track
        page.goto(server.url + "/")
        for video, track in (("map.mp4", "map_track.csv"), ("query.mp4", "query_track.csv")):
            page.set_input_files("#file-input", str(drive / video))
            page.set_input_files("#track-input", str(drive / track))
            page.click("#upload-btn")
            expect(page.locator("#upload-msg")).to_have_text(
                re.compile(r"^added src-"), timeout=30_000
            )
        sources = api.get("/api/sources").json()
        assert [s["name"] for s in sources] == ["map.mp4", "query.mp4"]
        assert all(s["has_track"] for s in sources)
        expect(page.locator("#sources tbody tr")).to_have_count(2)
        # build a map from the first source
        page.select_option("#map-form [name=source_id]", sources[0]["id"])
        page.fill("#map-form [name=keyframe_spacing_m]", "2")
        page.click("#map-form button[type=submit]")
        expect(page.locator("#maps tbody td.status-done")).to_have_count(1, timeout=60_000)
        map_id = api.get("/api/maps").json()[0]["id"]
        _shot(page, "library.png")
        # the map page shows every key frame and the route
        page.click(f"#maps a[href='map.html?map={map_id}']")
        n_kf = api.get(f"/api/maps/{map_id}").json()["keyframes"]
        page.wait_for_selector(f'body[data-keyframes="{n_kf}"]', timeout=30_000)
        expect(page.locator("#keyframes figure")).to_have_count(n_kf)
        assert _non_background_fraction(page.locator("#route").screenshot()) > 0.002
        _shot(page, "map.png")
        page.go_back()
        # start a run: the form leads to the player
        page.select_option("#run-form [name=map_id]", map_id)
        page.select_option("#run-form [name=query_id]", sources[1]["id"])
        page.fill("#run-form [name=particles]", "500")
        page.click("#run-form button[type=submit]")
        page.wait_for_url(re.compile(r"/run\.html\?run=run-"))
        run_id = page.url.split("run=")[1].split("&")[0]
        run = _wait_status(api, f"/api/runs/{run_id}", "done")
        assert run["steps"] == run["total"] > 20
        # reload so the player reads the finished run, then scrub to step k
        k = run["steps"] // 2 + 3
        page.goto(f"{server.url}/run.html?run={run_id}&step=1")
        page.wait_for_selector('body[data-step="1"]', timeout=30_000)
        page.locator("#scrub").evaluate(
            "(e, v) => { e.value = v; e.dispatchEvent(new Event('input')); }", str(k)
        )
        page.wait_for_selector(f'body[data-step="{k}"]', timeout=30_000)
        assert f"step={k}" in page.url
        step = api.get(f"/api/runs/{run_id}/steps/{k}", params={"particles": False}).json()
        expect(page.locator("#v-step")).to_have_text(str(k))
        expect(page.locator("#v-frame")).to_have_text(str(step["frame_index"]))
        expect(page.locator("#v-est")).to_have_text(f"{step['estimate_s_m']:.2f}")
        expect(page.locator("#v-ess")).to_have_text(f"{step['ess']:.1f}")
        expect(page.locator("#v-error")).to_have_text(f"{step['error']:.2f} m")
        expect(page.locator("#matches figure")).to_have_count(len(step["top"]))
        flag = re.compile(r"\bon\b") if step["converged"] else re.compile(r"^flag$")
        expect(page.locator("#f-converged")).to_have_class(flag)
        # the presenter follows the cursor and the viser canvas shows something
        page.wait_for_selector(f'body[data-scene-step="{k}"]', timeout=30_000)
        assert api.get("/api/scene").json() == {"run_id": run_id, "step": k, "n_particles": 500}
        frame = page.frame_locator("#viser")
        frame.locator("canvas").first.wait_for(timeout=30_000)
        png_k = _settled_shot(page, lambda png: _non_background_fraction(png) > 0.02)
        (ARTIFACTS / f"viser-step{k}.png").write_bytes(png_k)
        _shot(page, "run-player.png")
        assert _non_background_fraction(png_k) > 0.02, "viser view looks blank"
        # scrubbing back to step 0 changes the rendered scene: the estimate trail is gone
        page.locator("#scrub").evaluate(
            "(e) => { e.value = 0; e.dispatchEvent(new Event('input')); }"
        )
        page.wait_for_selector('body[data-scene-step="0"]', timeout=30_000)
        png_0 = _settled_shot(page, lambda png: _changed_fraction(png, png_k) > 0.002)
        (ARTIFACTS / "viser-step0.png").write_bytes(png_0)
        assert _changed_fraction(png_0, png_k) > 0.002
        assert _trail_pixels(png_k) > _trail_pixels(png_0) + 30
        # the .viser recording plays in viser's own client (offline player)
        rec = api.get(f"/api/runs/{run_id}/recording.viser", timeout=120)
        assert rec.status_code == 200 and rec.headers["access-control-allow-origin"] == "*"
        link = page.locator("#export-viser").get_attribute("href")
        assert link is not None and link.startswith(f"{server.url}/viser/?playbackPath=")
        player = browser.new_page(viewport={"width": 900, "height": 600})
        try:
            player.goto(link)
            player.locator("canvas").first.wait_for(timeout=30_000)
            deadline = time.monotonic() + 40
            while True:
                time.sleep(1.0)
                shot = player.screenshot()
                if _trail_pixels(shot) > 30 or time.monotonic() > deadline:
                    break
            (ARTIFACTS / "recording.png").write_bytes(shot)
            assert _trail_pixels(shot) > 30, "the recording shows no estimate trail"
        finally:
            player.close()
        # the charts are drawn on canvas
        for chart in ("#chart-error", "#chart-ess", "#chart-scores", "#chart-particles"):
            assert _non_background_fraction(page.locator(chart).screenshot()) > 0.01, chart
    finally:
        api.close()
        page.close()


def _demo_ids(api: httpx.Client, drive: Path) -> tuple[str, str]:
    """A built map and a query source in the server's catalogue (made through the API)."""
    ids = []
    for video, track in (("map.mp4", "map_track.csv"), ("query.mp4", "query_track.csv")):
        files = {
            "file": (video, (drive / video).read_bytes(), "video/mp4"),
            "track": (track, (drive / track).read_bytes(), "text/csv"),
        }
        r = api.post("/api/sources", files=files)
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    m = api.post("/api/maps", json={"source_id": ids[0], "keyframe_spacing_m": 2.0}).json()
    _wait_status(api, f"/api/maps/{m['id']}", "done")
    return m["id"], ids[1]


def test_step_button_advances_a_paused_run_one_step_at_a_time(
    server: LiveServer, drive: Path, browser: Browser
) -> None:
    api = httpx.Client(base_url=server.url, timeout=30)
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        map_id, query_id = _demo_ids(api, drive)
        body = {"map_id": map_id, "query_id": query_id, "truth": "track", "particles": 300}
        run = api.post("/api/runs", json={**body, "start_paused": True}).json()
        _wait_status(api, f"/api/runs/{run['id']}", "paused")
        page.goto(f"{server.url}/run.html?run={run['id']}")
        expect(page.locator("#job-step")).to_be_enabled(timeout=30_000)
        for k in range(3):
            page.click("#job-step")
            page.wait_for_selector(f'body[data-step="{k}"]', timeout=30_000)
            expect(page.locator("#cursor-label")).to_have_text(f"{k} / {k}")
            assert api.get(f"/api/runs/{run['id']}").json()["steps"] == k + 1
        step = api.get(f"/api/runs/{run['id']}/steps/2", params={"particles": False}).json()
        expect(page.locator("#v-spread")).to_have_text(f"{step['spread_m']:.2f}")
        flag = re.compile(r"\bon\b") if step["converged"] else re.compile(r"^flag$")
        expect(page.locator("#f-converged")).to_have_class(flag)
        expect(page.locator("#run-status")).to_contain_text("paused")
        _shot(page, "run-player-paused.png")
        page.click("#job-resume")
        _wait_status(api, f"/api/runs/{run['id']}", "done")
        expect(page.locator("#run-status")).to_contain_text("done", timeout=30_000)
    finally:
        api.close()
        page.close()
