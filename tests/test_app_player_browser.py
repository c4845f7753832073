"""The run player in Debian Chromium (Playwright) on a real server: following a live run, the
Home / End keys, readable axis labels, the report of a finished run, the messages for an
unknown run and a bad step, the favicon, the bookmarks on the timeline and presenter mode.

Screenshots go to ``test-artifacts/`` (git-ignored).
"""

from __future__ import annotations

import contextlib
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers import map_and_query, poll, shot, wait_status
from playwright.sync_api import Browser, Page, expect
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("player-data")
    with LiveServer(Settings(data_dir=data, viser_port=free_port())) as srv:
        yield srv


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("player-drive")
    generate_drive(out, SynthConfig(duration_s=10, fps=8, width_px=160, height_px=120))
    return out


@pytest.fixture(scope="module")
def inputs(api: httpx.Client, drive: Path) -> tuple[str, str]:
    return map_and_query(api, drive, keyframe_spacing_m=2.0)


@pytest.fixture(scope="module")
def done_run(api: httpx.Client, inputs: tuple[str, str]) -> dict[str, Any]:
    map_id, query_id = inputs
    body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 400}
    run = api.post("/api/runs", json=body).json()
    return wait_status(api, f"/api/runs/{run['id']}", "done")


def _page(browser: Browser, errors: list[str]) -> Page:
    """A page whose uncaught errors go to ``errors``, except viser's own refused
    ``Function()`` in its iframe (its splat sorter; only viser's CSP has 'wasm-unsafe-eval',
    see tests/test_app_security_browser.py)."""
    page = browser.new_page(viewport={"width": 1400, "height": 900})

    def seen(exc: Exception) -> None:
        if "'wasm-unsafe-eval'" not in str(exc):
            errors.append(str(exc))

    page.on("pageerror", seen)
    return page


def _step(page: Page) -> int:
    return int(page.locator("body").get_attribute("data-step") or -1)


def _wait_step(page: Page, at_least: int, timeout_s: float = 15) -> int:
    """The shown step once it is ``at_least`` (polled: the CSP forbids wait_for_function's eval)."""
    deadline = time.monotonic() + timeout_s
    while (k := _step(page)) < at_least:
        assert time.monotonic() < deadline, f"the player stayed at step {k} (< {at_least})"
        page.wait_for_timeout(50)
    return k


def _scroll_y(page: Page) -> int:
    return int(page.evaluate("window.scrollY"))


def _unscrolled(page: Page, y: int) -> int:
    """Where the page stands at ``y`` if nothing scrolled it: the panels of another step may
    make it shorter, and the browser then clamps the offset to the new bottom."""
    return min(y, int(page.evaluate("document.documentElement.scrollHeight - innerHeight")))


def test_a_live_run_opened_at_step_0_stays_there_until_follow_is_on(
    server: LiveServer, api: httpx.Client, inputs: tuple[str, str], browser: Browser
) -> None:
    map_id, query_id = inputs
    # 80 frames at 0.4 s: the run must still be computing when "follow" is ticked (at 0.25 s
    # it once ended first, on a machine loaded by other work, and the follow box went away)
    body = {"map_id": map_id, "query_id": query_id, "n_particles": 300, "delay_s": 0.4}
    run = api.post("/api/runs", json={**body, "truth": "track"}).json()
    url = f"/api/runs/{run['id']}"
    poll(api, url, lambda r: r["steps"] >= 1)
    errors: list[str] = []
    page = _page(browser, errors)
    try:
        page.goto(f"{server.url}/run.html?run={run['id']}&step=0")
        page.wait_for_selector('body[data-step="0"]', timeout=30_000)
        expect(page.locator("#follow-box")).to_be_visible()
        expect(page.locator("#follow")).not_to_be_checked()
        # the run computes on; the player keeps showing step 0 while its cursor range grows
        poll(api, url, lambda r: r["steps"] >= 12)
        expect(page.locator("#cursor-label")).to_have_text(
            re.compile(r"^0 / (1[1-9]|[2-9]\d)$"), timeout=10_000
        )
        assert _step(page) == 0 and "step=0" in page.url
        # follow: the newest step, and each one after it
        page.check("#follow")
        first = int(page.locator("#scrub").get_attribute("max") or 0)
        _wait_step(page, first + 1, 30)
        n = api.get(url).json()["steps"]
        assert _step(page) >= min(n - 3, first + 1)
        # Home = step 0 (following stops), End = the newest step (following again); neither
        # scrolls the page. The run is paused meanwhile: follow is offered only while a run is
        # active, and on a loaded machine the run could otherwise end before End is pressed.
        assert api.post(f"{url}/pause").status_code == 200
        page.set_viewport_size({"width": 1400, "height": 500})  # a page taller than the window
        # scroll anchoring off: a panel above the fold that changes height with the step would
        # move the offset by itself; what is checked is that the keys do not scroll
        page.evaluate("document.documentElement.style.overflowAnchor = 'none'")
        page.evaluate("window.scrollTo(0, 100)")
        y = _scroll_y(page)
        page.locator("body").press("Home")
        page.wait_for_selector('body[data-step="0"]', timeout=10_000)
        expect(page.locator("#follow")).not_to_be_checked()
        assert _scroll_y(page) == _unscrolled(page, y)
        page.locator("body").press("End")
        expect(page.locator("#follow")).to_be_checked()
        _wait_step(page, 1, 10)
        assert _scroll_y(page) == _unscrolled(page, y)
        assert api.post(f"{url}/resume").status_code == 200
        # a run opened with no step follows by itself; at its end the follow box goes away
        other = _page(browser, errors)
        try:
            other.goto(f"{server.url}/run.html?run={run['id']}")
            expect(other.locator("#follow")).to_be_checked(timeout=10_000)
            done = wait_status(api, url, "done")
            other.wait_for_selector(f'body[data-step="{done["steps"] - 1}"]', timeout=30_000)
            expect(other.locator("#follow-box")).to_be_hidden(timeout=10_000)
        finally:
            other.close()
        assert errors == []
    finally:
        page.close()


def test_axis_labels_are_short_enough_for_the_axis(server: LiveServer, browser: Browser) -> None:
    page = browser.new_page()
    try:
        page.goto(f"{server.url}/run.html")
        got = page.evaluate(
            """async () => {
              const c = await import('/js/charts.js');
              const ctx = document.createElement('canvas').getContext('2d');
              ctx.font = '11px system-ui, sans-serif';
              const values = [1980, 2000, 0.5, 12.5, 98000, 1234567, -1980, 0.00002, 0, 999.9];
              return values.map((v) => [v, c.axisLabel(v), ctx.measureText(c.axisLabel(v)).width, c.PAD.l]);
            }"""
        )
        labels = {v: label for v, label, _, _ in got}
        assert labels[1980] == "1.98k" and labels[2000] == "2k" and labels[0.5] == "0.5"
        assert labels[98000] == "98k" and labels[1234567] == "1.23M" and labels[2e-5] == "2e-5"
        assert labels[999.9] == "1k"
        for v, label, width, pad in got:
            assert width <= pad - 4, f"{v} → {label!r} is {width:.1f} px, the axis has {pad - 4}"
    finally:
        page.close()


def test_the_report_of_a_finished_run_opens_in_a_tab_with_its_status_and_no_paths(
    server: LiveServer, api: httpx.Client, done_run: dict[str, Any], browser: Browser
) -> None:
    errors: list[str] = []
    page = _page(browser, errors)
    try:
        page.goto(f"{server.url}/run.html?run={done_run['id']}")
        page.wait_for_selector("body[data-step]", timeout=30_000)
        with page.expect_popup() as popup:
            page.click("#export-report")
        report = popup.value
        report.wait_for_load_state()
        title = report.title()
        assert title.startswith("vizloc run report: query.mp4 on ") and "/" not in title
        expect(report.locator("p", has_text="status")).to_contain_text("status done")
        assert "running" not in report.locator("body").inner_text()
        # the report lists the run's events, as the API does
        events = api.get(f"/api/runs/{done_run['id']}/events").json()["events"]
        rows = report.locator("h2:text('Events') + table tr")
        expect(rows).to_have_count(len(events) + 1)
        expect(rows.nth(1)).to_contain_text(events[0]["caption"])
        assert str(server.settings.data_dir) not in report.content()
        head = api.get(f"/api/runs/{done_run['id']}/report.html")
        assert head.headers["content-disposition"].startswith("inline")
        report.close()
        assert errors == []
    finally:
        page.close()


def test_an_unknown_run_and_a_bad_step_say_so(
    server: LiveServer, done_run: dict[str, Any], browser: Browser
) -> None:
    errors: list[str] = []
    page = _page(browser, errors)
    try:
        page.goto(f"{server.url}/run.html?run=run-nosuchrun")
        expect(page.locator("#run-message")).to_contain_text(
            'There is no run "run-nosuchrun" on this server.'
        )
        expect(page.locator("#timeline")).to_be_hidden()
        assert page.locator("img:visible, button:visible, iframe:visible").count() == 0
        page.goto(f"{server.url}/run.html")
        expect(page.locator("#run-message")).to_contain_text("run.html?run=<run id>")
        n = done_run["steps"]
        page.goto(f"{server.url}/run.html?run={done_run['id']}&step=abc")
        page.wait_for_selector('body[data-step="0"]', timeout=30_000)
        expect(page.locator("#run-message")).to_have_text(
            "step=abc is not a step number: showing step 0."
        )
        expect(page.locator("#cursor-label")).to_have_text(f"0 / {n - 1}")
        assert "NaN" not in page.locator("body").inner_text()
        page.goto(f"{server.url}/run.html?run={done_run['id']}&step={n + 50}")
        page.wait_for_selector(f'body[data-step="{n - 1}"]', timeout=30_000)
        expect(page.locator("#run-message")).to_have_text(
            f"step {n + 50} is beyond the {n} recorded steps: showing step {n - 1}."
        )
        assert errors == []
    finally:
        page.close()


def test_no_page_asks_for_a_missing_favicon(
    server: LiveServer, done_run: dict[str, Any], browser: Browser
) -> None:
    page = browser.new_page()
    missing: list[str] = []
    icons: list[int] = []
    page.on("response", lambda r: missing.append(r.url) if r.status == 404 else None)
    page.on("response", lambda r: icons.append(r.status) if "favicon" in r.url else None)
    try:
        for path in ("/", f"/run.html?run={done_run['id']}", "/compare.html", "/map.html"):
            page.goto(server.url + path)
            # a page that polls (the library while another test's run is still going, under
            # load) may never go idle; its first requests have all been answered by then
            with contextlib.suppress(PlaywrightTimeout):
                page.wait_for_load_state("networkidle", timeout=10_000)
        assert missing == []
        assert icons and set(icons) == {200}
        assert httpx.get(f"{server.url}/favicon.ico").status_code == 200
    finally:
        page.close()


def test_bookmarks_on_the_timeline_jump_to_their_step(
    server: LiveServer, api: httpx.Client, done_run: dict[str, Any], browser: Browser
) -> None:
    events = api.get(f"/api/runs/{done_run['id']}/events").json()
    assert events["steps"] == done_run["steps"]
    kinds = [e["kind"] for e in events["events"]]
    assert "localized" in kinds, events
    errors: list[str] = []
    page = _page(browser, errors)
    try:
        page.goto(f"{server.url}/run.html?run={done_run['id']}&step=0")
        page.wait_for_selector(f'body[data-events="{len(kinds)}"]', timeout=30_000)
        marks = page.locator("#event-marks .event-mark")
        expect(marks).to_have_count(len(kinds))
        target = events["events"][-1]
        # its own mark: events of other kinds may share its step (lost and left_map)
        at = f'.event-mark.kind-{target["kind"]}[data-step="{target["step"]}"]'
        mark = page.locator(f"#event-marks {at}")
        assert target["caption"] in (mark.get_attribute("title") or "")
        mark.click()
        page.wait_for_selector(f'body[data-step="{target["step"]}"]', timeout=30_000)
        assert f"step={target['step']}" in page.url
        expect(page.locator("#event-caption")).to_be_visible()
        shot(page, "run-player-bookmarks.png")
        assert errors == []
    finally:
        page.close()


def test_presenter_mode_shows_the_scene_large_big_numbers_and_plays(
    server: LiveServer, api: httpx.Client, done_run: dict[str, Any], browser: Browser
) -> None:
    rid, n = done_run["id"], done_run["steps"]
    series = api.get(f"/api/runs/{rid}/series").json()
    errors: list[str] = []
    page = _page(browser, errors)
    try:
        page.goto(f"{server.url}/run.html?run={rid}&step=10&present=1")
        page.wait_for_selector('body.present[data-step="10"]', timeout=30_000)
        expect(page.locator("header")).to_be_hidden()
        expect(page.locator("#chart-error")).to_be_hidden()
        expect(page.locator("#job-pause")).to_be_hidden()
        expect(page.locator("#query-frame")).to_be_visible()
        expect(page.locator("#p-error")).to_have_text(f"{series['error'][10]:.1f} m")
        expect(page.locator("#p-state")).to_have_text(series["localization"][10])
        speed = re.compile(r"^\d+\.\d m/s$") if series["converged"][10] else re.compile("^–$")
        expect(page.locator("#p-speed")).to_have_text(speed)
        box = page.locator("#viser").bounding_box()
        assert box is not None and box["width"] > 0.5 * 1400 and box["height"] > 0.55 * 900
        # keys: End, Home, space
        page.locator("body").press("End")
        page.wait_for_selector(f'body[data-step="{n - 1}"]', timeout=10_000)
        page.locator("body").press("Home")
        page.wait_for_selector('body[data-step="0"]', timeout=10_000)
        page.locator("body").press("ArrowRight")
        page.wait_for_selector('body[data-step="1"]', timeout=10_000)
        page.locator("body").press(" ")
        _wait_step(page, 5, 10)
        page.locator("body").press(" ")
        expect(page.locator("body")).to_have_attribute("data-playing", "false")
        # auto-play from a chosen step at a chosen speed
        page.select_option("#speed", "2")
        page.fill("#p-from", "20")
        page.click("#p-play")
        _wait_step(page, 28, 10)
        page.click("#p-play")  # again: back to 20
        page.locator("body").press(" ")
        assert 20 <= _step(page) < n
        # a caption under the scene at an event
        ev = api.get(f"/api/runs/{rid}/events").json()["events"][0]
        page.locator(f'#event-marks .event-mark[data-step="{ev["step"]}"]').first.click()
        expect(page.locator("#event-caption")).to_have_text(ev["caption"])
        shot(page, "presenter.png")
        page.locator("body").press("Escape")
        expect(page.locator("header")).to_be_visible()
        assert "present=1" not in page.url
        # the button goes back into presenter mode; a link plays at once at its speed
        page.click("#present")
        expect(page.locator("#present-bar")).to_be_visible()
        page.goto(f"{server.url}/run.html?run={rid}&step=0&present=1&play=1&speed=4")
        _wait_step(page, 16, 15)
        assert errors == []
    finally:
        page.close()


def test_the_charts_zoom_together_keep_the_cursor_and_pick_a_step(
    server: LiveServer, done_run: dict[str, Any], browser: Browser
) -> None:
    rid, n = done_run["id"], done_run["steps"]
    errors: list[str] = []
    page = _page(browser, errors)
    try:
        page.goto(f"{server.url}/run.html?run={rid}&step=30")
        page.wait_for_selector('body[data-step="30"]', timeout=30_000)
        err, ess = page.locator("#chart-error"), page.locator("#chart-ess")
        expect(err).to_have_attribute("data-x-max", str(n - 1))
        expect(err.locator(".u-legend")).to_contain_text("error (m)")
        expect(ess.locator(".u-legend")).to_contain_text("ESS")
        # the cursor line of step 30 sits where uPlot puts step 30 (the chart in view: the
        # mouse acts inside the viewport only)
        ess.scroll_into_view_if_needed()
        over = err.locator(".u-over").bounding_box()
        line = err.locator(".chart-cursor").bounding_box()
        assert over is not None and line is not None
        assert abs(line["x"] - (over["x"] + over["width"] * 30 / (n - 1))) < 4
        # drag over the first half of the error chart: both charts show those steps only
        y = over["y"] + over["height"] / 2
        page.mouse.move(over["x"] + 2, y)
        page.mouse.down()
        page.mouse.move(over["x"] + over["width"] / 2, y, steps=8)
        page.mouse.up()
        expect(ess).to_have_attribute("data-x-max", re.compile(r"^\d+$"))
        hi = int(ess.get_attribute("data-x-max") or 0)
        assert n // 2 - 3 <= hi <= n // 2 + 3, hi
        assert err.get_attribute("data-x-max") == ess.get_attribute("data-x-max")
        assert _step(page) == 30  # a drag picks no step
        # a click picks the step under the pointer
        page.mouse.click(over["x"] + over["width"] * 0.25, y)
        k = round(0.25 * hi)
        deadline = time.monotonic() + 15
        while _step(page) == 30:
            assert time.monotonic() < deadline, "the click picked no step"
            page.wait_for_timeout(50)
        assert abs(_step(page) - k) <= 2, (_step(page), k)
        # a double click shows every step again
        page.mouse.dblclick(over["x"] + over["width"] * 0.75, y)
        expect(ess).to_have_attribute("data-x-max", str(n - 1))
        assert errors == []
    finally:
        page.close()
