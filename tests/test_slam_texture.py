"""Stereo depth on rendered pairs of known geometry, camera frames, and the texture grid."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.sensor_csv import stereo_frames
from vizloc.slam.synth import drive_textures, drive_world, write_sensor_drive
from vizloc.slam.synth_world import (
    World,
    WorldConfig,
    WorldTextures,
    camera_pose_world,
    make_textures,
    render_view,
)
from vizloc.slam.texture import (
    SgbmConfig,
    StereoCamera,
    TextureGrid,
    camera_to_world,
    disparity,
    disparity_valid,
    points_from_disparity,
    texture_from_frames,
    texture_from_stereo,
)
from vizloc.slam.vehicle import read_vehicle_toml

# fx 320 px, 320×240; b = 0.47 m puts the plane at 5 m at a fractional disparity (30.08 px)
CAM = StereoCamera(x_m=0.0, y_m=0.0, z_m=1.5, pitch_rad=0.0, baseline_m=0.47)
NOISE_SIGMA = 2.0  # grey levels of Gaussian pixel noise on each rendered image


def _scene(
    segment: list[float], bounds: tuple[float, float, float, float], seed: int = 3
) -> tuple[World, WorldTextures]:
    world = World(
        segments=np.array([segment], dtype=np.float64),
        wall_height_m=4.0,
        bounds_m=bounds,
        loop_rect_m=(0.0, 0.0, 1.0, 1.0),
        corner_radius_m=0.1,
    )
    return world, make_textures(world, np.random.default_rng(seed), WorldConfig())


def _render_pair(
    world: World,
    textures: WorldTextures,
    camera: StereoCamera,
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    left_c, right_c, r_wc = camera_pose_world(np.asarray(pose, dtype=np.float64), camera)
    size = (camera.width_px, camera.height_px)
    left, depth, surface = render_view(world, textures, left_c, r_wc, camera.K(), size)
    right, _, _ = render_view(world, textures, right_c, r_wc, camera.K(), size)
    rng = np.random.default_rng(11)
    left, right = (
        np.clip(np.rint(img + rng.normal(0.0, NOISE_SIGMA, img.shape)), 0, 255).astype(np.uint8)
        for img in (left, right)
    )
    return left, right, depth, surface


def _wall_depth_errors(
    segment: list[float], camera: StereoCamera = CAM
) -> tuple[np.ndarray, float]:
    """|z_SGBM − z_true| ``(P,)`` over the wall's matched pixels, and the matched fraction."""
    world, textures = _scene(segment, (-1.0, -12.0, 12.0, 12.0))
    left, right, depth, surface = _render_pair(world, textures, camera)
    disp = disparity(left, right)
    wall = surface == 0
    ok = wall & disparity_valid(disp)
    z_est = camera.fx_px * camera.baseline_m / disp[ok]
    return np.abs(z_est - depth[ok]), float(ok.sum() / wall.sum())


def test_fronto_parallel_plane_at_5_m_depth_error() -> None:
    # true disparities 30, 30.25, 30.5 and 30.75 px (baselines 0.469 … 0.480 m): SGBM's
    # sub-pixel fit is biased towards whole pixels, so all four phases are pooled
    errors, fractions = [], []
    for d_px in (30.0, 30.25, 30.5, 30.75):
        cam = StereoCamera(x_m=0.0, y_m=0.0, z_m=1.5, pitch_rad=0.0, baseline_m=d_px * 5.0 / 320.0)
        err, matched = _wall_depth_errors([5.0, -10.0, 5.0, 10.0], cam)
        errors.append(err)
        fractions.append(matched)
    err = np.concatenate(errors)
    median, p90 = float(np.median(err)), float(np.percentile(err, 90))
    print(
        f"fronto-parallel z=5 m: median {median:.4f} m, p90 {p90:.4f} m, matched {min(fractions):.2f}"
    )
    # at 5 m one pixel of disparity is 0.16 m of depth
    assert median < 0.04
    assert p90 < 0.08
    assert min(fractions) > 0.7


def test_tilted_plane_depth_error() -> None:
    a = np.deg2rad(35.0)  # the plane's normal is 35° off the optical axis; depth 2–9 m
    seg = [5.0 + 6 * np.sin(a), -6 * np.cos(a), 5.0 - 6 * np.sin(a), 6 * np.cos(a)]
    err, matched = _wall_depth_errors(seg)
    median, p90 = float(np.median(err)), float(np.percentile(err, 90))
    print(f"tilted 35° plane: median {median:.4f} m, p90 {p90:.4f} m, matched {matched:.2f}")
    assert median < 0.04
    assert p90 < 0.15
    assert matched > 0.6


def test_disparity_of_a_shifted_image_is_the_shift() -> None:
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, size=(60, 80)).astype(np.uint8)
    left = cv2.resize(small, (320, 240), interpolation=cv2.INTER_CUBIC)
    right = np.roll(left, -12, axis=1)  # right(u) = left(u + 12): d = u_L − u_R = 12
    disp = disparity(left, right)
    valid = disparity_valid(disp)
    assert valid[:, 80:300].mean() > 0.95
    assert np.median(disp[valid]) == pytest.approx(12.0, abs=0.05)


def test_points_from_disparity_follow_the_pinhole_equations() -> None:
    disp = np.full((240, 320), np.nan, dtype=np.float32)
    disp[120, 160] = 32.0  # principal point: on the optical axis, z = 320 · 0.5 / 32 = 5 m
    disp[0, 0] = 16.0  # corner: z = 10 m, x = (0 − 160) · 10 / 320, y = (0 − 120) · 10 / 320
    pts = points_from_disparity(disp, CAM.K(), 0.5)
    np.testing.assert_allclose(pts, [[-5.0, -3.75, 10.0], [0.0, 0.0, 5.0]])  # row-major order


def test_camera_to_world_uses_mount_and_pose() -> None:
    cam = StereoCamera(x_m=1.0, y_m=0.2, z_m=1.5, pitch_rad=0.0)
    # optical axis point at 5 m, optical x (right) 1 m: body (6, 0.2 − 1, 1.5); pose yaw 90° at (10, 20)
    world = camera_to_world(np.array([[1.0, 0.0, 5.0]]), (10.0, 20.0, np.pi / 2), cam)
    np.testing.assert_allclose(world, [[10.0 + 0.8, 20.0 + 6.0, 1.5]], atol=1e-12)
    down = StereoCamera(x_m=0.0, y_m=0.0, z_m=2.0, pitch_rad=np.pi / 4)  # looks 45° down
    hit = camera_to_world(np.array([[0.0, 0.0, 2.0 * np.sqrt(2.0)]]), (0.0, 0.0, 0.0), down)
    np.testing.assert_allclose(hit, [[2.0, 0.0, 0.0]], atol=1e-12)


def test_texture_grid_averages_colours_per_cell() -> None:
    grid = TextureGrid(origin_xy_m=(-1.0, 2.0), cell_size_m=0.5, shape=(4, 6))
    pts = np.array(
        [[-0.9, 2.1, 0.0], [-0.6, 2.4, 0.05], [1.2, 3.7, 0.0], [1.2, 3.7, 1.0], [9.0, 2.1, 0.0]]
    )
    rgb = np.array([[10, 20, 30], [20, 40, 60], [200, 0, 0], [0, 255, 0], [1, 1, 1]])
    assert grid.add_points(pts, rgb) == 3  # one too high, one outside the grid
    img = grid.image(empty_rgb=(255, 255, 255))
    assert img.shape == (4, 6, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img[0, 0], [15, 30, 45])
    np.testing.assert_array_equal(img[3, 4], [200, 0, 0])  # x = 1.2 → col 4, y = 3.7 → row 3
    assert grid.count.sum() == 3 and (img[1, 1] == 255).all()


def test_texture_grid_recovers_the_ground_texture() -> None:
    # camera looks 20° down over textured ground; one far wall; the grid cell is 4 texels, so
    # the truth per cell is the texture averaged over 4×4 texels
    world, textures = _scene([40.0, -10.0, 40.0, 10.0], (-2.0, -10.0, 42.0, 10.0), seed=5)
    cam = StereoCamera(x_m=0.0, y_m=0.0, z_m=1.5, pitch_rad=np.deg2rad(20.0))
    pose = (0.0, 0.0, 0.0)
    left, right, _, _ = _render_pair(world, textures, cam, pose)
    grid = TextureGrid(textures.origin_xy_m, 4 * textures.texel_m, (200, 440))
    added = texture_from_stereo(grid, left, right, pose, cam, SgbmConfig(), max_depth_m=12.0)
    truth = cv2.resize(textures.ground, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    seen = grid.count >= 5
    diff = np.abs(grid.image().astype(int) - truth[:200, :440].astype(int))[seen]
    print(
        f"ground texture: {seen.sum()} cells, mean |ΔRGB| {diff.mean():.2f}, p90 {np.percentile(diff, 90):.1f}"
    )
    assert added > 20_000 and seen.sum() > 1500
    assert diff.mean() < 10.0
    assert np.percentile(diff, 90) < 22.0


def test_bad_parameters_raise_config_errors() -> None:
    with pytest.raises(ConfigError, match="num_disparities_px"):
        SgbmConfig(num_disparities_px=50)
    with pytest.raises(ConfigError, match="block_size_px"):
        SgbmConfig(block_size_px=4)
    with pytest.raises(ConfigError, match="baseline_m"):
        StereoCamera(baseline_m=0.0)
    with pytest.raises(ConfigError, match="cell_size_m"):
        TextureGrid((0.0, 0.0), 0.0, (2, 2))


def test_texture_of_a_simulated_drive_matches_its_ground(tmp_path: Path) -> None:
    folder = write_sensor_drive(tmp_path / "d", seed=4, duration_s=3.0)
    camera = read_vehicle_toml(folder / "vehicle.toml").stereo
    assert camera is not None
    textures = drive_textures(4, drive_world(4))
    truth = np.loadtxt(folder / "truth.csv", delimiter=",", skiprows=1)  # (N, 4)
    expected = cv2.resize(textures.ground, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    shape = (expected.shape[0], expected.shape[1])

    def mean_error(poses: np.ndarray) -> tuple[float, int]:
        grid = TextureGrid(textures.origin_xy_m, 4 * textures.texel_m, shape)
        texture_from_frames(grid, stereo_frames(folder), truth[:, 0], poses, camera)
        seen = grid.count >= 3
        return float(np.abs(grid.image().astype(int) - expected.astype(int))[seen].mean()), int(
            seen.sum()
        )

    err_truth, cells = mean_error(truth[:, 1:])
    err_off, _ = mean_error(truth[:, 1:] + [0.3, 0.0, 0.0])  # poses 30 cm off
    print(
        f"drive texture: {cells} cells, mean |ΔRGB| {err_truth:.2f} (truth) vs {err_off:.2f} (30 cm off)"
    )
    assert cells > 2000
    assert err_truth < 8.0
    assert err_off > 1.5 * err_truth
