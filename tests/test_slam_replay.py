"""Grid storage for scrubbing (vizloc.slam.replay): snapshots plus deltas rebuild the live grid."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from vizloc.run.store import RunStore
from vizloc.slam.grid import GridConfig, GridDelta, OccupancyGrid
from vizloc.slam.pf_slam import SlamConfig, SlamStep, run
from vizloc.slam.replay import append_step, grid_at
from vizloc.slam.room import box_room, loop_poses, simulate


def test_replayed_grid_equals_the_live_grid_at_every_checked_step(tmp_path: Path) -> None:
    # A 4 m initial grid in a 10 m room: the grid grows several times during the run.
    cfg = SlamConfig(
        n_particles=10, grid=GridConfig(initial_size_m=4.0, grow_chunk_m=2.0, free_ray_max_m=8.0)
    )
    scans = simulate(loop_poses(30), box_room(), n_beams=120)
    live = {}
    grew = []
    with RunStore.create(tmp_path / "run", {"kind": "slam"}) as store:
        for st, rec in run(scans, cfg, np.random.default_rng(0)):
            append_step(store, rec, st.grid, snapshot_every=7)
            live[rec.index] = (st.grid.units.copy(), st.grid.origin_xy_m)
            grew.append(rec.grid_delta.grew)
    assert sum(grew) >= 2  # the test covers growth between snapshots
    with RunStore.open(tmp_path / "run") as store:
        for k in (0, 1, 6, 7, 8, 13, 20, 29):
            g = grid_at(store, k)
            np.testing.assert_array_equal(g.units, live[k][0])
            assert g.origin_xy_m == live[k][1]
            assert g.cell_m == cfg.grid.cell_m
        with pytest.raises(IndexError):
            grid_at(store, 30)


def test_a_large_grid_rebuilds_within_100_ms_from_a_snapshot_and_49_deltas(tmp_path: Path) -> None:
    # 1000 x 1000 cells; one snapshot, then 49 steps of 8,000 random changed cells each (a real
    # Intel scan changes about 2,000).
    rng = np.random.default_rng(0)
    units = np.zeros((1000, 1000), dtype=np.int16)

    def rec(k: int, idx: np.ndarray, vals: np.ndarray) -> SlamStep:
        d = GridDelta(idx.astype(np.int32), vals.astype(np.int16), (1000, 1000), (0.0, 0.0), False)
        z = np.zeros(3)
        return SlamStep(
            k,
            float(k),
            np.zeros((100, 3)),
            np.full(100, -np.log(100)),
            0,
            z,
            z,
            None,
            100.0,
            False,
            0.0,
            0,
            d,
        )

    with RunStore.create(tmp_path / "big", {}) as store:
        for k in range(50):
            idx = np.unique(rng.integers(0, 1_000_000, 8_000))
            vals = rng.integers(-100, 100, idx.size)
            units.reshape(-1)[idx] = vals
            append_step(
                store, rec(k, idx, vals), OccupancyGrid(units, (0.0, 0.0), 0.05), snapshot_every=50
            )
    with RunStore.open(tmp_path / "big") as store:
        t0 = time.process_time()  # CPU time: the bound holds on a busy shared machine too
        g = grid_at(store, 49)
        elapsed = time.process_time() - t0
    np.testing.assert_array_equal(g.units, units)
    assert elapsed < 0.1


def test_grid_png_is_lossless_and_smaller_than_the_default_encoding() -> None:
    import cv2

    from vizloc.slam.replay import grid_image, grid_png

    rng = np.random.default_rng(0)
    cfg = GridConfig()
    units = np.zeros((900, 700), np.int16)  # unknown, with a free room and walls
    units[100:800, 100:600] = -40
    units[100:800, 100:104] = 90
    units[rng.integers(0, 900, 4000), rng.integers(0, 700, 4000)] = rng.integers(-60, 60, 4000)
    img = grid_image(OccupancyGrid(units, (0.0, 0.0), cfg.cell_m), cfg)
    data = grid_png(img)
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint8 and np.array_equal(back, img)
    ok, default = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert ok and len(data) < len(default)
