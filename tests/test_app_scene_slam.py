"""The viser layers of a PF-SLAM run (app.scene_slam) on a real viser server.

The store is written as the dashboard's SLAM job writes it (``append_step`` with the scan),
from a simulated sensor drive with truth.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.scene import weight_colors
from app.scene_slam import PARTICLE_Z_M, SlamLayers, grid_texture, show_slam
from app.scene_views import Presenter
from app.testing import free_port
from vizloc.run.store import RunStore
from vizloc.slam.grid import probability_image
from vizloc.slam.logs import open_log
from vizloc.slam.params import config_to_dict
from vizloc.slam.pf_slam import SlamConfig, run
from vizloc.slam.replay import append_step, grid_at, known_part, scan_fields, scan_world
from vizloc.slam.synth import SynthConfig, write_sensor_drive

CFG = SlamConfig(n_particles=12)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunStore]:
    root = tmp_path_factory.mktemp("slam-scene")
    drive = write_sensor_drive(root / "drive", duration_s=3.0, cfg=SynthConfig(stereo=False))
    scans, _ = open_log(drive)
    meta = {"kind": "slam", "config": config_to_dict(CFG)}
    with RunStore.create(root / "store", meta) as st:
        for (state, rec), scan in zip(
            run(open_log(drive)[0], CFG, np.random.default_rng(0)), scans, strict=True
        ):
            extra = scan_fields(scan)
            if rec.truth_pose is not None:
                extra["truth_map_pose"] = [float(v) for v in rec.truth_pose]
            append_step(st, rec, state.grid, 10, extra)
    st = RunStore.open(root / "store")
    yield st
    st.close()


@pytest.fixture
def presenter() -> Iterator[Presenter]:
    p = Presenter("127.0.0.1", free_port())
    yield p
    p.stop()


def test_a_step_shows_its_grid_particles_trails_and_scan(
    presenter: Presenter, store: RunStore
) -> None:
    n = len(store)
    k = n // 2
    shown = show_slam(presenter, "run-a", store, k, n)
    assert (shown.run_id, shown.step, shown.n_particles) == ("run-a", k, 12)
    layers = presenter.layers
    assert layers is not None and layers._grid is not None and layers._cloud is not None
    rec = store.read(k)
    grid = known_part(grid_at(store, k))
    assert (grid.units != 0).any(axis=0).all() and (grid.units != 0).any(axis=1).all()
    want = grid_texture(probability_image(grid, CFG.grid))
    assert np.array_equal(layers._grid.image, want)
    _, w = grid.shape
    cx = grid.origin_xy_m[0] + w * grid.cell_m / 2
    assert layers._grid.position[0] == pytest.approx(cx)
    pts = np.asarray(layers._cloud.points, dtype=np.float64) + layers._cloud.position
    assert np.allclose(pts[:, :2], rec["particles"][:, :2], atol=1e-3)
    assert np.allclose(pts[:, 2], PARTICLE_Z_M)
    assert np.array_equal(np.asarray(layers._cloud.colors), weight_colors(rec["log_w"]))
    # the trail shows the path up to k and nothing after it
    slam = np.asarray(layers._trails["slam"].drawn())
    assert slam.shape == (n - 1, 2, 3)
    assert np.allclose(slam[k - 1, 1, :2], rec["best_pose"][:2], atol=1e-5)
    assert np.allclose(slam[k:, :, :2], rec["best_pose"][:2], atol=1e-5)
    ends, hit = scan_world(rec, np.asarray(rec["best_pose"]))
    rays = np.asarray(layers._rays.points) if layers._rays is not None else None
    assert rays is not None and rays.shape == (int(hit.sum()), 2, 3)
    assert np.allclose(rays[:, 1, :2], ends[hit], atol=1e-4)


def test_the_grid_image_is_sent_only_when_the_step_changes(
    presenter: Presenter, store: RunStore
) -> None:
    n = len(store)
    show_slam(presenter, "run-a", store, n - 2, n)
    layers = presenter.layers
    assert layers is not None
    grid, image, cloud = layers._grid, layers._grid.image, layers._cloud  # type: ignore[union-attr]
    show_slam(presenter, "run-a", store, n - 2, n)  # the same step: nothing new is sent
    assert layers._grid is grid and layers._grid.image is image
    show_slam(presenter, "run-a", store, n - 1, n)
    assert layers._cloud is cloud  # per step only properties change
    a, b = known_part(grid_at(store, n - 1)), known_part(grid_at(store, n - 2))
    if a.shape == b.shape and a.origin_xy_m == b.origin_xy_m:
        assert layers._grid is grid  # the same node, a new texture
    assert layers._grid is not None and layers._grid.image is not image
    # another run starts from an empty scene with new layers
    show_slam(presenter, "run-b", store, 0, n)
    assert presenter.layers is not layers and presenter.shown().run_id == "run-b"


def test_with_grid_every_the_grid_is_sent_once_per_that_many_steps(
    presenter: Presenter, store: RunStore
) -> None:
    n = len(store)
    assert n > 12
    show_slam(presenter, "run-a", store, 3, n, grid_every=5)
    layers = presenter.layers
    assert layers is not None and layers._grid is not None
    image = layers._grid.image
    assert layers._grid_step == 0
    assert np.array_equal(
        image, grid_texture(probability_image(known_part(grid_at(store, 0)), CFG.grid))
    )
    show_slam(presenter, "run-a", store, 4, n, grid_every=5)  # the same grid: no image sent
    assert layers._grid.image is image and layers._grid_step == 0
    assert presenter.shown().step == 4  # the rest of the step is step 4's
    show_slam(presenter, "run-a", store, 7, n, grid_every=5)
    assert layers._grid_step == 5 and layers._grid.image is not image
    want = grid_texture(probability_image(known_part(grid_at(store, 5)), CFG.grid))
    assert np.array_equal(layers._grid.image, want)
    last = n - 1
    show_slam(presenter, "run-a", store, last, n, grid_every=5)  # the last step: its own grid
    assert layers._grid_step == last
    assert layers.grid_step(last - 1, n) == (last - 1) - (last - 1) % 5
    assert layers.grid_every == 5
    with pytest.raises(ValueError, match="grid_every"):
        SlamLayers(presenter.server, grid_every=0)


def test_the_texture_keeps_cells_sharp(tmp_path: Path) -> None:
    img = np.array([[0, 255], [128, 0]], dtype=np.uint8)
    tex = grid_texture(img)
    assert tex.shape == (1024, 1024, 3)
    assert (tex[:512, :512] == 0).all() and (tex[:512, 512:] == 255).all()
    big = np.zeros((3000, 1500), np.uint8)
    assert grid_texture(big).shape == (1024, 512, 3)


def test_a_slam_run_records_to_a_viser_file(store: RunStore, tmp_path: Path) -> None:
    from app.scene_slam import record_slam_run

    out = tmp_path / "run.viser"
    frames = record_slam_run(store, out, max_frames=5)
    assert frames == 5
    data = out.read_bytes()
    assert len(data) > 10_000  # the grid textures and layers are in it
    assert not (tmp_path / ".run.viser.partial").exists()


def test_grid_image_by_look_up_equals_the_probability_image() -> None:
    from vizloc.slam.grid import GridConfig, OccupancyGrid
    from vizloc.slam.replay import grid_image

    cfg = GridConfig()
    units = np.arange(cfg.min_units, cfg.max_units + 1, dtype=np.int16)
    units = np.resize(units, (37, 41))
    grid = OccupancyGrid(units, (1.0, -2.0), cfg.cell_m)
    assert np.array_equal(grid_image(grid, cfg), probability_image(grid, cfg))
    wide = GridConfig(min_units=-400, max_units=300)  # more than 256 values: numpy look-up
    units = np.resize(np.arange(-400, 301, dtype=np.int16), (30, 50))
    grid = OccupancyGrid(units, (0.0, 0.0), wide.cell_m)
    assert np.array_equal(grid_image(grid, wide), probability_image(grid, wide))
