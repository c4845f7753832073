"""Loop closure (vizloc.slam.loops): candidate, match, pose-graph correction, redrawn map."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.grid import GridConfig, OccupancyGrid, empty_grid, integrate_scan, map_from_poses
from vizloc.slam.loops import (
    History,
    LoopConfig,
    endpoint_grid,
    grid_change,
    moved_rigidly,
    rederived_chain,
    try_close,
)
from vizloc.slam.motion import between, compose
from vizloc.slam.room import box_room, loop_poses, simulate
from vizloc.slam.scan_match import scan_points

GRID = GridConfig()
# the loop is 12.6 m long, 0.31 m between scans
CFG = LoopConfig(min_gap_m=9.0, every_m=0.1, radius_m=3.0, submap_m=3.0, snapshot_every=10)


def _points(scan) -> np.ndarray:  # type: ignore[no-untyped-def]
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    keep = np.asarray(scan.valid, dtype=bool) & (r < 20.0)
    return scan_points(r, scan.angles_rad, keep, 1)


def _history(scans, poses: np.ndarray, cfg: LoopConfig) -> History:  # type: ignore[no-untyped-def]
    hist, grid = History(), empty_grid(GRID)
    for k, (scan, pose) in enumerate(zip(scans, poses, strict=True)):
        grid, _ = integrate_scan(
            grid, pose, scan.ranges_m, scan.angles_rad, scan.valid, scan.max_range_m, GRID
        )
        chain = None if k == 0 else between(poses[k - 1], pose)
        hist = hist.appended(pose, scan, _points(scan), grid, chain, cfg.snapshot_every)
    return hist


def _drifted(truth: np.ndarray, yaw_per_step: float) -> np.ndarray:
    """Dead reckoning of the true increments with a yaw bias added to each."""
    inc = between(truth[:-1], truth[1:])
    inc[:, 2] += yaw_per_step
    out = [truth[0]]
    for d in inc:
        out.append(compose(out[-1], d))
    return np.array(out)


@pytest.fixture(scope="module")
def two_laps():  # type: ignore[no-untyped-def]
    truth = np.vstack([loop_poses(40), loop_poses(40)])
    return truth, simulate(truth, box_room())


def test_a_revisit_bends_the_trajectory_back_onto_the_truth_and_redraws_the_map(two_laps) -> None:  # type: ignore[no-untyped-def]
    truth, scans = two_laps
    est = _drifted(truth, 0.003)
    k = 60
    hist = _history(scans[:k], est[:k], CFG)
    hist2, closure, _ = try_close(
        hist,
        est[k],
        between(est[k - 1], est[k]),
        scans[k],
        _points(scans[k]),
        CFG,
        GRID,
    )
    assert closure is not None
    assert abs(closure.old_step - 20) <= 3  # the first lap's pose at the same place
    # seen from the old pose it closes on (the drift before that pose stays: nothing says
    # otherwise), the current pose is where the truth puts it
    old = closure.old_step
    want = between(truth[old], truth[k])
    before = between(est[old], est[k])
    after = between(closure.poses[old], closure.poses[-1])
    assert np.hypot(*(before[:2] - want[:2])) > 0.15
    assert np.hypot(*(after[:2] - want[:2])) < np.hypot(*(before[:2] - want[:2])) / 4
    assert abs(after[2] - want[2]) < 0.01 < abs(before[2] - want[2])
    assert closure.poses.shape == (k + 1, 3)
    np.testing.assert_array_equal(closure.poses[0], est[0])  # the first pose is held
    # the map is exactly the scans drawn again at the corrected poses, in order
    want = map_from_poses(scans[:k], list(closure.poses[:k]), GRID)
    assert closure.grid.origin_xy_m == want.origin_xy_m
    np.testing.assert_array_equal(closure.grid.units, want.units)
    assert len(hist2.loops) == 1 and hist2.last_try == k
    np.testing.assert_array_equal(hist2.poses, closure.poses[:k])
    # the input history is unchanged
    np.testing.assert_array_equal(hist.poses, est[:k])
    assert hist.loops == ()


def test_a_consistent_trajectory_records_the_loop_but_moves_nothing(two_laps) -> None:  # type: ignore[no-untyped-def]
    truth, scans = two_laps
    k = 60
    hist = _history(scans[:k], truth[:k], CFG)
    hist2, closure, _ = try_close(
        hist,
        truth[k],
        between(truth[k - 1], truth[k]),
        scans[k],
        _points(scans[k]),
        CFG,
        GRID,
    )
    assert closure is None
    assert len(hist2.loops) == 1
    old, new, z = hist2.loops[0]
    assert new == k
    want = between(truth[old], truth[k])
    assert np.hypot(*(z[:2] - want[:2])) < 0.05
    assert abs(z[2] - want[2]) < 0.01


def test_no_try_before_the_gap_nor_twice_within_every(two_laps) -> None:  # type: ignore[no-untyped-def]
    truth, scans = two_laps
    cfg = LoopConfig(min_gap_m=9.0, every_m=1.5, radius_m=3.0)
    hist = _history(scans[:25], truth[:25], cfg)
    same, closure, _ = try_close(
        hist, truth[25], np.zeros(3), scans[25], _points(scans[25]), cfg, GRID
    )
    assert closure is None and same is hist  # 25 steps < min_gap
    hist = _history(scans[:60], truth[:60], cfg)
    tried, _, _ = try_close(hist, truth[60], np.zeros(3), scans[60], _points(scans[60]), cfg, GRID)
    assert tried.last_try == 60
    tried = tried.appended(
        truth[60], scans[60], _points(scans[60]), empty_grid(GRID), np.zeros(3), cfg.snapshot_every
    )
    again, _, _ = try_close(tried, truth[61], np.zeros(3), scans[61], _points(scans[61]), cfg, GRID)
    assert again is tried  # 1 step: 0.31 m < every_m


def test_a_featureless_corridor_is_not_a_loop() -> None:
    walls = np.array([[-200.0, -1.0, 200.0, -1.0], [-200.0, 1.0, 200.0, 1.0]])
    out = np.stack([np.arange(50) * 0.5, np.zeros(50), np.zeros(50)], axis=-1)
    back = np.stack([out[-1, 0] - np.arange(1, 51) * 0.5, np.zeros(50), np.full(50, np.pi)], -1)
    truth = np.vstack([out, back])
    scans = simulate(truth, walls)
    k = 80  # back near step 18 of the way out
    hist = _history(scans[:k], truth[:k], CFG)
    shifted = truth[k] + np.array([0.6, 0.0, 0.0])
    hist2, closure, _ = try_close(
        hist, shifted, np.zeros(3), scans[k], _points(scans[k]), CFG, GRID
    )
    assert closure is None
    assert hist2.loops == ()


def test_a_corridor_of_repeating_doors_a_period_off_is_not_a_loop_when_verified() -> None:
    # doors every 3 m on both walls: a drift of one period puts the scan on a perfect twin of
    # the place, more than the wide search's reach (1.4 m) from the true one
    doors = [(3.0 * i, s, 3.0 * i + 2.0, s) for i in range(-40, 40) for s in (-1.0, 1.0)]
    walls = np.asarray(doors, dtype=np.float64)
    out = np.stack([np.arange(50) * 0.5, np.zeros(50), np.zeros(50)], axis=-1)
    back = np.stack([out[-1, 0] - np.arange(1, 51) * 0.5, np.zeros(50), np.full(50, np.pi)], -1)
    truth = np.vstack([out, back])
    scans = simulate(truth, walls)
    k = 80  # back at x = 9.5 m, where step 19 was on the way out
    drifted = truth[k] + np.array([3.0, 0.0, 0.0])
    for verify, loops in ((False, 1), (True, 0)):
        cfg = replace(CFG, verify=verify)  # the default verifies
        hist = _history(scans[:k], truth[:k], cfg)
        hist2, _, _ = try_close(hist, drifted, np.zeros(3), scans[k], _points(scans[k]), cfg, GRID)
        assert len(hist2.loops) == loops
        if loops:  # unverified, the twin is taken: the loop edge is a period off the truth
            old, new, z = hist2.loops[0]
            assert new == k
            err = z - between(truth[old], truth[k])
            assert abs(abs(err[0]) - 3.0) < 0.2


def test_endpoint_grid_marks_only_end_points(two_laps) -> None:  # type: ignore[no-untyped-def]
    truth, scans = two_laps
    g = endpoint_grid(tuple(scans[:1]), truth[:1], truth[0], 30.0, GRID)
    occupied = np.argwhere(g.units > 0)
    r = np.asarray(scans[0].ranges_m, dtype=np.float64)
    a = truth[0, 2] + np.asarray(scans[0].angles_rad, dtype=np.float64)
    ends = np.stack([truth[0, 0] + r * np.cos(a), truth[0, 1] + r * np.sin(a)], -1)
    cells = g.cell_of(ends[np.asarray(scans[0].valid)])
    want = {(int(c[1]), int(c[0])) for c in cells}
    assert {(int(i), int(j)) for i, j in occupied} == want
    assert (g.units >= 0).all()


def test_moved_rigidly_keeps_the_cloud_shape() -> None:
    rng = np.random.default_rng(0)
    parts = rng.normal(size=(20, 3)) * [0.3, 0.3, 0.05] + [1.0, 2.0, 0.5]
    before, after = np.array([1.0, 2.0, 0.5]), np.array([-3.0, 0.5, 2.0])
    moved = moved_rigidly(parts, before, after)
    np.testing.assert_allclose(between(after, moved), between(before, parts), atol=1e-12)
    np.testing.assert_allclose(moved_rigidly(parts, before, before), parts, atol=1e-12)


def test_grid_change_lists_changed_cells_or_everything_after_growth() -> None:
    a = empty_grid(GRID)
    units = a.units.copy()
    units[3, 4], units[10, 0] = 8, -4
    b = OccupancyGrid(units, a.origin_xy_m, a.cell_m)
    d = grid_change(a, b)
    assert not d.grew
    assert d.index.tolist() == [3 * a.shape[1] + 4, 10 * a.shape[1]]
    assert d.units.tolist() == [8, -4]
    c = OccupancyGrid(np.zeros((5, 5), dtype=np.int16), (0.0, 0.0), a.cell_m)
    assert grid_change(a, c).grew and grid_change(a, c).index.size == 25


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("every_m", -1.0),
        ("radius_m", -1.0),
        ("min_score", 1.5),
        ("min_correction_m", float("nan")),
        ("verify_cell_m", 0.0),
        ("verify_max_ambiguity", 1.2),
    ],
)
def test_bad_loop_parameters_name_the_field(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=f"loops.{field}"):
        LoopConfig(**{field: value})


def test_rederived_edges_undo_the_filters_pull_onto_old_map(two_laps) -> None:  # type: ignore[no-untyped-def]
    truth, scans = two_laps
    rng = np.random.default_rng(3)
    noisy = [
        replace(s, odom_increment=np.asarray(s.odom_increment) + rng.normal(0, [0.05, 0.05, 0.02]))
        for s in scans
    ]
    k = 60
    pulled = truth.copy()
    pulled[k - 9 : k + 1, 0] += np.linspace(0.03, 0.3, 10)  # the last 10 steps drawn 3 cm/step off
    hist = _history(noisy[:k], pulled[:k], CFG)
    chain = np.vstack([hist.chain, between(pulled[k - 1], pulled[k])[None]])
    cfg = replace(CFG, rederive_m=4.0)  # 13 steps
    out = rederived_chain(hist, chain, noisy[k], _points(noisy[k]), cfg, GRID)

    def across(edges: np.ndarray) -> np.ndarray:  # the pose of step k seen from step k − 10
        p = np.zeros(3)
        for z in edges[k - 10 : k]:
            p = compose(p, z)
        return p

    truth_rel = between(truth[k - 10], truth[k])
    off_filter = np.hypot(*(across(chain) - truth_rel)[:2])
    off = np.hypot(*(across(out) - truth_rel)[:2])
    assert off_filter > 0.25
    assert off < 0.05
    redone = 14
    np.testing.assert_array_equal(out[: k - redone], chain[: k - redone])  # untouched
