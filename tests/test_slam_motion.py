"""Dead reckoning, SE(2) algebra and the noisy prediction of vizloc.slam.motion."""

from __future__ import annotations

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.motion import (
    MotionNoise,
    between,
    compose,
    dead_reckon,
    diff_drive,
    increment_from_velocity,
    predict,
    wrap_angle,
)


def test_compose_moves_forward_along_the_heading() -> None:
    out = compose(np.array([1.0, 2.0, np.pi / 2]), np.array([0.5, 0.0, 0.1]))
    np.testing.assert_allclose(out, [1.0, 2.5, np.pi / 2 + 0.1], atol=1e-12)


def test_between_inverts_compose_for_many_poses() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(-5, 5, (50, 3))
    d = rng.uniform(-1, 1, (50, 3))
    np.testing.assert_allclose(between(a, compose(a, d)), d, atol=1e-12)


def test_wrap_angle_maps_into_minus_pi_to_pi() -> None:
    np.testing.assert_allclose(
        wrap_angle(np.array([3 * np.pi, -3 * np.pi / 2, 0.5])), [-np.pi, np.pi / 2, 0.5]
    )


def test_dead_reckoning_of_a_circle_returns_to_start_with_radius_v_over_omega() -> None:
    v, omega, n = 1.0, 0.5, 2000
    dt = 2 * np.pi / omega / n
    inc = np.tile(increment_from_velocity(v, omega, dt), (n, 1))
    poses = dead_reckon(inc)
    # Euler integration error of a full circle is O(dt); 2000 steps: < 1 cm.
    np.testing.assert_allclose(poses[-1], [0.0, 0.0, 0.0], atol=0.01)
    centre = np.array([0.0, v / omega])
    radii = np.linalg.norm(poses[:, :2] - centre, axis=1)
    assert abs(radii.mean() - v / omega) < 0.01
    assert radii.max() - radii.min() < 0.01


def test_diff_drive_broadcasts_over_particles() -> None:
    poses = np.zeros((4, 3))
    out = diff_drive(poses, np.array([0.0, 1.0, 2.0, 3.0]), 0.0, 0.5)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.5, 1.0, 1.5])


def test_predict_noise_has_the_configured_spread_and_is_seeded() -> None:
    noise = MotionNoise(
        sigma_xy_m=0.05, sigma_yaw_rad=0.02, alpha_xy=0.0, alpha_yaw=0.0, alpha_yaw_per_m=0.0
    )
    poses = np.zeros((20000, 3))
    a = predict(poses, np.array([1.0, 0.0, 0.0]), noise, np.random.default_rng(7))
    b = predict(poses, np.array([1.0, 0.0, 0.0]), noise, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a.mean(axis=0), [1.0, 0.0, 0.0], atol=0.002)
    np.testing.assert_allclose(a.std(axis=0), [0.05, 0.05, 0.02], rtol=0.03)


def test_negative_noise_is_a_config_error_naming_the_field() -> None:
    with pytest.raises(ConfigError, match="sigma_xy_m"):
        MotionNoise(sigma_xy_m=-1.0)
