"""Debian Chromium against a dashboard with a token: the 3-D view comes through ``/viser/``.

A real uvicorn server on 127.0.0.1 with an explicit token (enforced as off loopback), a real
map and run made through the API with the bearer token; the browser opens the run player with
``?token=`` once, and the viser iframe — loaded from the app's own origin and connected back
through the proxy's WebSocket — renders a non-blank scene. A browser without the token gets
401 for the page, the viser client and the live socket. Screenshots go to ``test-artifacts/``.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import websockets
from helpers import ARTIFACTS, map_and_query, non_background_fraction, settled, wait_status
from playwright.sync_api import Browser, WebSocket

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.synth.drive import SynthConfig, generate_drive

TOKEN = "browser-token-0123456789abcdef"
BEARER = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("auth-browser-data")
    with LiveServer(Settings(data_dir=data, viser_port=free_port(), token=TOKEN)) as srv:
        yield srv


@pytest.fixture(scope="module")
def run_id(server: LiveServer, tmp_path_factory: pytest.TempPathFactory) -> str:
    """A finished run (map drive → map → query drive), made through the API with the token."""
    drive = tmp_path_factory.mktemp("auth-browser-drive")
    generate_drive(drive, SynthConfig(duration_s=6, fps=8, width_px=160, height_px=120))
    with httpx.Client(base_url=server.url, timeout=60, headers=BEARER) as api:
        map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
        body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 400}
        run = api.post("/api/runs", json=body).json()
        wait_status(api, f"/api/runs/{run['id']}", "done")
        rid: str = run["id"]
        return rid


def test_the_live_socket_streams_with_the_token_and_refuses_without(
    server: LiveServer, run_id: str
) -> None:
    url = server.url.replace("http://", "ws://") + f"/api/runs/{run_id}/live?start=0"

    async def session() -> tuple[int, list[dict[str, Any]]]:
        with pytest.raises(websockets.InvalidStatus) as refused:
            await websockets.connect(url, open_timeout=10)
        got = []
        async with websockets.connect(url, additional_headers=BEARER, open_timeout=10) as ws:
            async for raw in ws:
                got.append(json.loads(raw))
        return refused.value.response.status_code, got

    status, messages = asyncio.run(session())
    assert status == 401
    steps = [m["step"] for m in messages if m["type"] == "step"]
    total = httpx.get(f"{server.url}/api/runs/{run_id}", headers=BEARER).json()["steps"]
    assert steps == list(range(total)) and total > 10
    assert messages[-1] == {**messages[-1], "type": "status", "status": "done"}


def test_the_run_player_shows_the_3d_view_through_the_authenticated_proxy(
    server: LiveServer, run_id: str, browser: Browser
) -> None:
    # without the token: the page, viser's client and the socket are all closed
    stranger = browser.new_page()
    try:
        for path in (f"/run.html?run={run_id}", "/viser/", "/api/config"):
            response = stranger.goto(server.url + path)
            assert response is not None and response.status == 401, path
        assert "access token" in stranger.content()
    finally:
        stranger.close()

    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    sockets: list[WebSocket] = []
    page.on("websocket", sockets.append)
    try:
        k = 12
        response = page.goto(f"{server.url}/run.html?run={run_id}&step={k}&token={TOKEN}")
        assert response is not None and response.status == 200
        assert page.url == f"{server.url}/run.html?run={run_id}&step={k}"  # token dropped
        cookies = page.context.cookies()
        assert [(c["httpOnly"], c["sameSite"]) for c in cookies] == [(True, "Strict")]
        page.wait_for_selector(f'body[data-step="{k}"]', timeout=30_000)
        page.wait_for_selector(f'body[data-scene-step="{k}"]', timeout=30_000)
        view_id = page.locator("#viser").get_attribute("data-view")
        assert page.locator("#viser").get_attribute("src") == f"/viser/views/{view_id}/"
        frame = page.frame_locator("#viser")
        frame.locator("canvas").first.wait_for(timeout=30_000)
        png = settled(
            page.locator("#viser").screenshot, lambda s: non_background_fraction(s) > 0.02
        )
        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / "auth-viser-proxy.png").write_bytes(png)
        page.screenshot(path=str(ARTIFACTS / "auth-run-player.png"), full_page=True)
        assert non_background_fraction(png) > 0.02, "the proxied viser view looks blank"
        # the viser client connected back through the app's origin, not viser's own port
        viser_port = httpx.get(f"{server.url}/api/config", headers=BEARER).json()["viser_port"]
        urls = [ws.url for ws in sockets]
        assert f"ws://127.0.0.1:{server.settings.port}/viser/views/{view_id}" in urls, urls
        assert not any(f":{viser_port}" in u for u in urls), urls
        # the recording link plays through the proxy as well
        link = page.locator("#export-viser").get_attribute("href")
        assert link is not None and link.startswith(f"{server.url}/viser/?playbackPath=")
    finally:
        page.close()


def test_a_stale_cookie_after_a_restart_is_refused(server: LiveServer, browser: Browser) -> None:
    context = browser.new_context()
    try:
        name = f"vizloc_token_{server.settings.port}"
        context.add_cookies([{"name": name, "value": "x" * 30, "url": server.url}])
        page = context.new_page()
        response = page.goto(server.url + "/")
        assert response is not None and response.status == 401
        assert "stale" in page.content()
        response = page.goto(server.url + f"/?token={TOKEN}")  # the fresh link replaces it
        assert response is not None and response.status == 200
        assert page.url == server.url + "/"
    finally:
        context.close()
