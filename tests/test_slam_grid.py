"""Bresenham rays and the log-odds update of vizloc.slam.grid."""

from __future__ import annotations

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.grid import (
    GridConfig,
    OccupancyGrid,
    apply_delta,
    bresenham,
    empty_grid,
    free_space_image,
    integrate_scan,
    probability,
)


def _cells(x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int]]:
    xs, ys, offsets = bresenham(x0, y0, np.array([x1]), np.array([y1]))
    assert offsets.tolist() == [0, xs.size]
    return [(int(x), int(y)) for x, y in zip(xs, ys, strict=True)]


@pytest.mark.parametrize(
    ("end", "expected"),
    [
        ((5, 2), [(0, 0), (1, 0), (2, 1), (3, 1), (4, 2), (5, 2)]),
        ((2, 5), [(0, 0), (0, 1), (1, 2), (1, 3), (2, 4), (2, 5)]),
        ((-4, 1), [(0, 0), (-1, 0), (-2, 1), (-3, 1), (-4, 1)]),
        ((3, -3), [(0, 0), (1, -1), (2, -2), (3, -3)]),
        ((0, -3), [(0, 0), (0, -1), (0, -2), (0, -3)]),
        ((0, 0), [(0, 0)]),
    ],
)
def test_bresenham_matches_hand_computed_cells(
    end: tuple[int, int], expected: list[tuple[int, int]]
) -> None:
    assert _cells(0, 0, *end) == expected


def test_bresenham_traces_many_beams_at_once_with_their_own_lengths() -> None:
    xs, ys, offsets = bresenham(2, 3, np.array([2, 7, 2]), np.array([3, 3, 0]))
    assert offsets.tolist() == [0, 1, 7, 11]
    assert xs[1:7].tolist() == [2, 3, 4, 5, 6, 7]
    assert ys[7:11].tolist() == [3, 2, 1, 0]


CFG = GridConfig(
    cell_m=0.1, initial_size_m=2.0, occupied_units=8, free_units=4, min_units=-10, max_units=12
)


def test_one_beam_frees_the_cells_it_crosses_and_marks_its_end() -> None:
    g = empty_grid(CFG)  # 20 x 20 cells, origin (-1, -1); the pose sits in cell (10, 10)
    pose = np.array([0.05, 0.05, 0.0])
    g2, delta = integrate_scan(
        g, pose, np.array([0.5]), np.array([0.0]), np.array([True]), 5.0, CFG
    )
    row = g2.units[10]
    assert row[10:15].tolist() == [-4] * 5  # cells 10..14 free
    assert row[15] == 8  # the hit cell at x = 0.55 m
    assert row[16:].tolist() == [0] * 4 and row[:10].tolist() == [0] * 10
    assert int(np.count_nonzero(g2.units)) == 6
    assert g.units.max() == 0  # the input grid is a value, untouched
    assert delta.index.tolist() == [10 * 20 + c for c in range(10, 16)]


def test_repeated_updates_clip_and_a_hit_wins_over_a_pass() -> None:
    g = empty_grid(CFG)
    pose = np.array([0.05, 0.05, 0.0])
    for _ in range(5):
        g, _ = integrate_scan(
            g, pose, np.array([0.5, 0.3]), np.array([0.0, 0.0]), np.array([True, True]), 5.0, CFG
        )
    row = g.units[10]
    assert row[10:13].tolist() == [-10, -10, -10]  # clipped at min_units
    assert row[13] == 12  # hit of beam 2, passed by beam 1 each scan: the hit wins, clipped at 12
    assert row[14] == -10 and row[15] == 12


def test_no_return_beam_clears_free_space_but_marks_nothing() -> None:
    cfg = GridConfig(cell_m=0.1, initial_size_m=2.0, free_ray_max_m=0.5)
    g = empty_grid(cfg)
    g2, _ = integrate_scan(
        g,
        np.array([0.05, 0.05, 0.0]),
        np.array([50.0]),
        np.array([0.0]),
        np.array([False]),
        30.0,
        cfg,
    )
    assert g2.units.max() == 0
    assert (
        g2.units[10, 10:16].tolist() == [-cfg.free_units] * 6
    )  # 0.5 m of free space, end included
    assert np.count_nonzero(g2.units) == 6


def test_grid_grows_keeping_its_cells_in_place_in_the_world() -> None:
    g = empty_grid(CFG)
    pose = np.array([0.05, 0.05, 0.0])
    g, _ = integrate_scan(g, pose, np.array([0.5]), np.array([0.0]), np.array([True]), 5.0, CFG)
    g2, delta = integrate_scan(
        g, pose, np.array([3.0]), np.array([np.pi]), np.array([True]), 5.0, CFG
    )
    assert delta.grew and g2.shape[1] > g.shape[1]
    hit_world = g.center_of(np.array([15]), np.array([10]))[0]
    ix, iy = g2.cell_of(hit_world)
    assert g2.units[iy, ix] == 8
    far = g2.cell_of(np.array([-2.95, 0.05]))
    assert g2.units[far[1], far[0]] == 8


def test_applying_the_delta_to_the_old_grid_gives_the_new_grid() -> None:
    rng = np.random.default_rng(0)
    cfg = GridConfig(cell_m=0.05, initial_size_m=12.0, free_ray_max_m=5.0)
    g = empty_grid(cfg)
    for _ in range(5):
        ang = np.linspace(-np.pi, np.pi, 90, endpoint=False)
        r = rng.uniform(0.5, 5.0, 90)
        g2, d = integrate_scan(g, rng.uniform(-0.5, 0.5, 3), r, ang, r < 4.5, 30.0, cfg)
        assert not d.grew
        units = g.units.copy()
        apply_delta(units, d)
        np.testing.assert_array_equal(units, g2.units)
        g = g2


def test_probability_and_free_space_image() -> None:
    g = OccupancyGrid(np.array([[0, -10], [10, 0]], dtype=np.int16), (0.0, 0.0), 1.0)
    p = probability(g, GridConfig(log_odds_unit=0.1))
    np.testing.assert_allclose(p, [[0.5, 1 / (1 + np.e)], [np.e / (1 + np.e), 0.5]], rtol=1e-6)
    # north up: row 1 (y = 1) comes first
    assert free_space_image(g).tolist() == [[0, 0], [0, 255]]


def test_grid_config_rejects_a_zero_cell() -> None:
    with pytest.raises(ConfigError, match="cell_m"):
        GridConfig(cell_m=0.0)


def test_integrate_scans_equals_one_scan_at_a_time_including_growth() -> None:
    from vizloc.slam.grid import integrate_scans, map_from_poses
    from vizloc.slam.room import box_room, loop_poses, simulate

    cfg = GridConfig(initial_size_m=4.0, grow_chunk_m=2.0)  # the room's rays leave it at once
    poses = loop_poses(25)
    scans = simulate(poses, box_room(), max_range_m=12.0)
    want = map_from_poses(scans, list(poses), cfg)
    start = empty_grid(cfg)
    got = integrate_scans(start, scans, list(poses), cfg)
    assert got.origin_xy_m == want.origin_xy_m
    np.testing.assert_array_equal(got.units, want.units)
    assert not start.units.any()  # the input grid is left alone
    half = map_from_poses(scans[:10], list(poses[:10]), cfg)
    rest = integrate_scans(half, scans[10:], list(poses[10:]), cfg)
    np.testing.assert_array_equal(rest.units, want.units)
