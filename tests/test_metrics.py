"""Run metrics, trajectory files (CSV, TUM) and ATE on hand-made data with known answers."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vizloc.errors import ConfigError, InputError
from vizloc.run.metrics import (
    align_rigid_2d,
    ate_rmse,
    metrics_from_store,
    read_series,
    read_tum,
    single_frame_summary,
    summarize_visual,
    write_trajectory_csv,
    write_tum,
)
from vizloc.run.store import RunStore

# error per step; step 2 has no truth; the filter's flag is first set at step 1
ERROR = np.array([5.0, 1.0, np.nan, 0.5, 3.0])
CONVERGED = np.array([False, True, False, True, True])


def test_convergence_is_the_first_step_with_the_filters_flag() -> None:
    out = summarize_visual(ERROR, CONVERGED, 2.0, "frames", frame_index=np.arange(10, 15))
    assert out["converged_at_step"] == 1
    assert out["converged_at_frame"] == 11


def test_converged_at_frame_is_the_step_without_frame_index() -> None:
    out = summarize_visual(ERROR, np.array([0, 0, 0, 1, 1], bool), 2.0, "frames")
    assert out["converged_at_step"] == 3
    assert out["converged_at_frame"] == 3


def test_fractions_exclude_and_count_steps_without_truth() -> None:
    out = summarize_visual(ERROR, CONVERGED, 2.0, "frames")
    assert out["frames"] == 5
    assert out["frames_with_truth"] == 4
    assert out["frames_without_truth"] == 1
    assert out["fraction_within_tolerance"] == pytest.approx(2 / 4)  # 1.0 and 0.5
    # after convergence (steps 1..4): truth at 1, 3, 4 -> 1.0, 0.5 within, 3.0 not
    assert out["frames_with_truth_after_convergence"] == 3
    assert out["fraction_within_tolerance_after_convergence"] == pytest.approx(2 / 3)


def test_error_statistics_overall_and_after_convergence() -> None:
    out = summarize_visual(ERROR, CONVERGED, 2.0, "m")
    assert out["median_error"] == pytest.approx(2.0)  # of 0.5, 1, 3, 5
    assert out["mean_error"] == pytest.approx(2.375)
    assert out["p90_error"] == pytest.approx(4.4)  # linear: 3 + 0.7 * (5 - 3)
    assert out["max_error"] == pytest.approx(5.0)
    assert out["median_error_after_convergence"] == pytest.approx(1.0)
    assert out["mean_error_after_convergence"] == pytest.approx(1.5)
    assert out["max_error_after_convergence"] == pytest.approx(3.0)
    assert out["error_unit"] == "m"
    assert out["tolerance"] == 2.0


def test_error_equal_to_tolerance_counts_as_within() -> None:
    out = summarize_visual(np.array([2.0, 2.0000001]), np.array([True, True]), 2.0, "m")
    assert out["fraction_within_tolerance"] == pytest.approx(0.5)


def test_none_errors_count_as_no_truth() -> None:
    error = np.array([None, 1.0, None], dtype=object)
    out = summarize_visual(error, np.array([True, True, True]), 1.0, "frames")
    assert out["frames_without_truth"] == 2
    assert out["fraction_within_tolerance"] == 1.0


def test_never_converged_leaves_after_convergence_numbers_empty() -> None:
    out = summarize_visual(ERROR, np.zeros(5, bool), 2.0, "frames")
    assert out["converged_at_step"] is None
    assert out["converged_at_frame"] is None
    assert out["fraction_within_tolerance_after_convergence"] is None
    assert out["median_error_after_convergence"] is None
    assert out["fraction_within_tolerance"] == pytest.approx(0.5)


def test_run_without_truth_has_no_error_statistics() -> None:
    out = summarize_visual(np.full(4, np.nan), np.ones(4, bool), 0.0, None)
    assert out["frames_without_truth"] == 4
    assert out["fraction_within_tolerance"] is None
    assert out["median_error"] is None
    assert out["max_error_after_convergence"] is None
    assert out["converged_at_step"] == 0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"tolerance": -1.0}, "tolerance"),
        ({"tolerance": math.nan}, "tolerance"),
        ({"unit": "feet"}, "error_unit"),
        ({"frame_index": np.arange(3)}, "frame_index"),
        ({"converged": np.ones(2, bool)}, "converged"),
    ],
)
def test_bad_summary_arguments_name_the_parameter(kwargs: dict[str, Any], field: str) -> None:
    args: dict[str, Any] = {
        "error": ERROR,
        "converged": CONVERGED,
        "tolerance": 2.0,
        "unit": "frames",
    }
    args.update(kwargs)
    with pytest.raises(ConfigError) as info:
        summarize_visual(**args)
    assert info.value.field == field


def test_single_frame_baseline_counts_as_converged_from_the_start() -> None:
    out = single_frame_summary(ERROR, 2.0, "frames")
    assert out["converged_at_step"] == 0
    assert out["converged_at_frame"] == 0
    assert out["fraction_within_tolerance"] == pytest.approx(0.5)
    assert out["fraction_within_tolerance_after_convergence"] == pytest.approx(0.5)
    assert out["median_error_after_convergence"] == out["median_error"] == pytest.approx(2.0)


def test_single_frame_summary_has_the_filter_summary_keys() -> None:
    filt = summarize_visual(ERROR, CONVERGED, 2.0, "frames")
    base = single_frame_summary(ERROR, 2.0, "frames", frame_index=np.arange(7, 12))
    assert set(base) == set(filt)
    assert base["converged_at_frame"] == 7


def _store_with_errors(path: Path, errors: list[float | None], conv_from: int) -> RunStore:
    meta = {"kind": "visual", "error_unit": "frames", "tolerance": 2.0, "n_keyframes": 3}
    store = RunStore.create(path, meta)
    for k, err in enumerate(errors):
        store.append(
            {
                "step": k,
                "frame_index": 100 + k,
                "t_s": 0.5 * k,
                "estimate_s_m": float(k),
                "estimate_xy_m": np.array([k, -k], dtype=np.float64),
                "spread_m": 10.0 - k,
                "ess": 50.0 + k,
                "resampled": k % 2 == 0,
                "injected": 3 if k == 1 else 0,
                "converged": k >= conv_from,
                "scored_idx": np.array([k % 3], dtype=np.int32),
                "scores": np.array([0.1 * k], dtype=np.float32),
                "truth_frame": None if err is None else 100.0 + k,
                "error": err,
            }
        )
    return store


def test_metrics_from_store_reads_a_real_run(tmp_path: Path) -> None:
    with _store_with_errors(tmp_path / "run", [9.0, 4.0, None, 1.0, 0.0, 3.0], 3) as store:
        out = metrics_from_store(store)
    assert out["frames"] == 6
    assert out["frames_without_truth"] == 1
    assert out["converged_at_step"] == 3
    assert out["converged_at_frame"] == 103
    assert out["fraction_within_tolerance"] == pytest.approx(2 / 5)
    assert out["fraction_within_tolerance_after_convergence"] == pytest.approx(2 / 3)
    assert out["median_error_after_convergence"] == pytest.approx(1.0)
    assert out["resampled_steps"] == 3
    assert out["injected_particles"] == 3
    assert out["mean_ess"] == pytest.approx(52.5)
    assert out["final_spread_m"] == pytest.approx(5.0)


def test_read_series_gathers_block_maxima_of_the_scores(tmp_path: Path) -> None:
    with _store_with_errors(tmp_path / "run", [1.0] * 6, 0) as store:
        series = read_series(store, score_rows=3)
    assert series.rows_step == 2
    np.testing.assert_array_equal(series.scalars["frame_index"], np.arange(100, 106))
    np.testing.assert_array_equal(series.estimate_xy_m[:, 1], -np.arange(6.0))
    # step k scores key frame k % 3 with 0.1 k: rows hold steps (0, 1), (2, 3), (4, 5)
    expected = np.array(
        [[0.0, 0.1, np.nan], [0.3, np.nan, 0.2], [np.nan, 0.4, 0.5]], dtype=np.float32
    )
    np.testing.assert_allclose(series.scores, expected, rtol=1e-6)


def test_scores_outside_the_map_name_the_store_and_step(tmp_path: Path) -> None:
    with _store_with_errors(tmp_path / "run", [1.0] * 2, 0) as store:
        store.append({"step": 2, "scored_idx": np.array([3], np.int32), "scores": np.ones(1)})
        with pytest.raises(InputError) as info:
            read_series(store, score_rows=10)
    assert "step 2" in str(info.value)
    assert info.value.path == str(tmp_path / "run")


# --------------------------------------------------------------------------- TUM / CSV


def test_tum_quaternion_is_the_yaw_about_z(tmp_path: Path) -> None:
    yaw = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2])
    path = write_tum(tmp_path / "est.tum", np.arange(4.0), np.zeros((4, 2)), yaw)
    rows = [line.split() for line in path.read_text().splitlines() if not line.startswith("#")]
    quat = np.array([[float(v) for v in r[4:8]] for r in rows])
    h = math.sqrt(0.5)
    expected = np.array([[0, 0, 0, 1], [0, 0, h, h], [0, 0, 1, 0], [0, 0, -h, h]], dtype=float)
    np.testing.assert_allclose(quat, expected, atol=1e-9)
    assert all(len(r) == 8 and float(r[3]) == 0.0 for r in rows)


def test_tum_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.01, 0.2, 50))
    xy = rng.normal(0.0, 300.0, (50, 2))
    yaw = rng.uniform(-math.pi + 1e-6, math.pi, 50)
    traj = read_tum(write_tum(tmp_path / "a.tum", t, xy, yaw))
    np.testing.assert_allclose(traj.t_s, t, atol=1e-9)
    np.testing.assert_allclose(traj.xy_m, xy, atol=1e-9)
    np.testing.assert_allclose(traj.xyz_m[:, 2], 0.0)
    np.testing.assert_allclose(traj.yaw_rad, yaw, atol=1e-8)


def test_read_tum_names_the_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.tum"
    path.write_text("# header\n1 0 0 0 0 0 0 1\n\n2 0 0 0 0 0 1\n")
    with pytest.raises(InputError) as info:
        read_tum(path)
    assert info.value.line == 4
    assert "bad.tum:4" in str(info.value)


def test_read_tum_rejects_text_in_a_number_field(tmp_path: Path) -> None:
    path = tmp_path / "bad.tum"
    path.write_text("1 0 0 0 0 0 0 1\n2 0 zero 0 0 0 0 1\n")
    with pytest.raises(InputError) as info:
        read_tum(path)
    assert info.value.line == 2


def test_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path: Path) -> None:
    path = write_tum(tmp_path / "a.tum", np.arange(2.0), np.zeros((2, 2)), np.zeros(2))
    before = path.read_text()
    xy = np.array([[0.0, 0.0], [np.nan, 1.0]])
    with pytest.raises(ConfigError) as info:
        write_tum(path, np.arange(2.0), xy, np.zeros(2))
    assert info.value.field == "xy_m"
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tum"]


def test_written_files_get_the_usual_permissions(tmp_path: Path) -> None:
    reference = tmp_path / "plain.txt"
    reference.write_text("x")
    path = write_tum(tmp_path / "a.tum", np.zeros(1), np.zeros((1, 2)), np.zeros(1))
    assert path.stat().st_mode & 0o777 == reference.stat().st_mode & 0o777


def test_trajectory_csv_has_header_and_extra_columns(tmp_path: Path) -> None:
    t = np.array([0.0, 0.5, 1.0])
    xy = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.25]])
    extras = {"error_m": np.array([0.5, np.nan, 2.0]), "converged": np.array([0, 1, 1], bool)}
    path = write_trajectory_csv(tmp_path / "traj.csv", t, xy, np.array([0.0, 0.1, -0.2]), extras)
    lines = path.read_text().splitlines()
    assert lines[0] == "t_s,x_m,y_m,yaw_rad,error_m,converged"
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_allclose(table[:, 1:3], xy)
    np.testing.assert_array_equal(table[:, 5], [0.0, 1.0, 1.0])
    assert math.isnan(table[1, 4])


def test_trajectory_csv_rejects_a_short_extra_column(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        write_trajectory_csv(
            tmp_path / "t.csv", np.zeros(3), np.zeros((3, 2)), np.zeros(3), {"e": np.zeros(2)}
        )
    assert "e" in info.value.field
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- ATE


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def test_alignment_recovers_a_known_rotation_and_translation() -> None:
    rng = np.random.default_rng(7)
    est = rng.uniform(-50.0, 50.0, (40, 2))
    truth = est @ _rot(0.7).T + np.array([12.0, -3.5])
    rot, trans = align_rigid_2d(est, truth)
    np.testing.assert_allclose(rot, _rot(0.7), atol=1e-12)
    np.testing.assert_allclose(trans, [12.0, -3.5], atol=1e-10)
    assert ate_rmse(est, truth) == pytest.approx(0.0, abs=1e-10)


def test_unaligned_ate_of_a_shift_is_its_length() -> None:
    est = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    shifted = est + np.array([3.0, 4.0])
    assert ate_rmse(est, shifted, align=False) == pytest.approx(5.0)
    assert ate_rmse(est, shifted, align=True) == pytest.approx(0.0, abs=1e-12)


def test_alignment_never_reflects() -> None:
    est = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 1.0]])
    mirrored = est * [1.0, -1.0]
    rot, _ = align_rigid_2d(est, mirrored)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    assert ate_rmse(est, mirrored) > 0.5


def test_ate_leaves_out_rows_with_nan() -> None:
    est = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    truth = np.array([[0.0, 1.0], [np.nan, 0.0], [2.0, 1.0]])
    assert ate_rmse(est, truth, align=False) == pytest.approx(1.0)
    with pytest.raises(ConfigError):
        ate_rmse(est, np.full((3, 2), np.nan))


@settings(max_examples=30, deadline=None)
@given(
    theta=st.floats(-math.pi, math.pi),
    tx=st.floats(-1e3, 1e3),
    ty=st.floats(-1e3, 1e3),
    seed=st.integers(0, 2**16),
)
def test_aligned_ate_of_a_rigid_copy_is_zero(theta: float, tx: float, ty: float, seed: int) -> None:
    est = np.random.default_rng(seed).uniform(-100.0, 100.0, (20, 2))
    truth = est @ _rot(theta).T + [tx, ty]
    assert ate_rmse(est, truth) == pytest.approx(0.0, abs=1e-7)
