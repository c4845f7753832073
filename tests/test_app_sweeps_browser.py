"""The sweeps page in the browser (Debian Chromium through Playwright, a real server and Ray):
the heatmap of a finished sweep; clicking a cell opens its worst trial in the run player at
that trial's worst step; selecting two cells opens their trials in the compare view.

Screenshots go to ``test-artifacts/`` (``sweeps.png``; ``docs/sweeps.png`` is this one).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from helpers import map_and_query, poll, shot
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    settings = Settings(data_dir=tmp_path_factory.mktemp("sweep-browser"), viser=False)
    with LiveServer(settings.model_copy(update={"sweep_workers": 2})) as s:
        yield s


@pytest.fixture(scope="module")
def sweep(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    drive = tmp_path_factory.mktemp("sweep-browser-drive")
    generate_drive(drive, SynthConfig(duration_s=6, fps=8, width_px=128, height_px=96))
    map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
    spec = {
        "seeds": [0],
        "case": [{"name": "synth", "map_id": map_id, "query_id": query_id, "truth": "track",
                  "tolerance": 2.0}],
        "grid": {"filter.likelihood_lambda": [0.2, 0.6, 1.5], "filter.n_particles": [60, 300]},
        "goal": {"metric": "fraction_within_tolerance", "at_least": 0.8},
    }  # fmt: skip
    res = api.post("/api/sweeps", params={"name": "lambda × particles"}, json=spec)
    assert res.status_code == 202, res.text
    done = poll(api, f"/api/sweeps/{res.json()['id']}", lambda b: b["status"] != "queued"
                and b["status"] != "running", timeout_s=600)  # fmt: skip
    assert done["status"] == "done" and done["done"] == 6, done
    return dict(done)


def _real(errors: list[str]) -> list[str]:
    """The page's errors but the browser's own request for /favicon.ico (the app has none)."""
    failed = [e for e in errors if e[:1].isdigit()]
    if all("/favicon.ico" in e for e in failed):  # its console line says only "404"
        return [
            e for e in errors if not e.startswith("Failed to load resource") and e not in failed
        ]
    return errors


def _cell_trial(sweep: dict[str, Any], lam: float, n: int) -> dict[str, Any]:
    return next(
        t
        for t in sweep["trials"]
        if t["params"] == {"filter.likelihood_lambda": lam, "filter.n_particles": n}
    )


def test_a_heatmap_cell_opens_its_trial_at_the_worst_step_and_two_cells_compare(
    server: LiveServer, sweep: dict[str, Any], browser: Browser
) -> None:
    page = browser.new_page(viewport={"width": 1300, "height": 1000})
    errors: list[str] = []  # a CSP refusal, a script error or a failed request shows here
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    try:
        page.goto(f"{server.url}/sweeps.html?sweep={sweep['id']}")
        expect(page.locator("body")).to_have_attribute("data-sweep-status", "done", timeout=30_000)
        expect(page.locator("#metric")).to_have_value("fraction_within_tolerance")
        expect(page.locator("#axis-x")).to_have_value("filter.likelihood_lambda")
        expect(page.locator("#axis-y")).to_have_value("filter.n_particles")
        cells = page.locator("#heatmap td.cell")
        expect(cells).to_have_count(6)
        expect(page.locator("#trials tbody tr")).to_have_count(6)
        shot(page, "sweeps.png")
        assert _real(errors) == []  # of the sweeps page
        # a cell shows its trial's metric (one seed, one case: the cell is one trial)
        t = _cell_trial(sweep, 0.6, 300)
        cell = page.locator("#heatmap td.cell[data-x='0.6'][data-y='300']")
        expect(cell).to_have_text(f"{t['metrics']['fraction_within_tolerance']:.3f}")
        assert cell.get_attribute("data-run") == t["run_id"]
        cell.click()
        page.wait_for_url("**/run.html?run=*", timeout=30_000)
        assert page.url.endswith(f"run={t['run_id']}&step={t['worst_step']}")
        expect(page.locator("body")).to_have_attribute(
            "data-step", str(t["worst_step"]), timeout=30_000
        )
        # back on the sweep: select two cells, compare them
        errors.clear()  # (the run player's own)
        page.goto(f"{server.url}/sweeps.html?sweep={sweep['id']}")
        expect(page.locator("body")).to_have_attribute("data-sweep-status", "done", timeout=30_000)
        a, b = _cell_trial(sweep, 0.2, 60), _cell_trial(sweep, 1.5, 300)
        expect(page.locator("#compare-cells")).to_be_disabled()
        page.locator("#heatmap td.cell[data-x='0.2'][data-y='60']").click(modifiers=["Control"])
        page.locator("#heatmap td.cell[data-x='1.5'][data-y='300']").click(modifiers=["Shift"])
        expect(page.locator("#heatmap td.cell.selected")).to_have_count(2)
        assert _real(errors) == []
        page.click("#compare-cells")
        page.wait_for_url("**/compare.html?runs=*", timeout=30_000)
        assert page.url.endswith(f"runs={a['run_id']},{b['run_id']}")
        expect(page.locator("#runs tbody tr")).to_have_count(2, timeout=30_000)
        expect(page.locator("#runs thead")).to_contain_text("filter.likelihood_lambda")
    finally:
        page.close()


def test_the_index_page_links_to_the_sweeps_page(server: LiveServer, browser: Browser) -> None:
    page = browser.new_page()
    try:
        page.goto(server.url + "/")
        page.click("#nav-sweeps")
        page.wait_for_url("**/sweeps.html", timeout=10_000)
        expect(page.locator("#sweep-form textarea")).to_be_visible()
    finally:
        page.close()
