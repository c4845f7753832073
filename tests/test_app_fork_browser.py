"""Fork and compare in the browser (Debian Chromium through Playwright, a real uvicorn server):
*fork here* in the run player, with a changed parameter, lands in the compare view of the
parent and the fork at the step it forked at; a divergence mark moves the cursor to its input;
three runs compare side by side; the URL holds the cursor.

Screenshots go to ``test-artifacts/`` (``fork-dialog.png``, ``compare-fork.png``,
``compare-three.png``).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from helpers import map_and_query, shot, wait_status
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(Settings(data_dir=tmp_path_factory.mktemp("fork-web"), viser=False)) as s:
        yield s


@pytest.fixture(scope="module")
def parent(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    drive = tmp_path_factory.mktemp("fork-web-drive")
    generate_drive(drive, SynthConfig(duration_s=8, fps=8, width_px=128, height_px=96))
    map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
    body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 300, "seed": 1}
    run = api.post("/api/runs", json=body).json()
    return wait_status(api, f"/api/runs/{run['id']}", "done")


def test_fork_here_lands_in_the_compare_view_at_the_fork_step(
    server: LiveServer, api: httpx.Client, parent: dict[str, Any], browser: Browser
) -> None:
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        page.goto(f"{server.url}/run.html?run={parent['id']}&step=15")
        expect(page.locator("body")).to_have_attribute("data-step", "15", timeout=30_000)
        page.click("#fork-here")
        expect(page.locator("#fork-dialog")).to_be_visible()
        expect(page.locator("#fork-step")).to_have_value("15")
        particles = page.locator("#fork-params input[name='filter.n_particles']")
        expect(particles).to_be_disabled()
        expect(particles).to_have_value("300")
        page.fill("#fork-params input[name='filter.likelihood_lambda']", "2.5")
        page.fill("#fork-name", "sharper")
        shot(page, "fork-dialog.png")
        page.click("#fork-form button[type=submit]")
        page.wait_for_url("**/compare.html?runs=*", timeout=30_000)
        assert f"runs={parent['id']}," in page.url and page.url.endswith("&step=15")
        fork_id = page.url.split("runs=")[1].split(",")[1].split("&")[0]
        fork = wait_status(api, f"/api/runs/{fork_id}", "done")
        assert fork["parent_id"] == parent["id"] and fork["fork_step"] == 15
        assert fork["config"]["params"] == {"filter.likelihood_lambda": 2.5}
        page.reload()  # the view of the finished fork
        expect(page.locator("body")).to_have_attribute("data-cursor", "15", timeout=30_000)
        expect(page.locator("#runs tbody tr")).to_have_count(2)
        expect(page.locator("#runs thead")).to_contain_text("filter.likelihood_lambda")
        expect(page.locator(f"#runs tbody tr[data-run='{fork_id}']")).to_contain_text("sharper")
        # the first mark jumps to its input, and the URL follows
        cmp = api.get("/api/compare", params={"runs": f"{parent['id']},{fork_id}"}).json()
        marks = page.locator("#marks button")
        if marks.count():
            target = marks.first.get_attribute("data-input")
            assert target is not None and int(target) > 15  # a fork parts after its fork step
            marks.first.click()
            expect(page.locator("body")).to_have_attribute("data-cursor", target)
            assert page.url.endswith(f"&step={target}")
        else:
            assert cmp["divergence"][0]["first_apart"] is None
        shot(page, "compare-fork.png")
        # the player of a fork names its parent; the parent's lists its fork
        page.goto(f"{server.url}/run.html?run={fork_id}")
        expect(page.locator("#fork-tree")).to_contain_text(f"forked from {parent['id']} at step 15")
        page.goto(f"{server.url}/run.html?run={parent['id']}")
        expect(page.locator("#fork-tree")).to_contain_text("sharper (step 15)")
    finally:
        page.close()


def test_three_runs_compare_and_the_cursor_round_trips_through_the_url(
    server: LiveServer, api: httpx.Client, parent: dict[str, Any], browser: Browser
) -> None:
    forks = []
    for step, value in ((5, 0.15), (30, 4.0)):
        res = api.post(
            f"/api/runs/{parent['id']}/fork",
            json={"step": step, "params": {"filter.likelihood_lambda": value}},
        )
        assert res.status_code == 202, res.text
        forks.append(wait_status(api, f"/api/runs/{res.json()['id']}", "done"))
    ids = ",".join([parent["id"], *(f["id"] for f in forks)])
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        page.goto(f"{server.url}/compare.html?runs={ids}&step=40")
        expect(page.locator("body")).to_have_attribute("data-cursor", "40", timeout=30_000)
        expect(page.locator("#runs tbody tr")).to_have_count(3)
        expect(page.locator("#cursor tbody tr")).to_have_count(3)
        page.keyboard.press("ArrowRight")
        expect(page.locator("body")).to_have_attribute("data-cursor", "41")
        assert page.url.endswith("&step=41")
        link = page.locator(f"#cursor tbody tr[data-run='{forks[1]['id']}'] a")
        assert link.get_attribute("href") == f"run.html?run={forks[1]['id']}&step=41"
        shot(page, "compare-three.png")
        page.goto(f"{server.url}/compare.html?runs={parent['id']},run-nope")
        expect(page.locator("#compare-title")).to_contain_text("cannot compare: 404")
    finally:
        page.close()
