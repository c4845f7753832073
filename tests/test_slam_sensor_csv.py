"""Wheel odometry maths, timestamp synchronisation and the errors of the drive-folder reader."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vizloc.errors import InputError
from vizloc.slam.motion import compose, wrap_angle
from vizloc.slam.sensor_csv import SensorLogConfig, read_sensor_log, stereo_frames
from vizloc.slam.texture import StereoCamera
from vizloc.slam.vehicle import VehicleParams, read_vehicle_toml, vehicle_toml_text
from vizloc.slam.wheel_odometry import (
    body_distance_m,
    encoder_yaw_change_rad,
    integrate_steps,
    integrate_velocities,
    interval_increment,
    meters_per_tick,
    wheel_distances_m,
)

# ---------------------------------------------------------------- wheel odometry


def test_meters_per_tick_is_pi_diameter_over_ticks() -> None:
    assert meters_per_tick(0.623479, 4096) == pytest.approx(np.pi * 0.623479 / 4096, rel=1e-15)


def test_straight_line_moves_along_the_start_heading() -> None:
    poses = integrate_steps(np.array([1.0, 2.0, 0.5]), np.full(10, 0.1), np.zeros(10))
    assert poses.shape == (11, 3)
    np.testing.assert_allclose(poses[-1], [1.0 + np.cos(0.5), 2.0 + np.sin(0.5), 0.5], atol=1e-12)
    np.testing.assert_allclose(poses[3], [1.0 + 0.3 * np.cos(0.5), 2.0 + 0.3 * np.sin(0.5), 0.5])


def test_constant_turn_traces_a_closed_regular_polygon() -> None:
    # Euler steps of length L turning α each: vertex k = L (e^{ikα} − 1) / (e^{iα} − 1), a regular
    # N-gon of circumradius L / (2 sin(α/2)) that closes after N steps.
    n, step = 72, 0.25
    alpha = 2 * np.pi / n
    poses = integrate_steps(np.zeros(3), np.full(n, step), np.full(n, alpha))
    z = poses[:, 0] + 1j * poses[:, 1]
    centre = -step / (np.exp(1j * alpha) - 1)
    np.testing.assert_allclose(np.abs(z - centre), step / (2 * np.sin(alpha / 2)), atol=1e-12)
    np.testing.assert_allclose(poses[-1], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(poses[18, 2], np.pi / 2, atol=1e-12)


def test_velocity_form_equals_step_form() -> None:
    v, w = np.full(50, 2.0), np.full(50, 0.3)
    a = integrate_velocities(np.zeros(3), v, w, 0.01)
    b = integrate_steps(np.zeros(3), np.full(50, 0.02), np.full(50, 0.003))
    np.testing.assert_allclose(a, b, atol=1e-15)


def test_interval_increment_is_in_the_first_body_frame() -> None:
    # turn 90° in place, then drive 1 m: from the first pose that is (0, 1) with yaw 90°
    inc = interval_increment(np.array([0.0, 1.0]), np.array([np.pi / 2, 0.0]))
    np.testing.assert_allclose(inc, [0.0, 1.0, np.pi / 2], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.tuples(st.floats(-0.5, 2.0), st.floats(-0.3, 0.3)), min_size=2, max_size=40),
    cut=st.integers(1, 39),
)
def test_composing_interval_increments_equals_one_interval(
    steps: list[tuple[float, float]], cut: int
) -> None:
    ds, dpsi = np.array(steps).T
    k = min(cut, len(steps) - 1)
    whole = interval_increment(ds, dpsi)
    parts = compose(interval_increment(ds[:k], dpsi[:k]), interval_increment(ds[k:], dpsi[k:]))
    np.testing.assert_allclose(parts[:2], whole[:2], atol=1e-9)
    assert float(wrap_angle(parts[2] - whole[2])) == pytest.approx(0.0, abs=1e-9)


def test_encoder_distances_and_yaw_of_a_differential_drive() -> None:
    dl, dr = wheel_distances_m(np.array([0, 100, 300]), np.array([0, 300, 500]), 0.01, 0.01)
    np.testing.assert_allclose(dl, [1.0, 2.0])
    np.testing.assert_allclose(body_distance_m(dl, dr), [2.0, 2.0])
    np.testing.assert_allclose(encoder_yaw_change_rad(dl, dr, 0.5), [4.0, 0.0])


# ---------------------------------------------------------------- a hand-made drive folder

TICKS = 100  # per revolution; with diameter 1/π m one tick is exactly 0.01 m


def _vehicle(**kw: float) -> VehicleParams:
    base = dict(
        wheel_diameter_left_m=1 / np.pi,
        wheel_diameter_right_m=1 / np.pi,
        ticks_per_revolution=TICKS,
        wheel_base_m=0.5,
        lidar_x_m=0.0,
        lidar_y_m=0.0,
        lidar_yaw_rad=0.0,
        angle_start_deg=0.0,
        angle_end_deg=90.0,
        angle_step_deg=90.0,
        max_range_m=10.0,
    )
    base.update(kw)
    return VehicleParams(**base)  # type: ignore[arg-type]


def _write(path: Path, header: str, rows: list[list[float]] | list[str]) -> None:
    lines = [header] + [
        r if isinstance(r, str) else ",".join(repr(float(v)) for v in r) for r in rows
    ]
    path.write_text("\n".join(lines) + "\n")


def _folder(tmp_path: Path, vehicle: VehicleParams | None = None) -> Path:
    """Encoder 10 Hz at 1 m/s (0.0 … 1.0 s), gyro 10 Hz offset 0.05 s turning 0.1 rad/s
    from 0.55 s on, LiDAR at 0.25, 0.55, 0.85 s (2 beams, 0° and 90°)."""
    (tmp_path / "vehicle.toml").write_text(vehicle_toml_text(vehicle or _vehicle()))
    _write(
        tmp_path / "encoder.csv",
        "t_s,left_ticks,right_ticks",
        [[0.1 * k, 10 * k, 10 * k] for k in range(11)],
    )
    _write(
        tmp_path / "gyro.csv",
        "t_s,droll_rad,dpitch_rad,dyaw_rad",
        [[0.05 + 0.1 * k, 0.0, 0.0, 0.01 if k >= 6 else 0.0] for k in range(10)],
    )
    _write(
        tmp_path / "lidar.csv",
        "t_s,r_0,r_1",
        [[0.25, 2.0, 3.0], [0.55, 2.0, 11.0], [0.85, 0.05, 3.0]],
    )
    return tmp_path


def test_sync_interpolates_ticks_and_gyro_at_lidar_times(tmp_path: Path) -> None:
    scans, info = read_sensor_log(_folder(tmp_path))
    out = list(scans)
    assert info.n_scans == 3 and not info.has_truth and not info.has_stereo
    assert [s.index for s in out] == [0, 1, 2]
    assert [s.t_s for s in out] == [0.25, 0.55, 0.85]
    np.testing.assert_array_equal(out[0].odom_increment, [0.0, 0.0, 0.0])
    # 0.25 → 0.55 s: encoder ticks interpolate 25 → 55, i.e. 0.30 m straight; no turn yet
    np.testing.assert_allclose(out[1].odom_increment, [0.3, 0.0, 0.0], atol=1e-12)
    # 0.55 → 0.85 s: 0.30 m while the cumulative gyro yaw goes 0.0 → 0.03 rad (interpolated)
    # the encoder (0.6, 0.7, 0.8 s) and gyro (0.65, 0.75 s) rows cut it into six Euler
    # sub-steps of 0.05 m and 0.005 rad, each along the heading at its start
    k = np.arange(6)
    expected = [np.sum(0.05 * np.cos(0.005 * k)), np.sum(0.05 * np.sin(0.005 * k)), 0.03]
    np.testing.assert_allclose(out[2].odom_increment, expected, atol=1e-12)


def test_sync_marks_no_return_and_too_short_beams_invalid(tmp_path: Path) -> None:
    out = list(read_sensor_log(_folder(tmp_path))[0])
    np.testing.assert_array_equal(
        [s.valid.tolist() for s in out], [[True, True], [True, False], [False, True]]
    )
    assert out[1].ranges_m[1] == np.float32(10.0) and out[0].max_range_m == 10.0
    np.testing.assert_allclose(out[0].angles_rad, [0.0, np.pi / 2], atol=1e-7)


def test_lidar_beams_are_re_expressed_at_the_body_origin(tmp_path: Path) -> None:
    vehicle = _vehicle(lidar_x_m=1.0, lidar_yaw_rad=np.pi / 2)
    out = list(read_sensor_log(_folder(tmp_path, vehicle))[0])
    # beam 0 (LiDAR 0° = body +y) at 2 m from (1, 0) ends at (1, 2); beam 1 (body −x) at 3 m → (−2, 0)
    np.testing.assert_allclose(out[0].ranges_m, [np.sqrt(5.0), 2.0], atol=1e-6)
    np.testing.assert_allclose(out[0].angles_rad, [np.arctan2(2.0, 1.0), np.pi], atol=1e-6)


def test_encoder_yaw_source_uses_the_wheel_base(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(
        folder / "encoder.csv",
        "t_s,left_ticks,right_ticks",
        [[0.1 * k, -5 * k, 5 * k] for k in range(11)],
    )  # spin in place, 0.5 m/s per wheel
    out = list(read_sensor_log(folder, SensorLogConfig(yaw_source="encoders"))[0])
    # 0.3 s × (0.5 − (−0.5)) m/s / 0.5 m = 0.6 rad, no translation
    np.testing.assert_allclose(out[1].odom_increment, [0.0, 0.0, 0.6], atol=1e-12)


def test_truth_is_interpolated_across_the_yaw_wrap(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(
        folder / "truth.csv", "t_s,x_m,y_m,yaw_rad", [[0.0, 0.0, 0.0, 3.0], [1.0, 1.0, 2.0, -3.0]]
    )
    scans, info = read_sensor_log(folder)
    out = list(scans)
    assert info.has_truth
    x, y, yaw = out[1].truth_pose  # type: ignore[misc]
    assert (x, y) == pytest.approx((0.55, 1.1))
    assert float(wrap_angle(yaw - (3.0 + 0.55 * (2 * np.pi - 6.0)))) == pytest.approx(
        0.0, abs=1e-12
    )


def test_composed_increments_follow_a_turn_then_straight(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    # first interval: spin π/2 in place (gyro), then straight 0.3 m
    _write(
        folder / "encoder.csv",
        "t_s,left_ticks,right_ticks",
        [[0.0, 0, 0], [0.25, 0, 0], [0.55, 0, 0], [0.85, 30, 30]],
    )
    _write(
        folder / "gyro.csv",
        "t_s,droll_rad,dpitch_rad,dyaw_rad",
        [[0.25, 0, 0, 0], [0.55, 0, 0, np.pi / 2], [0.85, 0, 0, 0]],
    )
    pose = np.zeros(3)
    for s in read_sensor_log(folder)[0]:
        pose = compose(pose, s.odom_increment)
    np.testing.assert_allclose(pose, [0.0, 0.3, np.pi / 2], atol=1e-12)


# ---------------------------------------------------------------- errors name file and line


def _error(folder: Path) -> InputError:
    with pytest.raises(InputError) as info:
        list(read_sensor_log(folder)[0])
    return info.value


def test_missing_file_is_named(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "gyro.csv").unlink()
    err = _error(folder)
    assert err.path.endswith("gyro.csv") and "missing file" in str(err)


def test_missing_column_names_the_column_on_line_1(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(folder / "gyro.csv", "t_s,droll_rad,dpitch_rad,yaw", [[0.1, 0, 0, 0]])
    err = _error(folder)
    assert err.path.endswith("gyro.csv") and err.line == 1 and "'dyaw_rad'" in str(err)


def test_bad_number_names_file_line_and_text(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(
        folder / "encoder.csv", "t_s,left_ticks,right_ticks", ["0.0,0,0", "0.1,10,10", "0.2,2O,20"]
    )
    err = _error(folder)
    assert err.path.endswith("encoder.csv") and err.line == 4 and "'2O'" in str(err)
    assert str(err).startswith(f"{folder / 'encoder.csv'}:4: ")


def test_non_increasing_time_is_reported_with_its_line(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(folder / "lidar.csv", "t_s,r_0,r_1", [[0.25, 1, 1], [0.55, 1, 1], [0.55, 1, 1]])
    err = _error(folder)
    assert err.path.endswith("lidar.csv") and err.line == 4 and "does not increase" in str(err)


def test_rows_are_streamed_so_a_late_bad_row_fails_late(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(folder / "lidar.csv", "t_s,r_0,r_1", ["0.25,1,1", "0.55,1,1", "0.85,1,x"])
    scans = read_sensor_log(folder)[0]
    assert [next(scans).index, next(scans).index] == [0, 1]
    with pytest.raises(InputError, match="'x'") as info:
        next(scans)
    assert info.value.line == 4


def test_header_with_a_byte_order_mark_is_read(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    enc = folder / "encoder.csv"
    enc.write_bytes(b"\xef\xbb\xbf" + enc.read_bytes())
    assert len(list(read_sensor_log(folder)[0])) == 3


def test_binary_file_is_reported_not_a_traceback(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    (folder / "gyro.csv").write_bytes(b"t_s,droll_rad,dpitch_rad,dyaw_rad\n0.1,0,0,\xff\xfe\n")
    err = _error(folder)
    assert err.path.endswith("gyro.csv") and "not UTF-8" in str(err)


def test_wrong_beam_count_on_a_row(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(folder / "lidar.csv", "t_s,r_0,r_1", [[0.25, 1, 1], [0.55, 1, 1, 1]])
    err = _error(folder)
    assert err.path.endswith("lidar.csv") and err.line == 3 and "got 4" in str(err)


def test_lidar_header_must_match_the_vehicle_beam_count(tmp_path: Path) -> None:
    folder = _folder(tmp_path)
    _write(folder / "lidar.csv", "t_s,r_0,r_1,r_2", [[0.25, 1, 1, 1]])
    with pytest.raises(InputError, match="2 range columns") as info:
        read_sensor_log(folder)
    assert info.value.line == 1


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda t: t.replace("ticks_per_revolution = 100\n", ""), "wheels.ticks_per_revolution"),
        (lambda t: t.replace("wheel_base_m = 0.5", "wheel_base_m = -0.5"), "wheels.wheel_base_m"),
        (lambda t: t.replace("max_range_m = 10.0", 'max_range_m = "far"'), "lidar.max_range_m"),
        (
            lambda t: t.replace("ticks_per_revolution = 100", "ticks_per_revolution = 1.5"),
            "wheels.ticks_per_revolution",
        ),
        (lambda t: t.replace("min_range_m = 0.1", "min_rang_m = 0.1"), "lidar.min_rang_m"),
        (lambda t: t.replace("max_range_m = 10.0", "max_range_m = inf"), "lidar.max_range_m"),
    ],
)
def test_bad_vehicle_parameter_names_the_key(
    tmp_path: Path, edit: Callable[[str], str], key: str
) -> None:
    folder = _folder(tmp_path)
    toml = folder / "vehicle.toml"
    toml.write_text(edit(toml.read_text()))
    with pytest.raises(InputError, match=f"'{key}'") as info:
        read_sensor_log(folder)
    assert info.value.path == str(toml)


def test_vehicle_toml_syntax_error_has_its_line(tmp_path: Path) -> None:
    path = tmp_path / "vehicle.toml"
    path.write_text("[wheels]\ndiameter_left_m = = 1\n")
    with pytest.raises(InputError) as info:
        read_vehicle_toml(path)
    assert info.value.line == 2


def test_vehicle_toml_round_trips_with_stereo(tmp_path: Path) -> None:
    vehicle = _vehicle(lidar_yaw_rad=np.float64(-np.pi / 2))  # numpy scalars write as plain numbers
    vehicle = VehicleParams(**{**vehicle.__dict__, "stereo": StereoCamera(pitch_rad=0.1)})
    (tmp_path / "vehicle.toml").write_text(vehicle_toml_text(vehicle))
    assert read_vehicle_toml(tmp_path / "vehicle.toml") == vehicle


def test_seed_lidar_layout_has_286_beams() -> None:
    vehicle = _vehicle(angle_start_deg=-5.0, angle_end_deg=185.0, angle_step_deg=0.666)
    angles = np.rad2deg(vehicle.beam_angles_rad())
    assert vehicle.beam_count == 286
    assert angles[0] == pytest.approx(-5.0) and angles[-1] == pytest.approx(-5.0 + 285 * 0.666)


def test_missing_stereo_image_names_the_csv_line(tmp_path: Path) -> None:
    import cv2

    folder = _folder(tmp_path)
    for side in ("left", "right"):
        (folder / "stereo" / side).mkdir(parents=True)
        cv2.imwrite(str(folder / "stereo" / side / "000000.png"), np.full((4, 6, 3), 7, np.uint8))
    _write(folder / "stereo" / "stereo.csv", "t_s,index", [[0.5, 0], [1.0, 1]])
    frames = stereo_frames(folder)
    t, left, right = next(frames)
    assert t == 0.5 and left.shape == (4, 6, 3) and int(right[0, 0, 0]) == 7
    with pytest.raises(InputError, match=r"000001\.png") as info:
        next(frames)
    assert info.value.line == 3 and info.value.path.endswith("stereo.csv")
