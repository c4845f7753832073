"""A PF-SLAM run end to end in Debian Chromium (Playwright): upload a real CARMEN log slice in
the library, start a SLAM run from its form, scrub it in the run player, step a paused one.

Screenshots go to ``test-artifacts/`` (git-ignored): ``slam-library.png``,
``slam-run-player.png``, ``slam-map-step*.png``, ``slam-viser-step*.png``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from helpers import (
    ARTIFACTS,
    changed_fraction,
    decode,
    non_background_fraction,
    settled,
    shot,
    wait_status,
)
from playwright.sync_api import Browser, Page, Route, expect
from test_app_slam import carmen_slice

from app.settings import Settings
from app.testing import LiveServer, free_port


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("slam-browser-data")
    with LiveServer(Settings(data_dir=data, viser_port=free_port())) as srv:
        yield srv


@pytest.fixture(scope="module")
def log_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return carmen_slice(tmp_path_factory.mktemp("slam-browser-log"))


def _colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    bgr = decode(png)
    want = np.array(rgb[::-1])
    return int(np.sum(np.abs(bgr - want).sum(axis=2) < tol))


def _viser_shot(page: Page, ok: Callable[[bytes], bool]) -> bytes:
    """Screenshots of the SLAM player's viser iframe until ``ok`` holds (software WebGL)."""
    return settled(page.locator("#slam-viser").screenshot, ok)


def _scrub(page: Page, k: int) -> None:
    page.locator("#scrub").evaluate(
        "(e, v) => { e.value = v; e.dispatchEvent(new Event('input')); }", str(k)
    )


def test_a_slam_run_scrubs_in_the_player(
    server: LiveServer, browser: Browser, log_file: Path
) -> None:
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    api = httpx.Client(base_url=server.url, timeout=30)
    try:
        page.goto(server.url + "/")
        page.set_input_files("#file-input", str(log_file))
        page.click("#upload-btn")
        expect(page.locator("#upload-msg")).to_have_text(
            re.compile(r"^added src-.*scans$"), timeout=30_000
        )
        src = api.get("/api/sources").json()[0]
        assert src["kind"] == "slam"
        expect(page.locator("#slam-form [name=source_id] option")).to_have_count(1)
        page.fill("#slam-form [name=particles]", "20")
        shot(page, "slam-library.png")
        page.click("#slam-form button[type=submit]")
        page.wait_for_url(re.compile(r"/run\.html\?run=run-"))
        run_id = page.url.split("run=")[1].split("&")[0]
        run = wait_status(api, f"/api/runs/{run_id}", "done", timeout_s=120)
        assert run["kind"] == "slam" and run["steps"] == src["frames"]
        # the player of a finished SLAM run: the SLAM panels, not the visual ones
        page.goto(f"{server.url}/run.html?run={run_id}&step=0")
        page.wait_for_selector('body[data-step="0"]', timeout=30_000)
        expect(page.locator("#slam-panels")).to_be_visible()
        expect(page.locator("#visual-panels")).to_be_hidden()
        map0 = page.locator("#slam-map").screenshot()
        (ARTIFACTS / "slam-map-step0.png").write_bytes(map0)
        k = run["steps"] - 5
        _scrub(page, k)
        page.wait_for_selector(f'body[data-step="{k}"]', timeout=30_000)
        page.wait_for_selector(f'#slam-map[data-step="{k}"]', timeout=30_000)
        assert f"step={k}" in page.url
        step = api.get(f"/api/runs/{run_id}/steps/{k}", params={"particles": False}).json()
        expect(page.locator("#s-step")).to_have_text(str(k))
        expect(page.locator("#s-ess")).to_have_text(f"{step['ess']:.1f} / 20")
        expect(page.locator("#s-error")).to_have_text(f"{step['error_m']:.3f}")
        pose = f"{step['pose'][0]:.2f}, {step['pose'][1]:.2f}"
        expect(page.locator("#s-pose")).to_contain_text(pose)
        # arrow keys move the cursor one step
        page.locator("#scrub").focus()
        page.keyboard.press("ArrowRight")
        page.wait_for_selector(f'body[data-step="{k + 1}"]', timeout=30_000)
        page.keyboard.press("ArrowLeft")
        page.wait_for_selector(f'body[data-step="{k}"]', timeout=30_000)
        # the map canvas: grid (free white, walls black), scan rays, trajectories, particles
        map_k = page.locator("#slam-map").screenshot()
        (ARTIFACTS / f"slam-map-step{k}.png").write_bytes(map_k)
        assert non_background_fraction(map_k) > 0.05, "the map canvas looks blank"
        assert _colour_pixels(map_k, (255, 255, 255), 30) > 2000  # free space
        assert _colour_pixels(map_k, (6, 174, 212)) > 50  # scan end points
        assert _colour_pixels(map_k, (217, 45, 32)) > 30  # SLAM trajectory and pose
        assert _colour_pixels(map_k, (18, 183, 106)) > 10  # truth trajectory (dashed, on top)
        assert changed_fraction(map0, map_k) > 0.02  # the map grew and the robot moved
        for chart in ("#chart-slam-ess", "#chart-slam-error"):
            assert non_background_fraction(page.locator(chart).screenshot()) > 0.01, chart
        # the viser view follows the cursor and shows the grid and the layers
        page.wait_for_selector(f'body[data-scene-step="{k}"]', timeout=30_000)
        view_id = page.locator("#slam-viser").get_attribute("data-view")
        scene = api.get(f"/api/views/{view_id}").json()
        assert (scene["run_id"], scene["step"], scene["n_particles"]) == (run_id, k, 20)
        page.frame_locator("#slam-viser").locator("canvas").first.wait_for(timeout=30_000)
        png_k = _viser_shot(page, lambda png: non_background_fraction(png) > 0.05)
        (ARTIFACTS / f"slam-viser-step{k}.png").write_bytes(png_k)
        shot(page, "slam-run-player.png")
        assert non_background_fraction(png_k) > 0.05, "viser view looks blank"
        _scrub(page, 0)
        page.wait_for_selector('body[data-scene-step="0"]', timeout=30_000)
        png_0 = _viser_shot(page, lambda png: changed_fraction(png, png_k) > 0.01)
        (ARTIFACTS / "slam-viser-step0.png").write_bytes(png_0)
        assert changed_fraction(png_0, png_k) > 0.01, "the 3-D view did not follow the cursor"
        # the 3-D view and the recording go through the app's /viser/ proxy (viser stays on
        # loopback, behind the same token), never viser's own port
        assert page.locator("#slam-viser").get_attribute("src") == f"/viser/views/{view_id}/"
        link = page.locator("#export-viser").get_attribute("href")
        assert link is not None and link.startswith(f"{server.url}/viser/?playbackPath=")
        rec = api.get(f"/api/runs/{run_id}/recording.viser", timeout=120)
        assert rec.status_code == 200 and len(rec.content) > 10_000
    finally:
        api.close()
        page.close()


def test_step_button_advances_a_paused_slam_run(
    server: LiveServer, browser: Browser, log_file: Path
) -> None:
    api = httpx.Client(base_url=server.url, timeout=30)
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    try:
        sources = [s for s in api.get("/api/sources").json() if s["kind"] == "slam"]
        if not sources:
            r = api.post(f"/api/sources?filename={log_file.name}", content=log_file.read_bytes())
            sources = [r.json()]
        body = {"kind": "slam", "source_id": sources[0]["id"], "n_particles": 10}
        run = api.post("/api/runs", json={**body, "start_paused": True}).json()
        wait_status(api, f"/api/runs/{run['id']}", "paused")
        # until the player has its run and config, no control can be clicked (a click
        # before its handler is wired would be lost): hold the config request there
        held: list[Route] = []
        page.route("**/api/config", held.append)
        page.goto(f"{server.url}/run.html?run={run['id']}")
        for _ in range(600):  # at most 30 s
            if held:
                break
            page.wait_for_timeout(50)
        assert held, "the player never asked for /api/config"
        for control in ("#job-step", "#job-pause", "#job-resume", "#play", "#fork-here"):
            expect(page.locator(control)).to_be_disabled()
        held[0].continue_()
        expect(page.locator("#job-step")).to_be_enabled(timeout=30_000)
        expect(page.locator("#play")).to_be_enabled(timeout=30_000)
        for k in range(3):
            page.click("#job-step")
            page.wait_for_selector(f'body[data-step="{k}"]', timeout=30_000)
            expect(page.locator("#cursor-label")).to_have_text(f"{k} / {k}")
            assert api.get(f"/api/runs/{run['id']}").json()["steps"] == k + 1
        expect(page.locator("#run-status")).to_contain_text("paused")
        page.click("#job-resume")
        wait_status(api, f"/api/runs/{run['id']}", "done", timeout_s=120)
        expect(page.locator("#run-status")).to_contain_text("done", timeout=30_000)
    finally:
        api.close()
        page.close()
