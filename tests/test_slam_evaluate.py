"""ATE after rigid alignment and map agreement (vizloc.slam.evaluate)."""

from __future__ import annotations

import numpy as np

from vizloc.slam.evaluate import align_rigid, ate_rmse, map_agreement
from vizloc.slam.grid import GridConfig, map_from_poses
from vizloc.slam.room import box_room, loop_poses, simulate


def _rot(yaw: float) -> np.ndarray:
    return np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])


def test_rigid_alignment_recovers_a_rotation_and_translation() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 10, (50, 2))
    g = p @ _rot(0.7).T + np.array([3.0, -2.0])
    al = align_rigid(p, g)
    assert abs(al.yaw_rad - 0.7) < 1e-12
    np.testing.assert_allclose(al.translation, [3.0, -2.0], atol=1e-12)
    ate, _ = ate_rmse(p, g)
    assert ate < 1e-12


def test_ate_of_a_constant_offset_after_alignment_is_zero_and_of_noise_its_rms() -> None:
    rng = np.random.default_rng(1)
    g = rng.uniform(-5, 5, (4000, 2))
    noise = rng.normal(0, 0.1, g.shape)
    ate, _ = ate_rmse(g + noise, g)
    # RMS of 2-D N(0, 0.1²) noise is 0.1·√2; alignment removes a negligible part of it.
    assert abs(ate - 0.1 * np.sqrt(2)) < 0.005


def test_alignment_never_reflects() -> None:
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    mirrored = p * np.array([1.0, -1.0])
    al = align_rigid(p, mirrored)
    assert np.linalg.det(al.rotation) > 0


def test_map_agreement_of_the_same_map_in_a_rotated_frame_is_near_one() -> None:
    truth = loop_poses(20)
    scans = simulate(truth, box_room(), n_beams=180)
    cfg = GridConfig(cell_m=0.05, initial_size_m=12.0, free_ray_max_m=12.0)
    ref = map_from_poses(scans, truth, cfg)
    # the same scans mapped in a frame rotated by 30° and shifted
    yaw, t = np.deg2rad(30.0), np.array([1.0, 2.0])
    moved = truth.copy()
    moved[:, :2] = truth[:, :2] @ _rot(yaw).T + t
    moved[:, 2] += yaw
    est = map_from_poses(scans, moved, cfg)
    _, al = ate_rmse(truth[:, :2], moved[:, :2])  # maps est frame → ... (truth onto moved)
    _, al_est_to_ref = ate_rmse(moved[:, :2], truth[:, :2])
    agree = map_agreement(est, ref, al_est_to_ref)
    assert agree.agreement > 0.97
    assert agree.coverage > 0.9
    assert agree.occupied_recall > 0.9
    # a map shifted by 1 m disagrees far more
    shifted = moved.copy()
    shifted[:, 0] += 1.0
    bad = map_agreement(map_from_poses(scans, shifted, cfg), ref, al_est_to_ref)
    assert bad.occupied_recall < 0.5
    assert al.yaw_rad != 0.0
