"""Scan-to-map correlation of vizloc.slam.scan_match."""

from __future__ import annotations

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.grid import GridConfig, empty_grid, integrate_scan
from vizloc.slam.room import box_room, raycast
from vizloc.slam.scan_match import (
    MatchConfig,
    apply_shift,
    correlate,
    likelihood_field,
    match_window,
    scan_points,
)

GRID = GridConfig(cell_m=0.05, initial_size_m=14.0, free_ray_max_m=12.0)
ANGLES = -np.pi / 2 + np.arange(180) * np.pi / 180


def _room_map() -> tuple[np.ndarray, object]:
    walls = box_room()
    g = empty_grid(GRID, center_xy_m=(0.012, 0.023))  # walls off the cell boundaries
    for pose in (
        [0.0, 0.0, 0.0],
        [0.0, 0.0, np.pi],
        [-2.0, 1.0, np.pi / 2],
        [2.0, -2.0, -np.pi / 2],
    ):
        p = np.array(pose)
        full = -np.pi + np.arange(360) * np.pi / 180
        r = raycast(p, full, walls, 30.0)
        g, _ = integrate_scan(g, p, r, full, r < 30.0, 30.0, GRID)
    return walls, g


def _loop_scores(poses, points, lf, cfg):  # the plain reference: one particle, one shift at a time
    h, w = lf.field.shape
    out = np.zeros((len(poses), cfg.shifts_yaw, cfg.shifts_xy, cfg.shifts_xy), dtype=np.int64)
    for n, pose in enumerate(poses):
        for k, dth in enumerate(cfg.yaw_offsets_rad()):
            th = pose[2] + dth
            wx = pose[0] + np.cos(th) * points[:, 0] - np.sin(th) * points[:, 1]
            wy = pose[1] + np.sin(th) * points[:, 0] + np.cos(th) * points[:, 1]
            for j, dy in enumerate(cfg.xy_offsets_cells()):
                for i, dx in enumerate(cfg.xy_offsets_cells()):
                    cx = np.floor((wx - lf.origin_xy_m[0]) / lf.cell_m).astype(int) - lf.col0 + dx
                    cy = np.floor((wy - lf.origin_xy_m[1]) / lf.cell_m).astype(int) - lf.row0 + dy
                    ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
                    out[n, k, j, i] = int(lf.field[cy[ok], cx[ok]].astype(np.int64).sum())
    return out


def test_correlation_peaks_at_the_applied_offset() -> None:
    walls, g = _room_map()
    cfg = MatchConfig(shifts_xy=9, shifts_yaw=9, step_yaw_rad=0.03)
    true_pose = np.array([0.3, 0.2, 0.4])
    r = raycast(true_pose, ANGLES, walls, 30.0)
    pts = scan_points(r, ANGLES, r < 30.0)
    # particles displaced by whole cells / whole yaw steps from the truth
    offsets = np.array(
        [[0.1, -0.15, 0.03], [-0.2, 0.05, -0.06], [0.0, 0.0, 0.0], [0.15, 0.2, 0.09]]
    )
    poses = true_pose - offsets
    lf = likelihood_field(g, cfg, match_window(poses, pts, g.cell_m, g.origin_xy_m, cfg))
    res = correlate(poses, pts, lf, cfg)
    np.testing.assert_allclose(res.shift, offsets, atol=1e-9)
    np.testing.assert_allclose(apply_shift(poses, res.shift), np.tile(true_pose, (4, 1)), atol=1e-9)
    # the peak is clear: the best score is above every non-peak score of the window
    for n in range(4):
        flat = np.sort(res.scores[n].ravel())
        assert flat[-1] == res.score[n] and flat[-1] > flat[-2]


def test_vectorised_correlation_equals_the_per_particle_per_shift_loop() -> None:
    walls, g = _room_map()
    cfg = MatchConfig(shifts_xy=5, shifts_yaw=3, step_yaw_rad=0.02, step_xy_cells=2)
    rng = np.random.default_rng(1)
    poses = np.array([0.3, 0.2, 0.4]) + rng.normal(0, 0.1, (6, 3))
    r = raycast(np.array([0.3, 0.2, 0.4]), ANGLES, walls, 30.0)
    pts = scan_points(r, ANGLES, r < 30.0, stride=3)
    lf = likelihood_field(g, cfg, match_window(poses, pts, g.cell_m, g.origin_xy_m, cfg))
    res = correlate(poses, pts, lf, cfg)
    np.testing.assert_array_equal(res.scores, _loop_scores(poses, pts, lf, cfg))


def test_endpoints_off_the_field_score_zero() -> None:
    _, g = _room_map()
    cfg = MatchConfig(shifts_xy=3, shifts_yaw=1)
    lf = likelihood_field(g, cfg, (0, 0, 10, 10))
    res = correlate(np.array([[0.0, 0.0, 0.0]]), np.array([[5.0, 5.0], [-4.0, 3.0]]), lf, cfg)
    assert res.scores.max() == 0


def test_likelihood_field_is_255_on_walls_and_falls_off_with_sigma() -> None:
    _, g = _room_map()
    cfg = MatchConfig(sigma_m=0.1)
    lf = likelihood_field(g, cfg)
    occ = g.units >= 1
    assert lf.field[occ].min() == 255
    # a free cell 2 cells (0.1 m = 1 σ) right of the bottom wall's hits: 255·exp(-1/2) ≈ 155
    rows = np.flatnonzero(occ[:, g.shape[1] // 2])
    wall_row = int(rows.min())
    col = g.shape[1] // 2
    if not occ[wall_row + 1, col] and not occ[wall_row + 2, col]:
        assert abs(int(lf.field[wall_row + 2, col]) - 155) <= 3
    assert lf.field[~occ].max() < 255 or occ.all()


def test_even_window_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="shifts_xy"):
        MatchConfig(shifts_xy=8)


def test_parabolic_refinement_finds_the_vertex_between_steps() -> None:
    from vizloc.slam.scan_match import _vertex

    # objective along dx: -(x - 0.3)² sampled at -4..4 → vertex 0.3 steps right of the best cell
    x = np.arange(-4, 5, dtype=np.float64)
    obj = np.broadcast_to(-((x - 0.3) ** 2), (1, 1, 9, 9)).copy()
    at = (np.array([0]), np.array([4]), np.array([4]))
    assert _vertex(obj, np.array([0]), at, axis=2)[0] == pytest.approx(0.3)
    assert _vertex(obj, np.array([0]), at, axis=1)[0] == 0.0  # flat along dy
    edge = (np.array([0]), np.array([4]), np.array([8]))
    assert _vertex(obj, np.array([0]), edge, axis=2)[0] == 0.0  # no neighbour past the edge
