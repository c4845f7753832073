"""The log readers of vizloc.slam.logs: what they yield and the errors they raise."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import ConfigError, InputError
from vizloc.slam.logs import (
    MATCHES_CSV,
    add_odometry_noise,
    open_log,
    read_carmen,
    read_intel_raw,
    read_truth_matches,
)
from vizloc.slam.motion import dead_reckon, wrap_angle
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.slam.types import ScanInput


def _flaser(ranges: list[float], pose: tuple[float, float, float], ts: float) -> str:
    p = " ".join(str(v) for v in pose)
    return f"FLASER {len(ranges)} {' '.join(str(r) for r in ranges)} {p} {p} {ts} host {ts}"


def test_carmen_flaser_gives_ranges_angles_increments_and_truth(tmp_path: Path) -> None:
    log = tmp_path / "a-corrected.log"
    log.write_text(
        "# comment\nPARAM robot_x 1 nohost 0\n"
        + _flaser([1.0, 2.0, 81.9, 3.0], (1.0, 2.0, 0.0), 10.0)
        + "\n"
        + "ODOM 1 2 0 0 0 0 10.5 host 10.5\nNEFF 12\n"
        + _flaser([1.5, 2.5, 3.5, 4.5], (1.0, 3.0, np.pi / 2), 11.0)
        + "\n"
    )
    scans = list(read_carmen(log))
    assert len(scans) == 2
    s0, s1 = scans
    np.testing.assert_allclose(s0.angles_rad, -np.pi / 2 + np.arange(4) * np.pi / 4, atol=1e-7)
    assert s0.valid.tolist() == [True, True, False, True]
    np.testing.assert_array_equal(s0.odom_increment, [0.0, 0.0, 0.0])
    # pose (1, 2, 0) -> (1, 3, π/2): one metre to the left in the first pose's frame
    np.testing.assert_allclose(s1.odom_increment, [0.0, 1.0, np.pi / 2], atol=1e-12)
    assert s1.truth_pose == (1.0, 3.0, np.pi / 2)
    assert (s0.t_s, s1.t_s) == (10.0, 11.0)


def test_carmen_gzip_robotlaser_and_a_broken_clock(tmp_path: Path) -> None:
    log = tmp_path / "b.log.gz"
    rl = "ROBOTLASER1 0 -1.5 3.0 1.0 30 0.01 0 3 1.0 2.0 3.0 0 0.5 0.5 0.1 0.5 0.5 0.1 0 0 0 0 0 5.0 host 5.0"
    with gzip.open(log, "wt") as fh:
        fh.write(rl + "\n" + rl + "\n")
    scans = list(read_carmen(log))
    assert [s.index for s in scans] == [0, 1]
    np.testing.assert_allclose(scans[0].angles_rad, [-1.5, -0.5, 0.5])
    assert scans[0].truth_pose is None  # not a corrected log
    assert scans[1].t_s == pytest.approx(5.001)  # repeated timestamp: line order


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("FLASER 3 1.0 2.0", "needs 12 fields"),
        ("FLASER x 1.0", "not an integer"),
        ("FLASER 0 0 0 0 0 0 0 1 h 1", "must be > 0"),
        ("FLASER 2 1.0 abc 0 0 0 0 0 0 1 h 1", "'abc' is not a number"),
        ("FLASER 2 1.0 2.0 0 nan 0 0 0 0 1 h 1", "non-finite"),
        ("ODOM 1 2", "ODOM needs 9 fields"),
        ("ROBOTLASER1 0 -1.5 3.0 1.0 30 0.01 0 3 1.0", "ROBOTLASER1"),
    ],
)
def test_carmen_errors_name_the_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    log = tmp_path / "bad.log"
    log.write_text(_flaser([1.0, 2.0], (0, 0, 0), 1.0) + "\n\n" + line + "\n")
    with pytest.raises(InputError, match=message) as err:
        list(read_carmen(log))
    assert err.value.line == 3 and err.value.path == str(log)


def test_carmen_without_scans_and_corrupt_gzip_are_input_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.log"
    empty.write_text("PARAM a 1 nohost 0\n")
    with pytest.raises(InputError, match="no FLASER"):
        list(read_carmen(empty))
    broken = tmp_path / "broken.log.gz"
    packed = gzip.compress(("FLASER 2 1 2 0 0 0 0 0 0 1 h 1\n" * 500).encode())
    broken.write_bytes(packed[: len(packed) // 2])
    with pytest.raises(InputError, match="cannot read") as err:
        list(read_carmen(broken))
    assert err.value.path == str(broken)


def _write_intel(folder: Path, t: int = 5, b: int = 4, **override: np.ndarray) -> Path:
    data = {
        "ranges": np.full((t, b), 2.0, dtype=np.float32),
        "valid": np.ones((t, b), dtype=np.uint8),
        "odom_increment": np.tile([0.1, 0.0, 0.05], (t, 1)),
        "beam_angles": -np.pi / 2 + np.arange(b) * np.pi / b,
        "max_range": np.float32(30.0),
    }
    data.update(override)
    path = folder / "intel.npz"
    np.savez(path, **data)
    return path


def test_intel_raw_shifts_the_increments_by_one_and_reads_sparse_truth(tmp_path: Path) -> None:
    inc = np.arange(15, dtype=np.float64).reshape(5, 3) / 100
    path = _write_intel(tmp_path, odom_increment=inc)
    (tmp_path / MATCHES_CSV).write_text(
        "raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,carmen_timestamp_s\n3,1,1.5,2.5,0.25,9.0\n"
    )
    scans, info = open_log(path)
    scans = list(scans)
    assert info.kind == "intel_raw" and info.n_scans == 5 and info.truth
    np.testing.assert_array_equal(scans[0].odom_increment, [0, 0, 0])
    np.testing.assert_array_equal(scans[3].odom_increment, inc[2])  # row k is scan k -> k+1
    assert scans[3].truth_pose == (1.5, 2.5, 0.25)
    assert [s.truth_pose is None for s in scans].count(True) == 4


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"valid": np.ones((5, 3), dtype=np.uint8)}, "'valid' must have shape"),
        ({"odom_increment": np.full((5, 3), np.nan)}, "row 0 is not finite"),
        ({"ranges": np.zeros((0, 4), dtype=np.float32)}, "T > 0"),
    ],
)
def test_intel_raw_errors_name_the_file_and_array(
    tmp_path: Path, override: dict, message: str
) -> None:
    path = _write_intel(tmp_path, **override)
    with pytest.raises(InputError, match=message) as err:
        list(read_intel_raw(path))
    assert err.value.path == str(path)


def test_intel_raw_missing_key_and_not_an_npz(tmp_path: Path) -> None:
    path = tmp_path / "x.npz"
    np.savez(path, ranges=np.zeros((2, 2)))
    with pytest.raises(InputError, match="missing array 'valid'"):
        list(read_intel_raw(path))
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable npz"):
        list(read_intel_raw(junk))


@pytest.mark.parametrize(
    ("body", "line", "message"),
    [
        ("raw,x\n", 1, "header must name raw_scan_index, x_m, y_m, theta_rad"),
        (
            "raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,carmen_timestamp_s\n1,1,1,1\n",
            2,
            "expected 6",
        ),
        (
            "raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,carmen_timestamp_s\n1,1,0,0,0,0\nq,1,0,0,0,0\n",
            3,
            "not an integer",
        ),
        (
            "raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,carmen_timestamp_s\n9,1,0,0,0,0\n",
            2,
            "outside",
        ),
        (
            "raw_scan_index,corrected_flaser_index,x_m,y_m,theta_rad,carmen_timestamp_s\n1,1,0,y,0,0\n",
            2,
            "not a number",
        ),
    ],
)
def test_truth_matches_errors_name_the_line(
    tmp_path: Path, body: str, line: int, message: str
) -> None:
    path = tmp_path / MATCHES_CSV
    path.write_text(body)
    with pytest.raises(InputError, match=message) as err:
        read_truth_matches(path, 5)
    assert err.value.line == line


def test_generated_carmen_log_round_trips_through_the_reader(tmp_path: Path) -> None:
    poses = loop_poses(12)
    scans = simulate(poses, box_room(), n_beams=90)
    log = write_carmen(tmp_path / "room-corrected.log.gz", poses, scans)
    read, info = open_log(log)
    read = list(read)
    assert info.kind == "carmen" and info.truth and len(read) == 12
    chained = dead_reckon(np.array([s.odom_increment for s in read]), start=poses[0])
    np.testing.assert_allclose(chained[:, :2], poses[:, :2], atol=1e-5)
    np.testing.assert_allclose(wrap_angle(chained[:, 2] - poses[:, 2]), 0.0, atol=1e-5)
    np.testing.assert_allclose(read[5].ranges_m, scans[5].ranges_m, atol=1e-3)
    assert read[5].valid.tolist() == scans[5].valid.tolist()


def test_odometry_noise_is_seeded_and_has_the_stated_sigma() -> None:
    step = np.array([0.1, 0.0, 0.0])
    base = [
        ScanInput(
            k,
            float(k),
            step if k else np.zeros(3),
            np.ones(2, np.float32),
            np.zeros(2, np.float32),
            np.ones(2, bool),
            30.0,
        )
        for k in range(4001)
    ]
    a = np.array(
        [
            s.odom_increment
            for s in add_odometry_noise(iter(base), 0.02, 0.01, np.random.default_rng(5))
        ]
    )
    b = np.array(
        [
            s.odom_increment
            for s in add_odometry_noise(iter(base), 0.02, 0.01, np.random.default_rng(5))
        ]
    )
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0], [0, 0, 0])  # the first scan has no motion to perturb
    np.testing.assert_allclose((a[1:] - step).std(axis=0), [0.02, 0.02, 0.01], rtol=0.05)
    with pytest.raises(ConfigError, match="sigma_xy_m"):
        list(add_odometry_noise(iter(base), -1.0, 0.0, np.random.default_rng(0)))


def test_open_log_missing_path_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        open_log(tmp_path / "nope.log")
