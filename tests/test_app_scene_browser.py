"""A 3-D view per tab, in Debian Chromium (Playwright) against a real server: two tabs on two
runs (a visual run, a SLAM run on a real CARMEN slice) keep their own scene, step and camera;
viser's panel starts minimised and our toggle shows it; the follow camera moves with the step;
the compare page draws one 3-D trail per run with a legend of the runs.

What each viser client has is read on the server (``GET /api/views/{id}`` and the view's
layers); screenshots go to ``test-artifacts/`` (``scene-two-tabs-*.png``,
``scene-follow-*.png``, ``compare-3d.png``).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from helpers import ARTIFACTS, decode, map_and_query, settled, shot, wait_status
from playwright.sync_api import Browser, Page, expect
from test_app_scene_views import Client, until
from test_app_slam import carmen_slice

from app.scene_compare import CompareLayers, run_color
from app.scene_route import RouteLayers
from app.scene_slam import SlamLayers
from app.scene_views import View, camera_pose
from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("scene-browser")
    with LiveServer(Settings(data_dir=data, viser_port=free_port())) as srv:
        yield srv


@pytest.fixture(scope="module")
def runs(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A finished visual run, two forks of it and a finished SLAM run."""
    drive = tmp_path_factory.mktemp("scene-drive")
    generate_drive(drive, SynthConfig(duration_s=8, fps=8, width_px=160, height_px=120))
    map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
    body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 300, "seed": 1}
    visual = wait_status(api, f"/api/runs/{api.post('/api/runs', json=body).json()['id']}", "done")
    forks = []
    for step, value in ((5, 0.15), (20, 4.0)):
        res = api.post(
            f"/api/runs/{visual['id']}/fork",
            json={"step": step, "params": {"filter.likelihood_lambda": value}},
        )
        assert res.status_code == 202, res.text
        forks.append(wait_status(api, f"/api/runs/{res.json()['id']}", "done"))
    log = carmen_slice(tmp_path_factory.mktemp("scene-log"))
    src = api.post(f"/api/sources?filename={log.name}", content=log.read_bytes()).json()
    res = api.post("/api/runs", json={"kind": "slam", "source_id": src["id"], "n_particles": 20})
    assert res.status_code == 202, res.text
    slam = wait_status(api, f"/api/runs/{res.json()['id']}", "done", timeout_s=120)
    return {"visual": visual, "forks": forks, "slam": slam}


ARTIFACTS.mkdir(exist_ok=True)


def _view(server: LiveServer, page: Page, frame: str) -> View:
    view_id = page.locator(frame).get_attribute("data-view")
    assert view_id is not None
    view = server.app.state.vizloc.presenter.views.get(view_id)
    assert view is not None
    return view


def _scrub(page: Page, k: int) -> None:
    page.locator("#scrub").evaluate(
        "(e, v) => { e.value = v; e.dispatchEvent(new Event('input')); }", str(k)
    )
    page.wait_for_selector(f'body[data-scene-step="{k}"]', timeout=30_000)


def _colour_pixels(png: bytes, color: str, tol: int = 60) -> int:
    bgr = decode(png).astype(int)
    rgb = np.array([int(color[i : i + 2], 16) for i in (1, 3, 5)])
    return int(np.sum(np.abs(bgr[..., ::-1] - rgb).sum(axis=2) < tol))


def _player(browser: Browser, server: LiveServer, run_id: str, k: int) -> Page:
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(f"{server.url}/run.html?run={run_id}&step={k}")
    page.wait_for_selector(f'body[data-scene-step="{k}"]', timeout=60_000)
    return page


def test_two_tabs_on_two_runs_keep_their_own_scene_step_and_camera(
    server: LiveServer, api: httpx.Client, runs: dict[str, Any], browser: Browser
) -> None:
    visual, slam = runs["visual"], runs["slam"]
    kv, ks = visual["steps"] // 2, slam["steps"] - 3
    a = _player(browser, server, visual["id"], kv)
    b = _player(browser, server, slam["id"], ks)
    try:
        va, vb = _view(server, a, "#viser"), _view(server, b, "#slam-viser")
        assert va.id != vb.id
        expect(a.locator("#viser")).to_have_attribute("src", f"/viser/views/{va.id}/")
        for page, view, frame in ((a, va, "#viser"), (b, vb, "#slam-viser")):
            page.frame_locator(frame).locator("canvas").first.wait_for(timeout=30_000)
            _connected(api, view)
        ga, gb = api.get(f"/api/views/{va.id}").json(), api.get(f"/api/views/{vb.id}").json()
        assert (ga["run_id"], ga["step"], ga["kind"]) == (visual["id"], kv, "visual")
        assert (gb["run_id"], gb["step"], gb["kind"]) == (slam["id"], ks, "slam")
        assert ga["client_id"] != gb["client_id"]
        # each viser client has its own kind's layers, of its own step
        assert va.viewport is not None and isinstance(va.viewport.layers, RouteLayers)
        assert vb.viewport is not None and isinstance(vb.viewport.layers, SlamLayers)
        est = api.get(f"/api/runs/{visual['id']}/steps/{kv}", params={"particles": False}).json()
        assert va.viewport.layers.focus().x_m == pytest.approx(est["estimate_xy_m"][0], abs=1e-6)
        cam_a = ga["camera_pose"]
        shots = {}
        for name, page, frame in (("visual", a, "#viser"), ("slam", b, "#slam-viser")):
            shots[name] = settled(page.locator(frame).screenshot, lambda png: True, 3)
            (ARTIFACTS / f"scene-two-tabs-{name}.png").write_bytes(shots[name])
        # the SLAM tab scrubs and changes its camera: the visual tab's view does not move
        _scrub(b, 2)
        b.select_option(".scene-camera", "north")
        b.wait_for_selector('body[data-scene-camera="north"]')
        gb = api.get(f"/api/views/{vb.id}").json()
        ga = api.get(f"/api/views/{va.id}").json()
        assert (gb["step"], gb["camera"]) == (2, "north")
        assert (ga["run_id"], ga["step"], ga["camera"]) == (visual["id"], kv, "follow")
        assert ga["camera_pose"] == cam_a
        assert isinstance(va.viewport.layers, RouteLayers)
        # the legend beside each view names its own layers
        expect(a.locator(".scene-legend")).to_contain_text("best-matching key frame")
        expect(b.locator(".scene-legend")).to_contain_text("scan rays")
        expect(b.locator(".scene-legend")).not_to_contain_text("key frame")
        shot(a, "scene-two-tabs-player.png")
    finally:
        a.close()
        b.close()


def _connected(api: httpx.Client, view: View, timeout_s: float = 60) -> None:
    import time

    deadline = time.monotonic() + timeout_s
    while not (view.connected and view.describe()["drawn"]):
        assert time.monotonic() < deadline, api.get(f"/api/views/{view.id}").json()
        time.sleep(0.1)


def test_viser_panel_is_minimised_and_the_toggle_shows_it(
    server: LiveServer, api: httpx.Client, runs: dict[str, Any], browser: Browser
) -> None:
    page = _player(browser, server, runs["visual"]["id"], 3)
    try:
        view = _view(server, page, "#viser")
        frame = page.frame_locator("#viser")
        frame.locator("canvas").first.wait_for(timeout=30_000)
        _connected(api, view)
        save = frame.get_by_text("Save Canvas")
        expect(save).to_be_hidden(timeout=30_000)
        # the minimised panel's bar names what the view shows, not viser's "Connected"
        run_id = runs["visual"]["id"]
        expect(frame.get_by_text(f"{run_id} · step 3", exact=True)).to_be_visible(timeout=30_000)
        expect(frame.get_by_text("Connected", exact=True)).to_have_count(0)
        page.check(".scene-panels")
        page.wait_for_selector('body[data-scene-panels="true"]')
        expect(save).to_be_visible(timeout=30_000)
        assert api.get(f"/api/views/{view.id}").json()["panels"] is True
        page.uncheck(".scene-panels")
        expect(save).to_be_hidden(timeout=30_000)
    finally:
        page.close()


def test_the_follow_camera_moves_with_the_step_and_route_frames_the_run(
    server: LiveServer, api: httpx.Client, runs: dict[str, Any], browser: Browser
) -> None:
    visual = runs["visual"]
    k0, k1 = 8, visual["steps"] - 5
    page = _player(browser, server, visual["id"], k0)
    try:
        view = _view(server, page, "#viser")
        page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=30_000)
        _connected(api, view)
        poses = {}
        for k in (k0, k1):
            _scrub(page, k)
            got = api.get(f"/api/views/{view.id}").json()
            assert (got["step"], got["camera"]) == (k, "follow")
            assert view.viewport is not None and view.viewport.layers is not None
            focus = view.viewport.layers.focus()
            step = api.get(f"/api/runs/{visual['id']}/steps/{k}", params={"particles": False})
            assert focus.x_m == pytest.approx(step.json()["estimate_xy_m"][0], abs=1e-6)
            pos, look = camera_pose("follow", focus)
            np.testing.assert_allclose(got["camera_pose"]["position"], pos, atol=1e-3)
            np.testing.assert_allclose(got["camera_pose"]["look_at"], look, atol=1e-3)
            poses[k] = got["camera_pose"]
            png = settled(page.locator("#viser").screenshot, lambda png: True, 3)
            (ARTIFACTS / f"scene-follow-{k}.png").write_bytes(png)
        gap = np.subtract(poses[k1]["position"], poses[k0]["position"])
        assert np.linalg.norm(gap[:2]) > 5.0  # the camera went along with the vehicle
        layers = view.viewport.layers
        assert isinstance(layers, RouteLayers) and layers._keyframes_cam is not None
        assert layers._keyframes_cam.visible is False  # following: the map's frustums hidden
        shot(page, "scene-follow-player.png")
        # "whole route": the overview camera, and scrubbing no longer moves it
        page.select_option(".scene-camera", "route")
        page.wait_for_selector('body[data-scene-camera="route"]')
        overview = view.viewport.layers.focus().overview
        got = api.get(f"/api/views/{view.id}").json()
        np.testing.assert_allclose(got["camera_pose"]["position"], overview[0], atol=1e-3)
        assert layers._keyframes_cam.visible is True  # the whole route: every frustum again
        _scrub(page, k0)
        assert api.get(f"/api/views/{view.id}").json()["camera_pose"] == got["camera_pose"]
    finally:
        page.close()


def test_compare_draws_one_3d_trail_per_run_with_a_legend_of_the_runs(
    server: LiveServer, api: httpx.Client, runs: dict[str, Any], browser: Browser
) -> None:
    ids = [runs["visual"]["id"], *(f["id"] for f in runs["forks"])]
    page = browser.new_page(viewport={"width": 1400, "height": 1300})
    try:
        page.goto(f"{server.url}/compare.html?runs={','.join(ids)}&step=40")
        page.wait_for_selector('body[data-scene-input="40"]', timeout=60_000)
        view = _view(server, page, "#compare-viser")
        page.frame_locator("#compare-viser").locator("canvas").first.wait_for(timeout=30_000)
        _connected(api, view)
        got = api.get(f"/api/views/{view.id}").json()
        assert (got["runs"], got["input"], got["kind"]) == (ids, 40, "visual")
        assert view.viewport is not None
        layers = view.viewport.layers
        assert isinstance(layers, CompareLayers) and len(layers._trails) == 3
        # each run's trail ends at its estimate at input 40 (the three runs differ after it)
        cmp = api.get("/api/compare", params={"runs": ",".join(ids)}).json()
        for i, rid in enumerate(ids):
            s = cmp["series"][rid]
            j = s["align"].index(40)
            tip = layers._trails[i].drawn()[-1, 1, :2]
            np.testing.assert_allclose(tip, [s["xy_m"][0][j], s["xy_m"][1][j]], atol=0.05)
            assert cmp["runs"][i]["color"] == run_color(i)
        legend = page.locator(".scene-legend li")
        expect(legend).to_have_count(len(ids) + 2)  # the runs, the truth, the route
        expect(legend.nth(1)).to_contain_text("filter.likelihood_lambda")
        png = settled(
            page.locator("#compare-viser").screenshot,
            lambda png: all(_colour_pixels(png, run_color(i)) > 30 for i in range(3)),
        )
        (ARTIFACTS / "compare-3d-view.png").write_bytes(png)
        for i in range(3):
            assert _colour_pixels(png, run_color(i)) > 30, f"no trail of run {i} in 3-D"
        shot(page, "compare-3d.png")
        # the cursor moves the 3-D trails too
        page.keyboard.press("ArrowRight")
        page.wait_for_selector('body[data-scene-input="41"]', timeout=30_000)
        assert api.get(f"/api/views/{view.id}").json()["input"] == 41
    finally:
        page.close()


def test_a_view_of_the_api_is_bounded_and_bad_requests_are_refused(
    server: LiveServer, api: httpx.Client, runs: dict[str, Any]
) -> None:
    made = api.post("/api/views", json={"camera": "north"})
    assert made.status_code == 201
    view = made.json()
    assert view["camera"] == "north" and view["connected"] is False
    assert view["viewer"] == f"/viser/views/{view['id']}/"
    page = api.get(view["viewer"])
    assert page.status_code == 200 and b"Viser client" in page.content
    url = f"/api/views/{view['id']}"
    r = api.put(f"{url}/run", json={"run_id": runs["slam"]["id"], "step": 0})
    assert r.status_code == 200 and r.json()["step"] is None  # drawn once its client connects
    assert api.put(f"{url}/camera", json={"mode": "sideways"}).status_code == 422
    assert (
        api.put(f"{url}/run", json={"run_id": runs["slam"]["id"], "step": 10**6}).status_code == 404
    )
    both = [runs["visual"]["id"], runs["slam"]["id"]]
    r = api.put(f"{url}/compare", json={"runs": both, "input": 0})
    assert r.status_code == 422 and "one kind over one input" in r.json()["detail"]
    # a SLAM comparison draws the first run's grid under the trails once a client connects
    r = api.put(f"{url}/compare", json={"runs": [runs["slam"]["id"]], "input": 30})
    assert r.status_code == 200 and r.json()["runs"] == [runs["slam"]["id"]]
    presenter = server.app.state.vizloc.presenter
    client = Client(presenter.port, view["id"])
    try:
        until(lambda: presenter.views.get(view["id"]).describe()["drawn"])
        layers = presenter.views.get(view["id"]).viewport.layers
        assert isinstance(layers, CompareLayers) and len(layers._trails) == 1
        assert [e.name for e in layers.legend()][:2] == [runs["slam"]["id"], "truth"]
    finally:
        client.close()
    listed = api.get("/api/views").json()
    assert listed["max_views"] == 2 * server.settings.max_viewers
    assert view["id"] in {v["id"] for v in listed["views"]}
    assert api.delete(url).status_code == 204
    assert api.get(url).status_code == 404
    assert api.put(f"{url}/run", json={"run_id": runs["slam"]["id"], "step": 0}).status_code == 404
