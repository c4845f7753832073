"""The viser presenter: static layers once, per step only property updates; the viser port."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import viser.transforms

from app.scene import TRAIL_CHUNK, ChunkedTrail, camera_wxyz, collapsed, segments, weight_colors
from app.scene_route import (
    PARTICLE_Z_M,
    belief_edges,
    belief_histogram,
    heat_colors,
    overview_camera,
    record_run,
    show_route,
)
from app.scene_views import Presenter
from app.settings import Settings
from app.testing import LiveServer, free_port
from app.viser_proxy import PROXY_SECRET, SECRET_HEADER
from vizloc.route.engine import LocalizeConfig
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import KeyframeMap, MapBuildConfig, build_map
from vizloc.route.run import run_localization
from vizloc.run.folder import STORE_DIR
from vizloc.run.store import RunStore
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[KeyframeMap, Path]:
    root = tmp_path_factory.mktemp("scene")
    generate_drive(root / "drive", SynthConfig(duration_s=6, fps=8, width_px=128, height_px=96))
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
        LocalizeConfig(filter=RouteFilterConfig(n_particles=300)),
        truth=root / "drive" / "query_track.csv",
    )
    return kmap, root / "run" / STORE_DIR


@pytest.fixture
def presenter() -> Iterator[Presenter]:
    p = Presenter("127.0.0.1", free_port())
    yield p
    p.stop()


def test_weight_colours_run_from_dark_blue_to_yellow() -> None:
    c = weight_colors(np.log(np.array([1e-9, 0.25, 1.0])))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert c[0].tolist() == [30, 40, 120] and c[2].tolist() == [255, 210, 0]
    assert 30 < c[1, 0] < 255


def test_camera_looks_along_the_heading() -> None:
    for yaw in (0.0, 0.7, -2.0):
        r = viser.transforms.SO3(np.array(camera_wxyz(yaw))).as_matrix()
        np.testing.assert_allclose(r[:, 2], [np.cos(yaw), np.sin(yaw), 0.0], atol=1e-9)  # forward
        np.testing.assert_allclose(r[:, 1], [0.0, 0.0, -1.0], atol=1e-9)  # image down = world down


def test_scrubbing_updates_the_same_handles(
    presenter: Presenter, recorded: tuple[KeyframeMap, Path]
) -> None:
    kmap, store_path = recorded
    with RunStore.open(store_path) as store:
        n = len(store)
        shown = show_route(presenter, "run-a", "map-a", kmap, store, 3, n)
        assert (shown.run_id, shown.step, shown.n_particles) == ("run-a", 3, 300)
        cloud, trail = presenter.layers._cloud, presenter.layers._est_trail
        assert cloud is not None and trail is not None
        for k in (n - 1, 0, n // 2):
            show_route(presenter, "run-a", "map-a", kmap, store, k, n)
            assert (
                presenter.layers._cloud is cloud and presenter.layers._est_trail is trail
            )  # no re-add
            rec = store.read(k)
            expect = kmap.point_at(rec["particles"][:, 0].astype(np.float64))
            np.testing.assert_allclose(
                cloud.points[:, :2], expect, atol=0.05
            )  # float16 on the wire
            assert np.allclose(cloud.points[:, 2], PARTICLE_Z_M, atol=0.01)
            np.testing.assert_array_equal(cloud.colors, weight_colors(rec["log_weights"]))
            est = presenter.layers._estimate
            assert est is not None
            np.testing.assert_allclose(est.position[:2], rec["estimate_xy_m"], atol=1e-6)
            best = presenter.layers._best
            assert best is not None and best.visible
            top = int(rec["top_idx"][0])
            np.testing.assert_allclose(best.position[:2], kmap.xy_m[top], atol=1e-6)
            seg = trail.drawn()
            assert seg.shape == (n - 1, 2, 3)
            np.testing.assert_allclose(seg, collapsed(trail.full, k), atol=1e-6)
            # segments after step k collapse onto the estimate of step k
            np.testing.assert_allclose(
                seg[k:, :, :2].reshape(-1, 2) - rec["estimate_xy_m"], 0, atol=1e-3
            )
        assert presenter.shown().step == n // 2


def test_a_chunked_trail_sends_one_chunk_per_step_and_hides_the_later_ones(
    presenter: Presenter,
) -> None:
    n = 2 * TRAIL_CHUNK + 90  # three chunks, the last one short
    xy = np.stack([np.arange(n + 1, dtype=np.float64), np.sin(np.arange(n + 1))], axis=1)
    full = segments(xy, 0.2)
    trail = ChunkedTrail(presenter.server.scene, "/t", full, (200, 0, 0), 2.0)
    nodes = trail._nodes
    assert len(nodes) == 3 and not any(node.visible for node in nodes)
    for k in (0, 5, TRAIL_CHUNK - 1, TRAIL_CHUNK, TRAIL_CHUNK + 7, n - 1, n, 3, 2 * TRAIL_CHUNK):
        trail.show(k)
        np.testing.assert_allclose(trail.drawn(), collapsed(full, k), atol=1e-6)
        c = k // TRAIL_CHUNK
        assert [node.visible for node in nodes] == [i <= c for i in range(3)], k
    trail.show(TRAIL_CHUNK + 10)
    before = list(trail._sent)  # the points each node was last sent
    trail.show(TRAIL_CHUNK + 20)  # within chunk 1: chunk 0 is not sent again
    assert trail._sent[0] is before[0] and trail._sent[1] is not before[1]
    np.testing.assert_allclose(
        nodes[1].points, collapsed(full, TRAIL_CHUNK + 20)[TRAIL_CHUNK : 2 * TRAIL_CHUNK], atol=1e-6
    )
    grown = full.copy()
    grown[-5:] += 1.0  # a live run's later segments known now: only the last chunk changes
    trail.set_full(grown)
    trail.show(n)
    np.testing.assert_allclose(trail.drawn(), grown, atol=1e-6)
    with pytest.raises(ValueError, match="segment count"):
        trail.set_full(full[:-1])


def test_belief_histogram_puts_each_particles_weight_in_its_cell() -> None:
    edges = np.array([0.0, 2.0, 4.0, 6.0])
    s = np.array([1.0, 1.2, 5.0, 9.0])  # 9 m lies past the end: it counts in the last cell
    log_w = np.log(np.array([0.2, 0.2, 0.5, 0.1])) + 3.0  # unnormalised
    np.testing.assert_allclose(belief_histogram(s, log_w, edges), [0.4, 0.0, 0.6], atol=1e-12)
    flat = belief_histogram(s, np.full(4, -np.inf), edges)  # no finite weight: no NaN
    np.testing.assert_allclose(flat, [0.5, 0.0, 0.5], atol=1e-12)


def test_heat_colours_run_from_cold_to_yellow_at_the_heaviest_cell() -> None:
    c = heat_colors(np.array([0.0, 0.05, 0.6]))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert c[0].tolist() == [45, 45, 60] and c[2].tolist() == [255, 230, 70]
    assert c[0, 0] < c[1, 0] < 255
    assert (heat_colors(np.zeros(4)) == [45, 45, 60]).all()


def test_belief_heat_line_recolours_one_handle_per_step(
    presenter: Presenter, recorded: tuple[KeyframeMap, Path]
) -> None:
    kmap, store_path = recorded
    edges = belief_edges(kmap)
    cells = len(edges) - 1
    assert 2 <= cells <= 400
    assert abs(edges[1] - edges[0] - kmap.keyframe_spacing_m) < 0.5 * kmap.keyframe_spacing_m
    with RunStore.open(store_path) as store:
        n = len(store)
        show_route(presenter, "run-b", "map-b", kmap, store, 0, n)
        line = presenter.layers._belief
        assert line is not None
        ends = line.points[:, :, :2].astype(np.float64)
        np.testing.assert_allclose(ends[:, 0], kmap.point_at(edges[:-1]), atol=0.05)
        np.testing.assert_allclose(ends[:, 1], kmap.point_at(edges[1:]), atol=0.05)
        for k in (n - 1, 0, n // 2):
            show_route(presenter, "run-b", "map-b", kmap, store, k, n)
            assert presenter.layers._belief is line  # a property update, not a new node
            rec = store.read(k)
            belief = belief_histogram(rec["particles"][:, 0], rec["log_weights"], edges)
            assert abs(belief.sum() - 1.0) < 1e-9
            assert line.colors.shape == (cells, 2, 3)
            np.testing.assert_array_equal(line.colors[:, 0], heat_colors(belief))
            np.testing.assert_array_equal(line.colors[:, 1], heat_colors(belief))
        # the last localized step (this short 300-particle run also has lost ones): the
        # hottest cell is where the estimate is
        k = max(i for i in range(n) if store.read(i)["converged"])
        show_route(presenter, "run-b", "map-b", kmap, store, k, n)
        hot = int(np.argmax(line.colors[:, 0].astype(int).sum(axis=1)))
        centre_m = (edges[hot] + edges[hot + 1]) / 2
        assert abs(centre_m - store.read(k)["estimate_s_m"]) <= 2 * (edges[1] - edges[0])


def test_api_reports_the_port_viser_actually_took(tmp_path: Path) -> None:
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    taken = busy.getsockname()[1]
    try:
        settings = Settings(data_dir=tmp_path, viser_port=taken)
        with LiveServer(settings) as srv, httpx.Client(base_url=srv.url) as api:
            port = api.get("/api/config").json()["viser_port"]
            assert port is not None and port != taken
            gate = {SECRET_HEADER: PROXY_SECRET}  # viser's port answers only the /viser proxy
            page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10, headers=gate)
            assert page.status_code == 200 and "<html" in page.text.lower()
            view = api.post("/api/views").json()
            scene = api.put(f"/api/views/{view['id']}/run", json={"run_id": "run-nope", "step": 0})
            assert scene.status_code == 404 and "run-nope" in scene.text
    finally:
        busy.close()


def test_a_recording_replays_every_step_into_a_viser_file(
    recorded: tuple[KeyframeMap, Path], tmp_path: Path
) -> None:
    kmap, store_path = recorded
    out = tmp_path / "run.viser"
    with RunStore.open(store_path) as store:
        frames = record_run(kmap, store, out, fps=10.0, max_frames=20)
        assert frames == min(20, len(store))
    data = out.read_bytes()
    assert len(data) > 10_000
    assert not list(tmp_path.glob(".*partial"))


@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 33.0])
def test_overview_camera_looks_at_a_long_route_from_its_side(heading_deg: float) -> None:
    t = np.linspace(0.0, 400.0, 200)
    a = np.radians(heading_deg)
    xy = np.stack([t * np.cos(a), t * np.sin(a)], axis=1) + np.array([1000.0, -50.0])
    xy[:, 0] += 5 * np.sin(t / 20) * np.sin(a)  # a gently winding street
    pos, look = overview_camera(xy)
    centre = (xy.min(axis=0) + xy.max(axis=0)) / 2
    assert look == pytest.approx((centre[0], centre[1], 0.0))
    offset = np.array(pos[:2]) - centre
    along = np.array([np.cos(a), np.sin(a)])
    assert abs(offset @ along) < 0.05 * np.linalg.norm(offset)  # beside the route, not behind
    assert pos[2] > 0
    view = np.array(look) - np.array(pos)
    view /= np.linalg.norm(view)
    to_pts = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1) - np.array(pos)
    cos = (to_pts @ view) / np.linalg.norm(to_pts, axis=1)
    assert np.degrees(np.arccos(cos.min())) < 50.0  # inside the viewer's horizontal field of view
