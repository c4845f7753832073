"""A drive without a track: the frame spacing is said when it is assumed, on the command line
and in what the map API records for the map page."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from helpers import make_map, upload
from playwright.sync_api import Browser, expect

from app.settings import Settings
from app.testing import LiveServer
from vizloc.cli.main import main
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(Settings(data_dir=tmp_path_factory.mktemp("spacing"), viser=False)) as srv:
        yield srv


def test_build_map_without_a_track_or_spacing_warns_of_the_assumption(
    route_folders: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ref, _ = route_folders
    assert main(["build-map", str(ref), "-o", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert f"vizloc: warning: {ref} has no track and no --spacing-m" in err
    assert "assumed 1 m apart" in err
    assert main(["build-map", str(ref), "--spacing-m", "2", "-o", str(tmp_path / "b")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_the_map_page_says_when_the_frame_spacing_is_assumed(
    server: LiveServer, api: httpx.Client, tmp_path: Path, browser: Browser
) -> None:
    drive = tmp_path / "drive"
    generate_drive(drive, SynthConfig(duration_s=4, fps=8, width_px=160, height_px=120))
    src = upload(api, drive / "map.mp4")  # no track
    assumed = make_map(api, src["id"])
    given = make_map(api, src["id"], spacing_m=0.5)
    assert assumed["config"]["spacing_m"] == 1.0 and assumed["config"]["spacing_assumed"]
    assert assumed["config"]["use_track"] is False
    assert given["config"]["spacing_m"] == 0.5 and not given["config"]["spacing_assumed"]
    page = browser.new_page()
    try:
        page.goto(f"{server.url}/map.html?map={assumed['id']}")
        expect(page.locator("#map-note")).to_contain_text("assumed 1 m apart")
        page.goto(f"{server.url}/map.html?map={given['id']}")
        page.wait_for_selector('body[data-complete="true"]', timeout=30_000)
        expect(page.locator("#map-note")).to_be_hidden()
        # the library's map form offers the frame spacing for a drive without a track
        page.goto(f"{server.url}/")
        page.select_option("#map-form [name=source_id]", src["id"])
        expect(page.locator("#map-form [name=spacing_m]")).to_be_enabled()
        # and the run form's truth follows the query: no track, same frame count → index
        page.select_option("#run-form [name=map_id]", assumed["id"])
        page.select_option("#run-form [name=query_id]", src["id"])
        expect(page.locator("#run-form [name=truth]")).to_have_value("index")
    finally:
        page.close()


def test_the_slam_form_proposes_noise_for_a_corrected_carmen_log(
    server: LiveServer, api: httpx.Client, tmp_path: Path, browser: Browser
) -> None:
    from test_app_slam import carmen_slice

    log = carmen_slice(tmp_path)
    res = api.post(f"/api/sources?filename={log.name}", content=log.read_bytes())
    assert res.status_code == 201, res.text
    page = browser.new_page()
    try:
        page.goto(f"{server.url}/")
        page.select_option("#slam-form [name=source_id]", res.json()["id"])
        expect(page.locator("#slam-note")).to_contain_text("a corrected CARMEN log")
        expect(page.locator("#slam-form [name=sigma_xy_m]")).to_have_value("0.03")
        expect(page.locator("#slam-form [name=sigma_yaw_rad]")).to_have_value("0.01")
    finally:
        page.close()
