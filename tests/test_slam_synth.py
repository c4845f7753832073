"""The simulated drive: determinism, sensor rates, geometry of the LiDAR, and dead-reckoning drift."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import ConfigError
from vizloc.slam.motion import compose, wrap_angle
from vizloc.slam.sensor_csv import read_sensor_log, stereo_frames
from vizloc.slam.synth import SynthConfig, write_sensor_drive
from vizloc.slam.synth_world import (
    camera_pose_world,
    cast_rays,
    loop_pose,
    make_textures,
    make_world,
    render_view,
)
from vizloc.slam.texture import StereoCamera

NO_STEREO = SynthConfig(stereo=False)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 40 s drive (about 110 m, three of the four corners) without images."""
    return write_sensor_drive(
        tmp_path_factory.mktemp("drive") / "d", seed=7, duration_s=40.0, cfg=NO_STEREO
    )


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_same_seed_gives_identical_files(tmp_path: Path) -> None:
    a = write_sensor_drive(tmp_path / "a", seed=3, duration_s=1.0)
    b = write_sensor_drive(tmp_path / "b", seed=3, duration_s=1.0)
    c = write_sensor_drive(tmp_path / "c", seed=4, duration_s=1.0, cfg=NO_STEREO)
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert len(da) == 6 + 1 + 2 * 2  # 6 files, stereo.csv, 2 pairs at 2 Hz (0.25, 0.75 s)
    assert da == db
    assert da["world.csv"] != dc["world.csv"] and da["lidar.csv"] != dc["lidar.csv"]


def test_sensor_rates_and_clocks_are_independent(drive: Path) -> None:
    def times(name: str) -> np.ndarray:
        return np.loadtxt(drive / name, delimiter=",", skiprows=1, usecols=0, ndmin=1)

    enc, gyro, lidar = times("encoder.csv"), times("gyro.csv"), times("lidar.csv")
    assert enc.size == pytest.approx(4000, abs=1) and gyro.size == pytest.approx(4000, abs=1)
    assert lidar.size == 400
    assert np.median(np.diff(lidar)) == pytest.approx(0.1, abs=1e-3)
    assert (np.diff(enc) > 0).all() and (np.diff(gyro) > 0).all() and (np.diff(lidar) > 0).all()
    assert np.intersect1d(enc, gyro).size == 0 and np.intersect1d(enc, lidar).size == 0


def test_lidar_hits_lie_on_the_world_walls(drive: Path) -> None:
    segs = np.loadtxt(drive / "world.csv", delimiter=",", skiprows=1)
    scans, info = read_sensor_log(drive)
    pts = []
    for scan in scans:
        if scan.index % 20:
            continue
        x, y, yaw = scan.truth_pose  # type: ignore[misc]
        r, a = scan.ranges_m[scan.valid], scan.angles_rad[scan.valid] + yaw
        pts.append(np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=-1))
    p = np.concatenate(pts)  # (P, 2)
    a, ab = segs[:, :2], segs[:, 2:] - segs[:, :2]
    lam = np.clip(np.einsum("pmk,mk->pm", p[:, None] - a, ab) / (ab**2).sum(axis=1), 0.0, 1.0)
    dist = np.linalg.norm(p[:, None] - (a + lam[..., None] * ab), axis=-1).min(axis=1)
    assert info.vehicle.beam_count == 286
    assert p.shape[0] > 20 * 200  # most of the 286 beams return
    assert np.median(dist) < 0.02  # range noise σ = 2 cm along the beam
    assert np.percentile(dist, 99) < 0.08


def _dead_reckoning_errors(folder: Path) -> np.ndarray:
    """Rows (t_s, position error m, |yaw error| rad) of dead reckoning started at the truth."""
    scans, _ = read_sensor_log(folder)
    pose, rows = None, []
    for scan in scans:
        truth = np.array(scan.truth_pose)
        pose = truth if pose is None else compose(pose, scan.odom_increment)
        rows.append(
            (
                scan.t_s,
                np.hypot(*(pose[:2] - truth[:2])),
                abs(float(wrap_angle(pose[2] - truth[2]))),
            )
        )
    return np.array(rows)


def test_dead_reckoning_is_close_over_seconds_and_drifts_over_the_drive(drive: Path) -> None:
    err = _dead_reckoning_errors(drive)
    at_5s = err[np.searchsorted(err[:, 0], 5.0)]
    late = err[err[:, 0] > 30.0]
    print(
        f"dead reckoning: 5 s {at_5s[1]:.3f} m / {at_5s[2]:.4f} rad; "
        f"30–40 s max {late[:, 1].max():.3f} m / {late[:, 2].max():.4f} rad"
    )
    assert at_5s[1] < 0.1 and at_5s[2] < 0.01
    assert late[:, 1].max() > 3 * at_5s[1]  # it drifts (gyro bias, wheel calibration, slip)
    assert late[:, 1].max() < 3.0 and late[:, 2].max() < 0.05


def test_noise_free_drive_dead_reckons_to_centimetres(tmp_path: Path) -> None:
    exact = SynthConfig(
        stereo=False,
        wheel_diameter_error_left=0.0,
        wheel_diameter_error_right=0.0,
        wheel_slip_m_per_sqrt_m=0.0,
        gyro_bias_radps=0.0,
        gyro_noise_rad_per_sqrt_s=0.0,
    )
    err = _dead_reckoning_errors(
        write_sensor_drive(tmp_path / "d", seed=1, duration_s=30.0, cfg=exact)
    )
    # what is left: tick quantisation (0.5 mm) and Euler steps on the 4 m corner arcs
    assert err[:, 1].max() < 0.05 and err[:, 2].max() < 1e-6


def test_stereo_pairs_are_written_at_2_hz_with_the_camera_intrinsics(tmp_path: Path) -> None:
    folder = write_sensor_drive(tmp_path / "s", seed=2, duration_s=1.5)
    _, info = read_sensor_log(folder)
    frames = list(stereo_frames(folder))
    assert info.has_stereo and info.vehicle.stereo == StereoCamera()
    assert [round(t, 2) for t, _, _ in frames] == [0.25, 0.75, 1.25]
    left, right = frames[0][1], frames[0][2]
    assert left.shape == (240, 320, 3) and left.dtype == np.uint8
    assert 20 < np.abs(left.astype(int) - right.astype(int)).mean() < 120  # a real second view


def test_loop_is_closed() -> None:
    world = make_world(np.random.default_rng(0))
    ends = loop_pose(world, np.array([0.0, world.loop_length_m]))
    np.testing.assert_allclose(ends[1, :2], ends[0, :2], atol=1e-9)
    assert ends[1, 2] - ends[0, 2] == pytest.approx(2 * np.pi)


def test_existing_folder_is_not_overwritten_and_failures_leave_nothing(tmp_path: Path) -> None:
    out = write_sensor_drive(tmp_path / "d", seed=0, duration_s=0.5, cfg=NO_STEREO)
    with pytest.raises(ConfigError, match="out_dir"):
        write_sensor_drive(out, seed=0, duration_s=0.5, cfg=NO_STEREO)
    too_high = SynthConfig(camera=StereoCamera(z_m=10.0))  # above the walls: rendering refuses
    with pytest.raises(ConfigError, match="z_m"):
        write_sensor_drive(out, seed=1, duration_s=0.5, cfg=too_high, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    assert (out / "lidar.csv").read_bytes() == write_sensor_drive(
        tmp_path / "e", seed=0, duration_s=0.5, cfg=NO_STEREO
    ).joinpath("lidar.csv").read_bytes()
    with pytest.raises(ConfigError, match="duration_s"):
        write_sensor_drive(tmp_path / "f", duration_s=0.0)


def test_rendered_depth_equals_a_brute_force_ray_cast() -> None:
    world = make_world(np.random.default_rng(0))
    textures = make_textures(world, np.random.default_rng(1))
    camera = StereoCamera(fx_px=160, fy_px=160, cx_px=80, cy_px=60, width_px=160, height_px=120)
    u, v = np.meshgrid(np.arange(160.0), np.arange(120.0))
    rays = np.stack([(u - 80.0) / 160.0, (v - 60.0) / 160.0], axis=-1).reshape(-1, 1, 2)
    for s in np.linspace(0.0, world.loop_length_m, 8, endpoint=False):
        pose = loop_pose(world, np.array([s]))[0]
        centre, _, r_wc = camera_pose_world(pose, camera)
        _, depth, surface = render_view(world, textures, centre, r_wc, camera.K(), (160, 120))
        d = rays[:, 0, :1] * r_wc[:, 0] + rays[:, 0, 1:] * r_wc[:, 1] + r_wc[:, 2]  # (HW, 3)
        t_wall, _, _ = cast_rays(world.segments, centre[:2], d[:, :2])  # every pixel × segment
        z = centre[2] + t_wall * d[:, 2]
        t_wall = np.where((z >= 0) & (z <= world.wall_height_m), t_wall, np.inf)
        with np.errstate(divide="ignore"):
            t_ground = np.where(d[:, 2] < 0, -centre[2] / d[:, 2], np.inf)
        expected = np.minimum(t_wall, t_ground).reshape(depth.shape)
        np.testing.assert_allclose(depth, expected, rtol=1e-9)
        assert ((surface == -2) == (t_ground < t_wall).reshape(depth.shape)).all()
