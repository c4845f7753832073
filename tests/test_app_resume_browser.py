"""Resuming an interrupted run from the browser (Debian Chromium through Playwright, a real
uvicorn server): a run cancelled mid-way is ``interrupted``; the run player's *resume job*
button, or the runs table's *resume* button on the library page, takes it to ``done`` with as
many steps as an uninterrupted run of the same spec, and the same stored bytes.

Screenshots go to ``test-artifacts/`` (``run-player-interrupted.png``,
``run-player-resumed.png``, ``library-interrupted-run.png``).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers import map_and_query, poll, shot, wait_status
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.run.store import DATA_NAME
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("resume-browser-data")
    with LiveServer(Settings(data_dir=data, viser=False)) as srv:
        yield srv


@pytest.fixture(scope="module")
def spec(
    server: LiveServer, api: httpx.Client, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """A run spec over a generated drive, and the step count and stored bytes of it run
    without interruption."""
    drive = tmp_path_factory.mktemp("resume-browser-drive")
    generate_drive(drive, SynthConfig(duration_s=10, fps=8, width_px=160, height_px=120))
    map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
    body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 500, "seed": 5}
    ref = api.post("/api/runs", json=body).json()
    done = wait_status(api, f"/api/runs/{ref['id']}", "done")
    steps_dat = _steps_dat(server, ref["id"])
    return {"body": body, "steps": done["steps"], "steps_dat": steps_dat}


def _steps_dat(server: LiveServer, run_id: str) -> bytes:
    return (Path(server.settings.data_dir) / "runs" / run_id / "store" / DATA_NAME).read_bytes()


def _interrupted_run(api: httpx.Client, spec: dict[str, Any]) -> dict[str, Any]:
    """The spec run slowly (a delay between steps), cancelled after 10 steps."""
    run = api.post("/api/runs", json={**spec["body"], "delay_s": 0.05}).json()
    url = f"/api/runs/{run['id']}"
    wait_status(api, url, "running")
    poll(api, url, lambda b: b["steps"] >= 10)
    assert api.post(f"{url}/cancel").status_code == 200
    got = wait_status(api, url, "interrupted")
    assert 10 <= got["steps"] < spec["steps"]
    return got


def test_the_run_players_resume_button_finishes_an_interrupted_run(
    server: LiveServer, api: httpx.Client, spec: dict[str, Any], browser: Browser
) -> None:
    run = _interrupted_run(api, spec)
    n = spec["steps"]
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        page.goto(f"{server.url}/run.html?run={run['id']}")
        expect(page.locator("#run-status")).to_contain_text(
            f"interrupted · {run['steps']}/", timeout=30_000
        )
        expect(page.locator("#job-resume")).to_be_enabled()
        expect(page.locator("#job-pause")).to_be_disabled()
        expect(page.locator("#cursor-label")).to_have_text(
            f"0 / {run['steps'] - 1}", timeout=30_000
        )
        shot(page, "run-player-interrupted.png")
        with page.expect_navigation():  # resuming reloads the player on the run
            page.click("#job-resume")
        expect(page.locator("#run-status")).to_contain_text(f"done · {n}/{n} steps", timeout=90_000)
        # every step of the finished run is on the scrub bar (the reloaded player, opened on
        # no step, followed the newest step); Home shows the first, End the last
        expect(page.locator("#cursor-label")).to_have_text(
            re.compile(rf"^\d+ / {n - 1}$"), timeout=30_000
        )
        page.locator("#scrub").focus()
        page.keyboard.press("Home")
        expect(page.locator("#cursor-label")).to_have_text(f"0 / {n - 1}", timeout=30_000)
        page.keyboard.press("End")
        expect(page.locator("#cursor-label")).to_have_text(f"{n - 1} / {n - 1}", timeout=30_000)
        page.wait_for_selector(f'body[data-step="{n - 1}"]', timeout=30_000)
        expect(page.locator("#job-resume")).to_be_disabled()
        shot(page, "run-player-resumed.png")
    finally:
        page.close()
    got = api.get(f"/api/runs/{run['id']}").json()
    assert got["status"] == "done" and got["steps"] == got["total"] == n
    assert got["metrics"]["frames"] == n
    assert _steps_dat(server, run["id"]) == spec["steps_dat"]


def test_the_runs_tables_resume_button_finishes_an_interrupted_run(
    server: LiveServer, api: httpx.Client, spec: dict[str, Any], browser: Browser
) -> None:
    run = _interrupted_run(api, spec)
    n = spec["steps"]
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        page.goto(f"{server.url}/")
        row = page.locator(f'#runs tr[data-id="{run["id"]}"]')
        expect(row.locator("td.status-interrupted")).to_have_text("interrupted", timeout=30_000)
        # finished runs have no resume button, the interrupted one has
        assert page.locator("#runs button.resume").count() == 1
        shot(page, "library-interrupted-run.png")
        row.locator("button.resume").click()
        expect(row.locator("td.status-done")).to_have_text("done", timeout=90_000)
        expect(row.locator("button.resume")).to_have_count(0)
    finally:
        page.close()
    got = api.get(f"/api/runs/{run['id']}").json()
    assert got["status"] == "done" and got["steps"] == n
    assert _steps_dat(server, run["id"]) == spec["steps_dat"]
