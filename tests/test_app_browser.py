"""End to end in Debian Chromium (Playwright): upload → build → run → scrub in the run player.

Screenshots of each page go to ``test-artifacts/`` (git-ignored); the browser and the
screenshot helpers are in conftest.py and helpers.py.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from helpers import (
    ARTIFACTS,
    changed_fraction,
    decode,
    map_and_query,
    non_background_fraction,
    settled,
    shot,
    wait_status,
)
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.synth.drive import SynthConfig, generate_drive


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


def _trail_pixels(png: bytes) -> int:
    """Pixels of the estimate trail's red (220, 40, 40)."""
    bgr = decode(png)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    return int(np.sum((r > 170) & (g < 90) & (b < 90)))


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
        shot(page, "library.png")
        # the map page shows every key frame and the route
        page.click(f"#maps a[href='map.html?map={map_id}']")
        n_kf = api.get(f"/api/maps/{map_id}").json()["keyframes"]
        page.wait_for_selector(f'body[data-keyframes="{n_kf}"]', timeout=30_000)
        expect(page.locator("#keyframes figure")).to_have_count(n_kf)
        assert non_background_fraction(page.locator("#route").screenshot()) > 0.002
        shot(page, "map.png")
        page.go_back()
        # start a run: the form leads to the player
        page.select_option("#run-form [name=map_id]", map_id)
        page.select_option("#run-form [name=query_id]", sources[1]["id"])
        page.fill("#run-form [name=particles]", "500")
        page.click("#run-form button[type=submit]")
        page.wait_for_url(re.compile(r"/run\.html\?run=run-"))
        run_id = page.url.split("run=")[1].split("&")[0]
        run = wait_status(api, f"/api/runs/{run_id}", "done")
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
        # the tab's 3-D view follows the cursor and the viser canvas shows something; the
        # camera frames the route (the follow camera would fill the view with the vehicle)
        page.select_option(".scene-camera", "route")
        page.wait_for_selector('body[data-scene-camera="route"]', timeout=30_000)
        page.wait_for_selector(f'body[data-scene-step="{k}"]', timeout=30_000)
        view = api.get(f"/api/views/{page.locator('#viser').get_attribute('data-view')}").json()
        assert (view["run_id"], view["step"], view["n_particles"]) == (run_id, k, 500)
        frame = page.frame_locator("#viser")
        frame.locator("canvas").first.wait_for(timeout=30_000)
        viser = page.locator("#viser").screenshot
        png_k = settled(viser, lambda png: non_background_fraction(png) > 0.02)
        (ARTIFACTS / f"viser-step{k}.png").write_bytes(png_k)
        shot(page, "run-player.png")
        assert non_background_fraction(png_k) > 0.02, "viser view looks blank"
        # scrubbing back to step 0 changes the rendered scene: the estimate trail is gone
        page.locator("#scrub").evaluate(
            "(e) => { e.value = 0; e.dispatchEvent(new Event('input')); }"
        )
        page.wait_for_selector('body[data-scene-step="0"]', timeout=30_000)
        png_0 = settled(viser, lambda png: changed_fraction(png, png_k) > 0.002)
        (ARTIFACTS / "viser-step0.png").write_bytes(png_0)
        assert changed_fraction(png_0, png_k) > 0.002
        assert _trail_pixels(png_k) > _trail_pixels(png_0) + 30
        # the .viser recording plays in viser's own client (offline player)
        rec = api.get(f"/api/runs/{run_id}/recording.viser", timeout=120)
        assert rec.status_code == 200 and "access-control-allow-origin" not in rec.headers
        link = page.locator("#export-viser").get_attribute("href")
        assert link is not None and link.startswith(f"{server.url}/viser/?playbackPath=")
        player = browser.new_page(viewport={"width": 900, "height": 600})
        try:
            player.goto(link)
            player.locator("canvas").first.wait_for(timeout=30_000)
            played = settled(player.screenshot, lambda png: _trail_pixels(png) > 30)
            (ARTIFACTS / "recording.png").write_bytes(played)
            assert _trail_pixels(played) > 30, "the recording shows no estimate trail"
        finally:
            player.close()
        # the charts are drawn on canvas
        for chart in ("#chart-error", "#chart-ess", "#chart-scores", "#chart-particles"):
            assert non_background_fraction(page.locator(chart).screenshot()) > 0.01, chart
    finally:
        api.close()
        page.close()


def test_step_button_advances_a_paused_run_one_step_at_a_time(
    server: LiveServer, drive: Path, browser: Browser
) -> None:
    api = httpx.Client(base_url=server.url, timeout=30)
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
        body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 300}
        run = api.post("/api/runs", json={**body, "start_paused": True}).json()
        wait_status(api, f"/api/runs/{run['id']}", "paused")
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
        shot(page, "run-player-paused.png")
        page.click("#job-resume")
        wait_status(api, f"/api/runs/{run['id']}", "done")
        expect(page.locator("#run-status")).to_contain_text("done", timeout=30_000)
    finally:
        api.close()
        page.close()
