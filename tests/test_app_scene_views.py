"""The view registry: one viser client per view, bound by the socket's path; bounded, with the
least recently used idle view evicted; a client gone frees its view's layers.

Real viser server (:class:`app.scene.Presenter`) behind the proxy's gate, real sockets that
speak viser's protocol (the camera message a browser sends first); the browser tests of the
views are in ``test_app_scene_browser.py``.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import websockets

from app.scene import Focus, Viewport
from app.scene_route import RouteLayers, show_route
from app.scene_views import CAMERA_MODES, Presenter, camera_pose, view_of_path
from app.testing import free_port, viser_camera_message
from app.viser_proxy import PROXY_SECRET, SECRET_HEADER, install_gate
from vizloc.route.engine import LocalizeConfig
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import KeyframeMap, MapBuildConfig, build_map
from vizloc.route.run import run_localization
from vizloc.run.folder import STORE_DIR
from vizloc.run.store import RunStore
from vizloc.synth.drive import SynthConfig, generate_drive

CAMERA = viser_camera_message()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[KeyframeMap, Path]:
    root = tmp_path_factory.mktemp("views")
    generate_drive(root / "drive", SynthConfig(duration_s=5, fps=8, width_px=128, height_px=96))
    kmap = build_map(
        root / "drive" / "map.mp4",
        root / "map",
        MapBuildConfig(keyframe_spacing_m=2.0),
        track=root / "drive" / "map_track.csv",
    )
    run_localization(
        root / "map",
        root / "drive" / "query.mp4",
        root / "run",
        LocalizeConfig(filter=RouteFilterConfig(n_particles=200)),
        truth=root / "drive" / "query_track.csv",
    )
    return kmap, root / "run" / STORE_DIR


@pytest.fixture
def presenter() -> Iterator[Presenter]:
    install_gate()  # viser's handler then knows the path each socket was opened at
    p = Presenter("127.0.0.1", free_port(), max_views=2)
    yield p
    p.stop()


class Client:
    """A socket speaking viser's protocol to ``/views/<id>`` (what the proxy opens)."""

    def __init__(self, port: int, view_id: str) -> None:
        self.url = f"ws://127.0.0.1:{port}/views/{view_id}"
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.ws: Any = self._run(self._open())

    def _run(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(20)

    async def _open(self) -> Any:
        ws = await websockets.connect(
            self.url,
            subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
            additional_headers={SECRET_HEADER: PROXY_SECRET},
            max_size=None,
            open_timeout=10,
        )
        await ws.send(msgspec.msgpack.encode(CAMERA))  # viser registers a client on this

        async def drain() -> None:
            async for _ in ws:
                pass

        self.drain = self.loop.create_task(drain())
        return ws

    async def _close(self) -> None:
        await self.ws.close()
        await self.drain

    def close(self) -> None:
        if self.loop.is_closed():
            return
        self._run(self._close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


def until(ok: Callable[[], bool], timeout_s: float = 20) -> None:
    deadline = time.monotonic() + timeout_s
    while not ok():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _draw(kmap: KeyframeMap, store: RunStore, k: int) -> Callable[[Viewport], Any]:
    return lambda vp: show_route(vp, "run-a", "map-a", kmap, store, k, len(store))


def test_only_a_views_own_path_names_it() -> None:
    assert view_of_path("/views/view-0123456789ab") == "view-0123456789ab"
    assert view_of_path("/views/view-0123456789ab/") == "view-0123456789ab"
    for path in (None, "/", "/views/", "/views/run-0123456789ab", "/views/view-0123/x", "/x"):
        assert view_of_path(path) is None


def test_a_client_is_bound_to_its_view_and_draws_only_there(
    presenter: Presenter, recorded: tuple[KeyframeMap, Path]
) -> None:
    kmap, store_path = recorded
    a, b = presenter.views.create(), presenter.views.create(camera="route")
    with RunStore.open(store_path) as store:
        n = len(store)
        presenter.views.show(a, _draw(kmap, store, 3), {"run_id": "run-a"})  # before its client
        assert a.viewport is None and a.shown.step is None  # kept for when it connects
        ca, cb = Client(presenter.port, a.id), Client(presenter.port, b.id)
        try:
            until(lambda: a.shown.step == 3 and b.connected)
            assert a.client is not None and b.client is not None
            assert a.client.client_id != b.client.client_id
            assert isinstance(a.viewport, Viewport) and isinstance(a.viewport.layers, RouteLayers)
            assert b.viewport is not None and b.viewport.layers is None  # b shows nothing yet
            assert presenter.viewport.layers is None  # nothing drawn for every client
            # a's client-scoped particles are step 3's; b draws step n - 1 in its own scene
            presenter.views.show(b, _draw(kmap, store, n - 1), {"run_id": "run-a"})
            la, lb = a.viewport.layers, b.viewport.layers
            assert isinstance(lb, RouteLayers) and la is not lb
            assert la._cloud is not None and lb._cloud is not None
            for layers, k in ((la, 3), (lb, n - 1)):
                rec = store.read(k)
                expect = kmap.point_at(rec["particles"][:, 0].astype(np.float64))
                np.testing.assert_allclose(layers._cloud.points[:, :2], expect, atol=0.05)
            assert a.shown.step == 3 and b.shown.step == n - 1
            # the follow camera sits behind a's estimate; b's frames the route
            rec = store.read(3)
            pos, look = camera_pose("follow", la.focus())
            np.testing.assert_allclose(a.client.camera.position, pos, atol=1e-3)
            np.testing.assert_allclose(a.client.camera.look_at, look, atol=1e-3)
            assert la.focus().x_m == pytest.approx(float(rec["estimate_xy_m"][0]))
            np.testing.assert_allclose(b.client.camera.position, lb.focus().overview[0], atol=1e-3)
        finally:
            ca.close()
            cb.close()


def test_a_client_gone_frees_its_views_layers_and_a_new_one_redraws_it(
    presenter: Presenter, recorded: tuple[KeyframeMap, Path]
) -> None:
    kmap, store_path = recorded
    view = presenter.views.create()
    with RunStore.open(store_path) as store:
        first = Client(presenter.port, view.id)
        presenter.views.show(view, _draw(kmap, store, 5), {"run_id": "run-a"})
        until(lambda: view.shown.step == 5 and view.viewport is not None)
        first.close()
        until(lambda: not view.connected)
        assert view.viewport is None  # the layers (trail buffers, handles) are gone
        assert view.describe()["drawn"] is False and view.describe()["step"] == 5
        again = Client(presenter.port, view.id)  # a reloaded iframe: the same view, drawn again
        try:
            until(lambda: view.connects == 2 and view.viewport is not None)
            until(lambda: view.viewport is not None and view.viewport.layers is not None)
            assert view.shown.step == 5
        finally:
            again.close()


def test_the_registry_is_bounded_and_evicts_idle_views_first(
    presenter: Presenter, recorded: tuple[KeyframeMap, Path]
) -> None:
    reg = presenter.views
    assert reg.max_views == 2
    with pytest.raises(ValueError, match="camera"):
        reg.create(camera="sideways")
    v1 = reg.create()
    v2 = reg.create()
    c1 = Client(presenter.port, v1.id)
    try:
        until(lambda: v1.connected)
        v3 = reg.create()  # v1 is older but has a client: v2, idle, goes
        assert reg.get(v2.id) is None and reg.get(v1.id) is v1 and reg.get(v3.id) is v3
        assert reg.evicted == 1
        c1.close()
        until(lambda: not v1.connected)  # v1 idle now, used later than v3 was made
        v4 = reg.create()
        assert {v.id for v in reg.all()} == {v1.id, v4.id}
        assert reg.evicted == 2 and len(reg.all()) == reg.max_views
    finally:
        c1.close()
    # every view connected: the least recently used goes all the same
    a, b = Client(presenter.port, v1.id), Client(presenter.port, v4.id)
    try:
        until(lambda: v1.connected and v4.connected)
        reg.set_camera(v1, "north")  # v1 used last
        v5 = reg.create()
        assert {v.id for v in reg.all()} == {v1.id, v5.id}
        until(lambda: not v4.connected)  # released: its client keeps its last picture
        assert v4.viewport is None
    finally:
        a.close()
        b.close()
    assert reg.remove(v1.id) and not reg.remove(v1.id)


def test_a_socket_of_no_view_binds_nothing(presenter: Presenter) -> None:
    view = presenter.views.create()
    stray = Client(presenter.port, "view-000000000000")
    try:
        until(lambda: len(presenter.server.get_clients()) == 1)
        time.sleep(0.2)
        assert not view.connected
    finally:
        stray.close()


def test_camera_modes_look_at_the_estimate_or_frame_the_route() -> None:
    overview = ((1.0, 2.0, 30.0), (1.0, 5.0, 0.0))
    f = Focus(10.0, 20.0, np.pi / 2, 4.5, overview)  # heading north
    pos, look = camera_pose("follow", f)
    assert pos[0] == pytest.approx(10.0) and pos[1] < 20.0 < look[1]  # behind, looking ahead
    assert pos[2] > 0 and look[2] == 0.0
    pos, look = camera_pose("north", f)
    assert look == (10.0, 20.0, 0.0) and pos[2] > 20 and pos[1] < 20.0 and pos[0] == 10.0
    assert camera_pose("route", f) == overview == camera_pose("free", f)
    assert set(CAMERA_MODES) == {"follow", "north", "route", "free"}


def test_the_follow_cameras_hide_the_maps_frustums_and_keep_the_match(
    presenter: Presenter, recorded: tuple[KeyframeMap, Path]
) -> None:
    kmap, store_path = recorded
    view = presenter.views.create(camera="follow")
    with RunStore.open(store_path) as store:
        client = Client(presenter.port, view.id)
        try:
            presenter.views.show(view, _draw(kmap, store, 6), {"run_id": "run-a"})
            until(lambda: view.shown.step == 6 and view.viewport is not None)
            assert view.viewport is not None
            layers = view.viewport.layers
            assert isinstance(layers, RouteLayers) and layers._keyframes_cam is not None
            group = layers._keyframes_cam
            assert group.visible is False  # every key-frame frustum of the map hidden
            assert layers._best is not None and layers._best.visible  # the match stays
            assert layers._query is not None and layers._query.visible
            presenter.views.set_camera(view, "route")
            assert group.visible is True
            presenter.views.set_camera(view, "north")
            assert group.visible is False
            presenter.views.set_camera(view, "free")
            presenter.views.show(view, _draw(kmap, store, 7), {"run_id": "run-a"})
            assert group.visible is True and view.shown.step == 7
        finally:
            client.close()
